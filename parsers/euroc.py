"""EuRoC MAV / ASL ground truth: ``mav0/state_groundtruth_estimate0/data.csv`` and evo's ``*_groundtruth.csv``.

Comma-separated, one state per line after the header line
``#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], ...``:
the timestamp in integer **nanoseconds**, the position of the body (IMU, ``S``) in the world frame
``R`` (metres, gravity-aligned: z up), the body-to-world quaternion **w first**, and in the full file
velocity (m/s), gyroscope bias (rad/s) and accelerometer bias (m/s²), 17 columns in all. Files
written by other tools keep only the first 8 columns, and some end every line with a comma; both
load. Only time, position and orientation are used.

Headings follow the TUM parser's convention (body x axis, clockwise from world +y). Repeated
timestamps are handled by conf ``repeated_timestamps`` as in the TUM parser; they are compared as
exact integers.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.io.textio import (
    REPEAT_POLICIES,
    check_time_order,
    data_lines,
    line_of_row,
    load_table,
    repeat_note,
    require_finite,
)
from odoviz_server.model.parser_base import Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.parsers.tum import headings_from_wxyz
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "p_RS_R_x", "p_RS_R_y", "p_RS_R_z", "q_RS_w", "q_RS_x", "q_RS_y", "q_RS_z",
           "v_RS_R_x", "v_RS_R_y", "v_RS_R_z", "b_w_RS_S_x", "b_w_RS_S_y", "b_w_RS_S_z",
           "b_a_RS_S_x", "b_a_RS_S_y", "b_a_RS_S_z")
#: Field counts a data line may have: pose only or the full state, each optionally with a trailing comma.
FIELD_COUNTS = (8, 9, 17, 18)
_HEADER = re.compile(r"^#\s*timestamp[^,]*,\s*p_RS_R_x", re.IGNORECASE)
_NS = re.compile(r"^\s*\d{1,19}\s*$")


class EurocParser(Parser):
    name = "euroc"
    version = "1"
    description = ("EuRoC MAV / ASL ground truth (state_groundtruth_estimate0/data.csv, evo's *_groundtruth.csv): "
                   "'#timestamp, p_RS_R_x [m], ...' CSV, ns timestamps, quaternion w first")
    dataset = "EuRoC MAV"
    path_keywords = ("euroc", "mav0", "state_groundtruth_estimate0")
    file_patterns = ("data.csv", "*_groundtruth.csv")
    default_conf = {"repeated_timestamps": "keep"}
    conf_choices = {"repeated_timestamps": REPEAT_POLICIES}
    default_sampling = SamplingDefaults(every_m=1.0)
    up_axis = "+z"

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        """1.0 for the EuRoC header; 0.5 for header-less comma-separated lines of 8 or 17 numbers
        starting with an integer of 16 to 19 digits (nanoseconds); else 0."""
        lines = [ln.strip() for ln in head.splitlines() if ln.strip()]
        if not lines:
            return 0.0
        if _HEADER.match(lines[0]):
            return 1.0
        rows = [ln for ln in lines if not ln.startswith("#")][:10]
        if len(rows) > 1 and not head.endswith(("\n", "\r")):
            rows = rows[:-1]  # the head may end mid-line
        return 0.5 if rows and all(_looks_like_state(ln) for ln in rows) else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        data = self.files.read_text_bytes(path)
        ncols = _field_count(path, data)
        table = load_table(path, data, ncols, range(1, 8), delimiter=",", comments="#", names=COLUMNS)
        stamps_ns = _nanoseconds(path, data, len(table))
        require_finite(path, data, table, "pose", comments="#")
        policy = conf["repeated_timestamps"]
        keep, repeats = check_time_order(path, data, stamps_ns, policy, comments="#")
        wxyz = table[:, 3:7]
        norms = np.linalg.norm(wxyz, axis=1, keepdims=True)
        if (norms < 1e-9).any():
            row = int(np.argmax(norms[:, 0] < 1e-9))
            raise ParseError(path, "quaternion is zero", line=line_of_row(data, row, comments="#"),
                             field="q_RS_w q_RS_x q_RS_y q_RS_z")
        wxyz = wxyz / norms
        rows = np.arange(len(table))
        if keep is not None:
            table, wxyz, rows, stamps_ns = table[keep], wxyz[keep], rows[keep], stamps_ns[keep]
        notes = [repeat_note(repeats, policy)] if repeats else []
        if ncols >= 17:
            notes.append("velocities and IMU biases are in the file but not used")
        return Trajectory(
            # float64 seconds keep ~0.2 µs at today's UNIX times; the exact ns were used for ordering.
            timestamps_s=stamps_ns / 1e9,
            positions_xyz_m=table[:, 0:3],
            orientations_wxyz=wxyz,
            headings_deg=headings_from_wxyz(wxyz),
            indices=rows,
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),),
                                frame="EuRoC world frame R (gravity-aligned, z up); body S = IMU",
                                pose_source="ground-truth states, one per line", notes=tuple(notes)),
        )


def _looks_like_state(line: str) -> bool:
    fields = [f.strip() for f in line.split(",")]
    if fields and fields[-1] == "":
        fields = fields[:-1]
    if len(fields) not in (8, 17) or not re.fullmatch(r"\d{16,19}", fields[0]):
        return False
    try:
        [float(f) for f in fields[1:]]
    except ValueError:
        return False
    return True


def _field_count(path: Path, data: bytes) -> int:
    """The field count of the first data line (one of FIELD_COUNTS), which every line must share."""
    for number, line in data_lines(data, "#"):
        count = len(line.split(","))
        if count == 1:
            raise ParseError(path, "not comma-separated: a EuRoC line is 'timestamp,x,y,z,qw,qx,qy,qz[,...]'",
                             line=number)
        if count not in FIELD_COUNTS:
            raise ParseError(path, f"expected 8 or 17 fields, found {count}", line=number)
        return count
    raise ParseError(path, "no data lines")


def _nanoseconds(path: Path, data: bytes, rows: int) -> np.ndarray:
    """(rows,) int64 exact nanosecond timestamps of the first column."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            stamps = np.loadtxt(io.BytesIO(data), delimiter=",", usecols=0, dtype=np.int64, comments="#",
                                ndmin=1, encoding="utf-8")
    except (ValueError, OverflowError):
        stamps = None
    if stamps is not None and len(stamps) == rows and (stamps >= 0).all():
        return stamps
    for number, line in data_lines(data, "#"):
        field = line.split(",")[0]
        if not _NS.match(field):
            raise ParseError(path, f"not an integer timestamp in nanoseconds: {field[:40]!r}", line=number,
                             field="timestamp")
    raise ParseError(path, "could not read the timestamps")


def register(registry: Registry) -> None:
    registry.add_parser(EurocParser)
