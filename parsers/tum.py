"""TUM RGB-D trajectory files: ``timestamp tx ty tz qx qy qz qw`` per line, ``#`` comments.

The quaternion is the body-to-world rotation. TUM frames have no north: headings take the world as
ENU-like (x east, y north, z up) and the body's x axis as forward, so heading = 90° − yaw, where
yaw is the counter-clockwise angle of the body x axis from world x (0 = +y, clockwise from above).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.io.textio import line_of_row, load_table, require_finite, require_increasing
from odoviz_server.model.parser_base import Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.rotations import yaw_deg_from_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


class TumParser(Parser):
    name = "tum"
    version = "2"
    description = "TUM format: 'timestamp tx ty tz qx qy qz qw' per line (seconds, metres, unit quaternion)"
    dataset = "TUM"
    path_keywords = ("tum",)
    file_patterns = ("*.txt", "*.tum")
    default_sampling = SamplingDefaults(every_m=1.0)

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
        data = self.files.read_text_bytes(path)
        table = load_table(path, data, 8, range(8), comments="#", names=COLUMNS)
        require_finite(path, data, table, "pose", comments="#")
        require_increasing(path, data, table[:, 0], comments="#")
        # TUM stores qx qy qz qw; the trajectory keeps w first.
        wxyz = table[:, [7, 4, 5, 6]]
        norms = np.linalg.norm(wxyz, axis=1, keepdims=True)
        if (norms < 1e-9).any():
            row = int(np.argmax(norms[:, 0] < 1e-9))
            raise ParseError(path, "quaternion is zero", line=line_of_row(data, row, comments="#"), field="qx qy qz qw")
        wxyz = wxyz / norms
        return Trajectory(
            timestamps_s=table[:, 0],
            positions_xyz_m=table[:, 1:4],
            orientations_wxyz=wxyz,
            headings_deg=headings_from_wxyz(wxyz),
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame="file's world frame",
                                pose_source="trajectory file rows"),
        )


def headings_from_wxyz(wxyz: np.ndarray) -> np.ndarray:
    """(N,) headings in degrees [0, 360), clockwise from world +y, of the x axis of (N, 4) body-to-world
    quaternions (see the module docstring)."""
    return np.mod(90.0 - yaw_deg_from_wxyz(wxyz), 360.0)


def register(registry: Registry) -> None:
    registry.add_parser(TumParser)
