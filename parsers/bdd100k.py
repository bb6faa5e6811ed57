"""BDD100K info files (``info/<split>/<video>.json``): the phone GPS ``locations`` of one 40 s clip.

Each location ``{timestamp (ms), latitude, longitude, course (deg), speed, accuracy}`` is a pose:
positions are ENU metres about conf ``origin_lla`` (default: the first location, altitude 0, as
the locations carry no altitude), headings are the course (a negative course is the phone's "no
course": the nearest valid one is used and a note says how many). Images are frames of the clip,
frame index = ⌊(t − t₀)·fps⌋ with t₀ the first location's time (the original tool assumed
``fps = 1``), named ``NNNNN.jpg`` under ``images/<split>/<video>/`` beside ``info/``.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.geo import lla_to_enu
from odoviz_server.model.parser_base import Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

REQUIRED = ("timestamp", "latitude", "longitude")
OPTIONAL = ("course", "speed", "accuracy")
#: Top-level keys of a BDD100K info file, for sniffing (the head may stop inside the first array).
KNOWN_KEYS = ("rideID", "locations", "accelerometer", "gyro", "gps", "startTime", "endTime", "timelapse", "filename")
CAMERA = "front"
_WS = re.compile(r"[ \t\n\r]*")


class Bdd100kParser(Parser):
    """BDD100K info JSON: one pose per GPS location, one video frame per pose."""

    name = "bdd100k"
    version = "1"
    description = "BDD100K info JSON: 'locations' (timestamp ms, latitude, longitude, course) of one video clip"
    dataset = "BDD100K"
    path_keywords = ("bdd100k",)
    file_patterns = ("*.json",)
    cameras = (CAMERA,)
    #: fps: frames per second of the extracted images; origin_lla: [lat, lon(, alt)] of the ENU frame,
    #: None for the first location (pass the same origin to share a frame between clips).
    default_conf = {"fps": 1.0, "origin_lla": None}
    # Fixes come at 1 Hz, ~10 m apart at city speed: 10 m keeps about one per fix while moving and
    # drops the repeats while waiting; 15° (RobotCar's default) keeps the frames through turns.
    default_sampling = SamplingDefaults(every_m=10.0, every_deg=15.0)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        if not head.lstrip().startswith("{"):
            return 0.0
        # The first key of an info file is always one of these, so it is in the head; other JSON is not BDD.
        return 0.8 if any(f'"{key}"' in head for key in KNOWN_KEYS) else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        fps = conf["fps"]
        if not fps > 0:
            raise ConfError(f"parser 'bdd100k': fps must be > 0, got {fps}")
        text = self.files.read_text(path)
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as e:
            raise ParseError(path, f"not valid JSON: {e.msg}", line=e.lineno) from None
        table = read_locations(path, text, doc)
        origin = _origin(conf["origin_lla"], table)
        times_ms = table[:, 0].astype(np.int64)
        lla = np.column_stack([table[:, 1], table[:, 2], np.zeros(len(table))])
        headings, notes = _headings(table[:, 3])
        frames = (times_ms - times_ms[0]) * fps // 1000
        return Trajectory(
            timestamps_s=times_ms / 1000.0,
            timestamps_us=times_ms * 1000,
            positions_xyz_m=lla_to_enu(lla, origin),
            headings_deg=headings,
            gps_lla=lla,
            images={CAMERA: np.array([f"{int(f):05d}.jpg" for f in frames])},
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame="ENU about origin_lla", origin_lla=origin,
                                pose_source="GPS locations (1 Hz)",
                                notes=("locations have no altitude: set to 0", *notes)),
        )

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        if camera != CAMERA or not trajectory.meta.source_files:
            return None
        return image_folder(Path(trajectory.meta.source_files[0]))


def image_folder(info_file: Path) -> Path:
    """``<root>/images/<split…>/<video>`` for ``<root>/info/<split…>/<video>.json`` (the split may be
    several folders, e.g. ``100k/train``, or none); ``<folder>/images/<video>`` without an ``info`` folder."""
    folders = info_file.parent.parts
    if "info" not in folders:
        return info_file.parent / "images" / info_file.stem
    at = len(folders) - 1 - folders[::-1].index("info")
    return Path(*folders[:at], "images", *folders[at + 1:], info_file.stem)


def read_locations(path: Path, text: str, doc: Any) -> np.ndarray:
    """(N, 6) float64 rows ``timestamp_ms, latitude, longitude, course, speed, accuracy`` (NaN where
    an optional key is absent) from the parsed JSON ``doc``; ParseError with the JSON path otherwise."""
    if not isinstance(doc, dict):
        raise ParseError(path, f"expected a JSON object, found {type(doc).__name__}", line=1, field="$")
    locations = doc.get("locations")
    if not isinstance(locations, list):
        found = "nothing" if locations is None else type(locations).__name__
        raise ParseError(path, f"expected a list of locations, found {found}", field="locations",
                         line=_key_line(text, "locations"))
    if not locations:
        raise ParseError(path, "the clip has no locations", field="locations", line=_key_line(text, "locations"))
    table = np.array([_location_row(path, text, i, item) for i, item in enumerate(locations)], dtype=np.float64)
    back = np.flatnonzero(np.diff(table[:, 0]) <= 0)
    if len(back):
        i = int(back[0]) + 1
        raise ParseError(path, f"timestamps must increase: {int(table[i, 0])} follows {int(table[i - 1, 0])}",
                         field=f"locations[{i}].timestamp", line=_location_line(text, i, "timestamp"))
    return table


def _location_row(path: Path, text: str, i: int, item: Any) -> list[float]:
    """One location as [timestamp_ms, lat, lon, course, speed, accuracy]; ParseError naming ``locations[i]``."""
    if not isinstance(item, dict):
        raise ParseError(path, f"expected an object, found {type(item).__name__}", field=f"locations[{i}]",
                         line=_location_line(text, i))
    row = []
    for key in REQUIRED + OPTIONAL:
        value = item.get(key)
        if value is None and key in OPTIONAL:
            row.append(math.nan)
            continue
        number = _finite(value)
        if number is None:
            found = "nothing" if value is None else repr(value)[:40]
            raise ParseError(path, f"expected a finite number, found {found}", field=f"locations[{i}].{key}",
                             line=_location_line(text, i, key))
        row.append(number)
    if not (-90 <= row[1] <= 90 and -180 <= row[2] <= 180):
        raise ParseError(path, f"latitude/longitude ({row[1]}, {row[2]}) out of range", field=f"locations[{i}]",
                         line=_location_line(text, i, "latitude"))
    return row


def _finite(value: Any) -> float | None:
    """``value`` as a float if it is a finite JSON number (not a bool, not too large for a float)."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    try:
        number = float(value)
    except OverflowError:
        return None
    return number if math.isfinite(number) else None


def _headings(course: np.ndarray) -> tuple[np.ndarray | None, list[str]]:
    """(N,) headings in [0, 360) from the course; negative or absent courses take the nearest valid one."""
    ok = np.isfinite(course) & (course >= 0)
    if not ok.any():
        return None, ["no location has a course: no headings"]
    if ok.all():
        return np.mod(course, 360.0), []
    good = np.flatnonzero(ok)
    nearest = good[np.clip(np.searchsorted(good, np.arange(len(course))), 0, len(good) - 1)]
    filled = np.where(ok, course, course[nearest])
    return np.mod(filled, 360.0), [f"{int((~ok).sum())} locations without a course take the next valid one"]


def _origin(conf_origin: Any, table: np.ndarray) -> tuple[float, float, float]:
    """The ENU origin: conf ``origin_lla`` ([lat, lon] or [lat, lon, alt]) or the first location."""
    if conf_origin is None:
        return float(table[0, 1]), float(table[0, 2]), 0.0
    ok = (isinstance(conf_origin, list | tuple) and len(conf_origin) in (2, 3)
          and all(_finite(v) is not None for v in conf_origin))
    if not ok or not (-90 <= conf_origin[0] <= 90 and -180 <= conf_origin[1] <= 180):
        raise ConfError(f"parser 'bdd100k': origin_lla must be [lat, lon] or [lat, lon, alt], got {conf_origin!r}")
    alt = float(conf_origin[2]) if len(conf_origin) == 3 else 0.0
    return float(conf_origin[0]), float(conf_origin[1]), alt


def _key_line(text: str, key: str) -> int | None:
    """Line of the first ``"key":`` in the JSON text, or None."""
    m = re.search(rf'"{re.escape(key)}"\s*:', text)
    return None if m is None else text.count("\n", 0, m.start()) + 1


def _location_line(text: str, index: int, key: str | None = None) -> int | None:
    """Line where ``locations[index]`` (or its ``key``) starts in the JSON text, or None if not found.

    json gives positions only for syntax errors, so the array is walked element by element with
    ``raw_decode`` from the ``"locations"`` key; only called to report an error.
    """
    m = re.search(r'"locations"\s*:\s*\[', text)
    if m is None:
        return None
    decoder, pos, start, end = json.JSONDecoder(), _skip_ws(text, m.end()), 0, 0
    try:
        for _ in range(index + 1):
            start = pos
            _, end = decoder.raw_decode(text, pos)
            pos = _skip_ws(text, end)
            if text.startswith(",", pos):
                pos = _skip_ws(text, pos + 1)
    except ValueError:
        return None
    at = text.find(f'"{key}"', start, end) if key else -1
    return text.count("\n", 0, at if at >= 0 else start) + 1


def _skip_ws(text: str, pos: int) -> int:
    """Index of the first non-whitespace character of ``text`` at or after ``pos``."""
    m = _WS.match(text, pos)
    return pos if m is None else m.end()


def register(registry: Registry) -> None:
    registry.add_parser(Bdd100kParser)
