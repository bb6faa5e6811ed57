"""TUM RGB-D trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments.

The quaternion is the body-to-world rotation. The file does not say which world axis is up: conf
``up_axis`` (default ``+z``, gravity-aligned motion-capture frames; ``-y`` for estimates written in a
camera frame, y down) names it. The trajectory carries it (``meta.up_axis``, ``meta.ground_axes``), so
ground-plane lengths, sampling, matching and locations measure in the plane across it. TUM frames have
no north: headings are measured about that up axis (``model/up_axis.py``): with ``+z`` the world is
taken as ENU-like (x east, y north) and the body's x axis as forward, so heading = 90° − yaw (0 = +y,
clockwise from above); with ``-y`` as a camera frame (x east, z north) and the body's z axis as forward. Real ground-truth files repeat a few
timestamps exactly (two different poses at one stamp); conf ``repeated_timestamps`` keeps them
(default, as evo does), drops the later row of each, or refuses the file. Timestamps that go back
are always refused.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.io.textio import (
    REPEAT_POLICIES,
    check_time_order,
    line_of_row,
    load_table,
    repeat_note,
    require_finite,
)
from odoviz_server.model.parser_base import UP_AXES, Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.model.up_axis import headings_deg_about
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


class TumParser(Parser):
    name = "tum"
    version = "4"  # 4: headings about the conf's up axis
    description = "TUM format: 'timestamp tx ty tz qx qy qz qw' per line (seconds, metres, unit quaternion)"
    dataset = "TUM"
    path_keywords = ("tum",)
    file_patterns = ("*.txt", "*.tum")
    default_sampling = SamplingDefaults(every_m=1.0)
    #: up_axis: the world axis that points up (the frame is not in the file); repeated_timestamps:
    #: what to do with a row whose timestamp equals the previous row's.
    default_conf = {"up_axis": "+z", "repeated_timestamps": "keep"}
    conf_choices = {"up_axis": UP_AXES, "repeated_timestamps": REPEAT_POLICIES}

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        lines = [ln for ln in head.splitlines()[:20] if ln.strip() and not ln.startswith("#")][:-1] or \
            [ln for ln in head.splitlines() if ln.strip() and not ln.startswith("#")][:1]
        if not lines:
            return 0.0
        try:
            ok = all(len(ln.split()) == 8 and [float(v) for v in ln.split()] for ln in lines)
        except ValueError:
            return 0.0
        return 0.6 if ok else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        data = self.files.read_text_bytes(path)
        table = load_table(path, data, 8, range(8), comments="#", names=COLUMNS)
        require_finite(path, data, table, "pose", comments="#")
        keep, repeats = check_time_order(path, data, table[:, 0], conf["repeated_timestamps"], comments="#")
        # TUM stores qx qy qz qw; the trajectory keeps w first.
        wxyz = table[:, [7, 4, 5, 6]]
        norms = np.linalg.norm(wxyz, axis=1, keepdims=True)
        if (norms < 1e-9).any():
            row = int(np.argmax(norms[:, 0] < 1e-9))
            raise ParseError(path, "quaternion is zero", line=line_of_row(data, row, comments="#"), field="qx qy qz qw")
        wxyz = wxyz / norms
        rows = np.arange(len(table))
        if keep is not None:
            table, wxyz, rows = table[keep], wxyz[keep], rows[keep]
        notes = (repeat_note(repeats, conf["repeated_timestamps"]),) if repeats else ()
        return Trajectory(
            timestamps_s=table[:, 0],
            positions_xyz_m=table[:, 1:4],
            orientations_wxyz=wxyz,
            headings_deg=headings_from_wxyz(wxyz, conf["up_axis"]),
            indices=rows,
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame=f"file's world frame (up {conf['up_axis']})",
                                pose_source="trajectory file rows", notes=notes, up_axis=conf["up_axis"]),
        )


def headings_from_wxyz(wxyz: np.ndarray, up_axis: str = "+z") -> np.ndarray:
    """(N,) headings in degrees [0, 360) of (N, 4) body-to-world quaternions about ``up_axis`` (see the
    module docstring; EuRoC's z-up world uses the default)."""
    return headings_deg_about(wxyz, up_axis)


def register(registry: Registry) -> None:
    registry.add_parser(TumParser)
