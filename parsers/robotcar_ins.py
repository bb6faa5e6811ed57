"""Oxford RobotCar INS (``<run>/gps/ins.csv``, 50 Hz fused GPS+INS): poses at the stereo (or mono)
image timestamps, interpolated from the INS records, or the records themselves (docs/methods.md §1).

Positions come from the file's northing/easting/down columns (UTM metres printed to the µm), as the
RobotCar SDK takes them, not from latitude/longitude, which the file prints with 6 decimals (a grid
of 0.11 m × 0.07 m at Oxford): :func:`utm_positions`. Latitude/longitude stay as ``gps_lla`` for the
map and for GPS-based matching.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import pyproj

from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.io.textio import decimal_names, fast_numeric_columns
from odoviz_server.model.geo import lla_to_enu, utm_epsg, wrap_360
from odoviz_server.model.interpolate import Bracket, bracket, lerp
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.parsers._robotcar import (
    CAMERA_DIRS,
    DATASET,
    NED_BODY,
    RECORDS_CONF,
    STEREO,
    Records,
    RobotCarParser,
    check_header,
    image_names,
    read_only,
    read_table,
    resolve_origin,
    select_poses,
)
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "northing", "easting", "down",
           "utm_zone", "velocity_north", "velocity_east", "velocity_down", "roll", "pitch", "yaw")
#: latitude, longitude, altitude, northing, easting, down, roll, pitch, yaw: the columns read as numbers.
USED = (2, 3, 4, 5, 6, 7, 12, 13, 14)
#: Largest distance (m) between the first record's northing/easting and its latitude/longitude
#: projected to UTM for the UTM columns to be used: latitude/longitude carry 0.11 m of rounding;
#: a file whose UTM columns are zero or of another zone falls back to latitude/longitude.
UTM_AGREEMENT_M = 2.0


class RobotCarInsParser(RobotCarParser):
    name = "robotcar_ins"
    version = "2"
    description = ("Oxford RobotCar INS (gps/ins.csv): poses interpolated at the image timestamps "
                   "(stereo.timestamps or the image folder), else the 50 Hz INS records")
    file_patterns = ("ins.csv",)
    header = COLUMNS
    default_conf = RECORDS_CONF

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        progress(0.0, f"reading {path.name}")
        c = read_ins_columns(path, self.files)
        # yaw is the heading in radians, 0 = north, clockwise seen from above (NED); wrap_360 is
        # np.mod(·, 360) without its division (the same numbers).
        rec = Records(timestamps_us=c[0], lla=(c[2], c[3], c[4]), headings_deg=wrap_360(np.degrees(c[14])),
                      rpy_rad=(c[12], c[13], c[14]))
        ned = (c[5], c[6], c[7])
        # Positions from latitude/longitude (pyproj over every pose) only where the UTM columns
        # will not replace them; otherwise a placeholder that utm_positions overwrites.
        _, miss = _utm_check((c[2][0], c[3][0]), ned)
        trajectory, b = _build_trajectory(self, path, conf, rec, progress, from_lla=not miss <= UTM_AGREEMENT_M)
        # The INS roll/pitch/yaw are body-to-NED (true north), beside ENU/UTM positions: say so for exports.
        trajectory = trajectory.replace(meta=dataclasses.replace(trajectory.meta, orientation_frame="ned"))
        return utm_positions(trajectory, c[0], (c[2][0], c[3][0]), ned, conf["origin_lla"], b)


def _build_trajectory(parser: RobotCarParser, path: Path, conf: Mapping[str, Any], rec: Records,
                      progress: Progress, from_lla: bool = True) -> tuple[Trajectory, Bracket | None]:
    """``_robotcar.build_trajectory(parser, path, conf, rec, "INS", NED_BODY, progress)``, the same
    trajectory, with the image names built by ``textio.decimal_names`` (several times faster than
    ``image_names`` for RobotCar's 16-digit µs; that is the fallback for other stamps).

    ``from_lla=False``: positions are zeros, for a caller that replaces them (:func:`utm_positions`),
    which saves the ENU projection of every pose. Returns the trajectory and where its poses lie
    among the records (None for poses at the records), for :func:`utm_positions`."""
    poses, source, notes = select_poses(path, rec, conf, "INS", progress, parser.files)
    origin = resolve_origin(conf["origin_lla"], rec)
    images = _image_names(poses.timestamps_us, conf["camera"]) if source == "image timestamps" else {}
    meta = TrajectoryMeta(
        dataset=DATASET, parser=parser.name, parser_version=parser.version,
        source_files=(str(path),), origin_lla=origin, pose_source=source, notes=tuple(notes),
        frame=f"positions: ENU metres (x east, y north, z up) about origin_lla; {NED_BODY}")
    progress(1.0, f"{len(poses.valid)} poses")
    q = poses.orientations_wxyz
    trajectory = Trajectory(
        timestamps_s=read_only(poses.timestamps_us / 1e6),
        timestamps_us=read_only(np.ascontiguousarray(poses.timestamps_us)),
        positions_xyz_m=read_only(lla_to_enu(poses.lla, origin) if from_lla else np.zeros((len(poses.valid), 3))),
        gps_lla=read_only(poses.lla),
        headings_deg=read_only(poses.headings_deg), orientations_wxyz=None if q is None else read_only(q),
        valid=read_only(poses.valid), indices=read_only(poses.indices), images=images, meta=meta)
    return trajectory, poses.bracket


def _image_names(timestamps_us: np.ndarray, camera: str) -> dict[str, np.ndarray]:
    """``_robotcar.image_names``: camera -> (M,) ``<dir>/<µs>.png`` for the cameras sharing ``camera``'s frames."""
    cams = STEREO if camera in STEREO else (camera,)
    built = decimal_names(timestamps_us, [CAMERA_DIRS[cam] + "/" for cam in cams], ".png")
    return image_names(timestamps_us, camera) if built is None else dict(zip(cams, built, strict=True))


def read_ins_columns(path: Path, files: ConfinedFiles) -> dict[int, np.ndarray]:
    """Column index -> (R,) values of ``ins.csv``: int64 timestamps, float64 :data:`USED` columns.

    A clean file is read by polars (``textio.fast_numeric_columns``, about 2.5x faster than numpy's
    tokenizer); anything else, and any file when polars is not installed, by ``read_table``,
    which names the line and field of what is wrong (the bytes are read a second time only then).
    """
    data = files.read_text_bytes(path)
    check_header(path, data, COLUMNS)
    fast = fast_numeric_columns(data, len(COLUMNS), (0,), USED, skip_lines=1)
    if fast is not None:
        return fast
    return read_table(path, COLUMNS, int_cols=(0,), float_cols=USED, files=files).columns


def utm_positions(t: Trajectory, record_us: np.ndarray, first_lat_lon: tuple[float, float],
                  ned: tuple[np.ndarray, np.ndarray, np.ndarray], origin_lla: list[float] | None,
                  at: Bracket | None = None) -> Trajectory:
    """``t`` (as :func:`build_trajectory` made it from latitude/longitude) with positions from the
    records' UTM columns. Shared by the INS and GPS parsers.

    Args:
        t: poses at the records (``t.indices`` are record rows) or at image times (``t.timestamps_us``),
            where the UTM columns are interpolated linearly as latitude/longitude were.
        record_us: (R,) int64 record timestamps.
        first_lat_lon: latitude, longitude (degrees) of the first record: its UTM zone is used.
        ned: (R,) northing, easting and down columns, metres.
        origin_lla: conf ``origin_lla``, or None for the first record.
        at: ``bracket(record_us, t.timestamps_us)`` when the caller has it already (it is not
            computed again).
    Returns:
        ``t`` with ``positions_xyz_m`` = (easting − E0, northing − N0, −down − up0): x grid east,
        y grid north, z up. The origin (E0, N0, up0) is conf ``origin_lla`` projected to the zone,
        else the first record's own UTM values; ``meta.origin_lla`` is then that point converted
        back to latitude/longitude (more digits than the file prints), so that passing it to another
        run's conf puts both runs in one frame to the millimetre. ``t`` is returned with only a note
        added when the first record's UTM columns lie over :data:`UTM_AGREEMENT_M` from its
        latitude/longitude (zeros, another zone).
    """
    northing, easting, down = ned
    epsg, miss = _utm_check(first_lat_lon, ned)
    if not miss <= UTM_AGREEMENT_M:
        note = (f"positions from latitude/longitude: the first record's northing/easting lie {miss:.3g} m "
                f"from its latitude/longitude in UTM (EPSG:{epsg})")
        return t.replace(meta=dataclasses.replace(t.meta, notes=(*t.meta.notes, note)))
    if origin_lla is None:
        e0, n0, up0 = float(easting[0]), float(northing[0]), -float(down[0])
        lon0, lat0 = _utm_to_lonlat(epsg).transform(e0, n0)
        origin = (float(lat0), float(lon0), up0)
    else:
        lat, lon, up0 = (float(v) for v in origin_lla)
        e, n = _lonlat_to_utm(epsg).transform(lon, lat)
        e0, n0, origin = float(e), float(n), (lat, lon, up0)
    if t.meta.pose_source.endswith("records"):
        rows = t.indices
        east, north, up = easting[rows], northing[rows], -down[rows]
    else:
        query_us = t.timestamps_us if t.timestamps_us is not None else np.round(t.timestamps_s * 1e6).astype(np.int64)
        b = bracket(record_us, query_us) if at is None else at
        east, north, up = lerp(easting, b), lerp(northing, b), -lerp(down, b)
    positions = np.empty((len(east), 3))
    for axis, (values, zero) in enumerate(((east, e0), (north, n0), (up, up0))):
        np.subtract(values, zero, out=positions[:, axis])
    positions.flags.writeable = False  # fresh: Trajectory need not copy it
    frame = t.meta.frame.replace(
        "positions: ENU metres (x east, y north, z up) about origin_lla",
        f"positions: UTM metres (EPSG:{epsg}: x grid east, y grid north, z up) about origin_lla, from the "
        f"file's northing/easting/down; grid north is {_convergence_deg(origin[0], origin[1], epsg):.2f}° "
        "east of true north here")
    return t.replace(positions_xyz_m=positions, meta=dataclasses.replace(t.meta, origin_lla=origin, frame=frame))


def _utm_check(first_lat_lon: tuple[float, float], ned: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[int, float]:
    """(EPSG code of the first record's UTM zone, distance in metres between its northing/easting
    columns and its latitude/longitude projected to that zone)."""
    northing, easting, _ = ned
    epsg = utm_epsg(float(first_lat_lon[0]), float(first_lat_lon[1]))
    e_check, n_check = _lonlat_to_utm(epsg).transform(float(first_lat_lon[1]), float(first_lat_lon[0]))
    return epsg, math.hypot(float(e_check) - float(easting[0]), float(n_check) - float(northing[0]))


@lru_cache(maxsize=8)
def _utm_to_lonlat(epsg: int) -> pyproj.Transformer:
    return pyproj.Transformer.from_crs(epsg, 4326, always_xy=True)


@lru_cache(maxsize=8)
def _lonlat_to_utm(epsg: int) -> pyproj.Transformer:
    """``geo.lla_to_utm``'s transformer, made once per zone (making one costs milliseconds)."""
    return pyproj.Transformer.from_crs(4326, epsg, always_xy=True)


def _convergence_deg(lat: float, lon: float, epsg: int) -> float:
    """Meridian convergence (degrees): the angle from true north to grid north at (lat, lon), positive
    where grid north lies east of true north (east of the zone's central meridian in the north)."""
    central = (epsg % 100) * 6.0 - 183.0
    return math.degrees(math.atan(math.tan(math.radians(lon - central)) * math.sin(math.radians(lat))))


def register(registry: Registry) -> None:
    registry.add_parser(RobotCarInsParser)
