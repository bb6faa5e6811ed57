"""UQ St Lucia runs (``st_lucia/<run>/``): a GPS/INS ``*.log`` plus the ``*_MultiCamera0.log`` camera log.

No real sample of these files could be found; the layout below is the one the original OdoViz
reader used (docs/datasets.md):

* GPS/INS log, whitespace separated, one record per line (an optional header line is skipped):
  fields 0/1 seconds and microseconds, 2–4 latitude, longitude (degrees), altitude (metres),
  9–11 roll, pitch, yaw (radians; yaw is the heading, 0 = north, clockwise — taken as NED).
* Camera log, with one header line: fields 0/1 seconds and microseconds of camera 0, 5/6 those of
  camera 1, 10 the camera-0 image path, 11 the camera-1 image path. Images are in ``images/``.

When a camera log sits beside the loaded GPS/INS log (conf ``camera_log``: ``"auto"`` finds
``*MultiCamera0.log``; a file name picks one; ``"none"`` ignores it), each camera-0 image gets a
pose interpolated from the two neighbouring records (docs/methods.md §1; linear position, slerp
orientation, wrap-safe heading); images outside the log's time span take the nearest record and are
flagged ``valid = False``. Both cameras' image names go on that pose (``cam_0``, ``cam_1``: one line
of the log is one capture). Without a camera log the poses are the records themselves.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.textio import (
    data_lines,
    is_number,
    line_of_row,
    load_table,
    require_finite,
    require_increasing,
)
from odoviz_server.model.geo import lla_to_enu
from odoviz_server.model.interpolate import bracket, heading_at, lerp, slerp_at
from odoviz_server.model.parser_base import Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.rotations import euler_zyx_to_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

#: GPS/INS log columns read: seconds, microseconds, lat, lon, alt, roll, pitch, yaw.
INS_COLUMNS = (0, 1, 2, 3, 4, 9, 10, 11)
INS_NAMES = ("seconds", "microseconds", "latitude", "longitude", "altitude", "field 6", "field 7", "field 8",
             "field 9", "roll", "pitch", "yaw")
CAM_COLUMNS = (0, 1, 5, 6)
CAM_NAMES = ("cam0 seconds", "cam0 microseconds", "field 3", "field 4", "field 5", "cam1 seconds",
             "cam1 microseconds", "field 8", "field 9", "field 10", "cam0 image", "cam1 image")
CAMERA_LOG_GLOB = "*MultiCamera0.log"
CAMERAS = ("cam_0", "cam_1")
NED_BODY = "orientations: body (x forward, y right, z down) to local NED, R = Rz(yaw)·Ry(pitch)·Rx(roll)"


class StLuciaParser(Parser):
    """UQ St Lucia GPS/INS log, posed at the camera-0 image times when the camera log is beside it."""

    name = "st_lucia"
    version = "1"
    description = "UQ St Lucia GPS/INS *.log (s, µs, lat, lon, alt, ..., roll, pitch, yaw), at camera-log image times"
    dataset = "UQ St Lucia"
    path_keywords = ("st_lucia",)
    file_patterns = ("*.log",)
    cameras = CAMERAS
    #: camera_log: "auto" (a *MultiCamera0.log beside the file), a file name in the same folder, or "none";
    #: origin_lla: [lat, lon(, alt)] of the ENU frame, None for the first record.
    default_conf = {"camera_log": "auto", "origin_lla": None}
    default_sampling = SamplingDefaults(every_m=50.0, every_deg=30.0)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        if "multicamera" in path.name.lower():
            return 0.0  # the camera log is read through its GPS/INS log
        rows = _head_rows(head)
        if not rows or not all(_looks_like_record(r) for r in rows):
            return 0.0
        return 0.8 if path.suffix.lower() == ".log" else 0.5

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        if "multicamera" in path.name.lower():
            raise ParseError(path, "this is the camera log: load the GPS/INS log beside it instead")
        times_us, lla, rpy = read_ins_log(path, self.files)
        origin = _origin(conf["origin_lla"], lla)
        camera_log = find_camera_log(path, conf["camera_log"], self.files)
        progress(0.5, "GPS/INS log read")
        positions = lla_to_enu(lla, origin)
        quats = euler_zyx_to_wxyz(rpy[:, 0], rpy[:, 1], rpy[:, 2])
        headings = np.mod(np.degrees(rpy[:, 2]), 360.0)
        if camera_log is None:
            return Trajectory(timestamps_s=times_us / 1e6, timestamps_us=times_us, positions_xyz_m=positions,
                              orientations_wxyz=quats, headings_deg=headings, gps_lla=lla,
                              meta=self._meta(origin, (path,), "GPS/INS records",
                                              ["no camera log beside the file: poses are the records"]))
        cam_us, names = read_camera_log(camera_log, self.files)
        b = bracket(times_us, cam_us)
        outside = int((~b.in_span).sum())
        notes = [f"{outside} of {len(cam_us)} image timestamps fall outside the GPS/INS span: nearest record, "
                 "flagged invalid"] if outside else []
        return Trajectory(
            timestamps_s=cam_us / 1e6, timestamps_us=cam_us, positions_xyz_m=lerp(positions, b),
            orientations_wxyz=slerp_at(quats, b), headings_deg=heading_at(headings, b), gps_lla=lerp(lla, b),
            images=names, valid=b.in_span,
            meta=self._meta(origin, (path, camera_log), "camera-0 image timestamps (interpolated GPS/INS)", notes),
        )

    def _meta(self, origin: tuple[float, float, float], files: tuple[Path, ...], pose_source: str,
              notes: list[str]) -> TrajectoryMeta:
        return TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                              source_files=tuple(str(f) for f in files), origin_lla=origin,
                              frame=f"positions: ENU metres about origin_lla; {NED_BODY}",
                              pose_source=pose_source, notes=tuple(notes), orientation_frame="ned")

    @classmethod
    def companions(cls, path: Path, conf: Mapping[str, Any]) -> Sequence[Path]:
        """The run folder (a camera log appearing changes "auto") and the camera logs in it."""
        if conf.get("camera_log") == "none":
            return ()
        return (path.parent, *sorted(path.parent.glob(CAMERA_LOG_GLOB)))

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        if camera not in CAMERAS or not trajectory.meta.source_files:
            return None
        return Path(trajectory.meta.source_files[0]).parent / "images"


def read_ins_log(path: Path, files: ConfinedFiles = UNCONFINED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N,) int64 µs timestamps, (N, 3) lat/lon/alt and (N, 3) roll/pitch/yaw (radians) of a GPS/INS log."""
    data = files.read_text_bytes(path)
    skip, ncols = _layout(path, data, 12, header=None)
    table = load_table(path, data, ncols, INS_COLUMNS, skip_lines=skip, names=INS_NAMES)
    require_finite(path, data, table, "record", skip_lines=skip)
    times = _microseconds(path, data, table[:, 0], table[:, 1], skip, "microseconds")
    require_increasing(path, data, times, "seconds", skip_lines=skip)
    bad = np.flatnonzero((np.abs(table[:, 2]) > 90) | (np.abs(table[:, 3]) > 180))
    if len(bad):
        raise ParseError(path, "latitude/longitude out of range", line=line_of_row(data, int(bad[0]), skip),
                         field="latitude, longitude")
    return times, table[:, 2:5], table[:, 5:8]


def read_camera_log(path: Path, files: ConfinedFiles = UNCONFINED) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(M,) int64 camera-0 µs timestamps and the image names {cam_0, cam_1: (M,) str} of a camera log."""
    data = files.read_text_bytes(path)
    skip, ncols = _layout(path, data, 12, header=True)
    table = load_table(path, data, ncols, CAM_COLUMNS, skip_lines=skip, names=CAM_NAMES)
    require_finite(path, data, table, "timestamp", skip_lines=skip)
    times = _microseconds(path, data, table[:, 0], table[:, 1], skip, "cam0 microseconds")
    _microseconds(path, data, table[:, 2], table[:, 3], skip, "cam1 microseconds")
    require_increasing(path, data, times, "cam0 seconds", skip_lines=skip)
    fields = [line.split() for number, line in data_lines(data) if number > skip]
    names = {cam: np.array([_basename(f[col]) for f in fields]) for cam, col in (("cam_0", 10), ("cam_1", 11))}
    return times, names


def find_camera_log(ins_log: Path, choice: str, files: ConfinedFiles = UNCONFINED) -> Path | None:
    """The camera log to pair with ``ins_log`` per conf ``camera_log`` ("auto", "none" or a file name).

    Raises:
        ConfError: a bad ``choice``. PathError: the log found is a symlink leading outside ``files``.
    """
    if choice == "none":
        return None
    if choice != "auto":
        if not choice or Path(choice).name != choice or choice in (".", ".."):
            raise ConfError(f"parser 'st_lucia': camera_log must be 'auto', 'none' or a file name, got {choice!r}")
        chosen = ins_log.parent / choice
        if not files.is_file(chosen):
            raise ConfError(f"parser 'st_lucia': camera_log {choice!r} is not a file beside {ins_log.name}")
        return chosen
    found = [p for p in files.glob(ins_log.parent, CAMERA_LOG_GLOB) if p != ins_log and files.is_file(p)]
    return found[0] if found else None


def _layout(path: Path, data: bytes, min_fields: int, header: bool | None) -> tuple[int, int]:
    """(lines to skip, field count) of a log: the header is line 1 when ``header``; when None, line 1
    is a header only if its first field is not a number. Every data line must have the first data
    line's field count, at least ``min_fields``."""
    lines = list(data_lines(data))
    skip = 1 if header else 0
    if header is None and lines and not is_number(lines[0][1].split()[0]):
        skip = lines[0][0]
    body = [(n, ln) for n, ln in lines if n > skip]
    if not body:
        raise ParseError(path, "no data lines", line=skip + 1 if skip else None)
    number, first = body[0]
    count = len(first.split())
    if count < min_fields:
        raise ParseError(path, f"expected at least {min_fields} fields, found {count}", line=number)
    return skip, count


def _microseconds(path: Path, data: bytes, seconds: np.ndarray, micros: np.ndarray, skip: int,
                  field: str) -> np.ndarray:
    """(N,) int64 µs from whole seconds and whole microseconds in [0, 10⁶); ParseError at a bad line."""
    bad = (micros < 0) | (micros >= 1e6) | (np.mod(micros, 1) != 0) | (np.mod(seconds, 1) != 0)
    if bad.any():
        row = int(np.argmax(bad))
        raise ParseError(path, "seconds and microseconds must be whole numbers, microseconds below 1000000",
                         line=line_of_row(data, row, skip), field=field)
    return seconds.astype(np.int64) * 1_000_000 + micros.astype(np.int64)


def _origin(conf_origin: Any, lla: np.ndarray) -> tuple[float, float, float]:
    """The ENU origin: conf ``origin_lla`` ([lat, lon] or [lat, lon, alt]) or the first record."""
    if conf_origin is None:
        return float(lla[0, 0]), float(lla[0, 1]), float(lla[0, 2])
    ok = (isinstance(conf_origin, list | tuple) and len(conf_origin) in (2, 3)
          and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in conf_origin))
    if not ok or not (-90 <= conf_origin[0] <= 90 and -180 <= conf_origin[1] <= 180):
        raise ConfError(f"parser 'st_lucia': origin_lla must be [lat, lon] or [lat, lon, alt], got {conf_origin!r}")
    return float(conf_origin[0]), float(conf_origin[1]), float(conf_origin[2]) if len(conf_origin) == 3 else 0.0


def _basename(image_path: str) -> str:
    """The file name of a logged image path (the log may hold Windows or absolute paths)."""
    return re.split(r"[\\/]", image_path)[-1]


def _head_rows(head: str, limit: int = 20) -> list[list[str]]:
    """Up to ``limit`` complete non-blank lines of ``head`` split into fields, after an optional header."""
    lines = head.splitlines()
    if len(lines) > 1 and not head.endswith(("\n", "\r")):
        lines = lines[:-1]  # the head may end mid-line
    rows = [ln.split() for ln in lines if ln.strip()]
    if rows and not is_number(rows[0][0]):
        rows = rows[1:]
    return rows[:limit]


def _looks_like_record(fields: list[str]) -> bool:
    """A GPS/INS record: ≥ 12 numeric fields, whole UNIX seconds and µs, plausible latitude and
    longitude (which tells it from KITTI's 12 rotation-and-translation floats)."""
    if len(fields) < 12:
        return False
    try:
        s, us, lat, lon = (float(fields[i]) for i in range(4))
        [float(fields[i]) for i in INS_COLUMNS]
    except ValueError:
        return False
    # UNIX seconds (the runs are from 2009-2010) are far above KITTI's rotation entries (|r| <= 1).
    return s.is_integer() and s > 1e8 and us.is_integer() and 0 <= us < 1e6 and abs(lat) <= 90 and abs(lon) <= 180


def register(registry: Registry) -> None:
    registry.add_parser(StLuciaParser)
