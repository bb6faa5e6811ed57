"""TUM RGB-D trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments.

The quaternion is the body-to-world rotation. TUM frames have no north: headings take the world as
ENU-like (x east, y north, z up) and the body's x axis as forward, so heading = 90° − yaw, where
yaw is the counter-clockwise angle of the body x axis from world x (0 = +y, clockwise from above).

The file does not say which world axis is up: conf ``up_axis`` (default ``+z``, gravity-aligned
motion-capture frames) names it, and with it the ground plane of the summary's ground-plane length
(``-y`` for estimates written in a camera frame, y down). Real ground-truth files repeat a few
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
from odoviz_server.model.rotations import yaw_deg_from_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


class TumParser(Parser):
    name = "tum"
    version = "3"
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
            headings_deg=headings_from_wxyz(wxyz),
            indices=rows,
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame=f"file's world frame (up {conf['up_axis']})",
                                pose_source="trajectory file rows", notes=notes),
        )


def headings_from_wxyz(wxyz: np.ndarray) -> np.ndarray:
    """(N,) headings in degrees [0, 360), clockwise from world +y, of the x axis of (N, 4) body-to-world
    quaternions (see the module docstring)."""
    return np.mod(90.0 - yaw_deg_from_wxyz(wxyz), 360.0)


def register(registry: Registry) -> None:
    registry.add_parser(TumParser)
