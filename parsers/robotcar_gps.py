"""Oxford RobotCar raw GPS (``<run>/gps/gps.csv``, 5 Hz): poses at the image timestamps interpolated
from the GPS fixes, or the fixes themselves. GPS has no attitude: headings are the course over ground.

Positions come from the northing/easting/down columns as for the INS (``robotcar_ins.utm_positions``);
latitude/longitude stay as ``gps_lla`` (the map, GPS-based matching).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.parsers._robotcar import (
    RECORDS_CONF,
    Records,
    RobotCarParser,
    build_trajectory,
    read_table,
)
from odoviz_server.parsers.robotcar_ins import utm_positions
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "num_satellites", "latitude", "longitude", "altitude", "latitude_sigma",
           "longitude_sigma", "altitude_sigma", "northing", "easting", "down", "utm_zone")
#: latitude, longitude, altitude: the columns of gps_lla (and of the course over ground).
LLA = (2, 3, 4)
#: LLA plus northing, easting, down: the columns read as numbers.
USED = (*LLA, 8, 9, 10)
#: Steps shorter than this (metres) keep the previous course: a standing car's fixes jitter.
MIN_COURSE_STEP_M = 0.5
_EARTH_RADIUS_M = 6_378_137.0


def course_over_ground_deg(lla: np.ndarray, min_step_m: float = MIN_COURSE_STEP_M) -> np.ndarray:
    """(N,) heading in degrees clockwise from north of the step from each fix to the next.

    Args:
        lla: (N, 3) latitude, longitude (degrees), altitude (metres).
        min_step_m: steps shorter than this hold the last longer step's course (the first fixes take
            the first such course; 0 everywhere if the receiver never moved that far).
    """
    lat = np.radians(lla[:, 0])
    d_north = np.diff(lat) * _EARTH_RADIUS_M
    d_east = np.diff(np.radians(lla[:, 1])) * np.cos(lat[:-1]) * _EARTH_RADIUS_M
    course = np.mod(np.degrees(np.arctan2(d_east, d_north)), 360.0)
    moving = np.hypot(d_east, d_north) >= min_step_m
    if not moving.any():
        return np.zeros(len(lla))
    last = np.maximum.accumulate(np.where(moving, np.arange(len(course)), -1))
    last[last < 0] = int(np.argmax(moving))
    held = course[last]
    return np.append(held, held[-1])


class RobotCarGpsParser(RobotCarParser):
    name = "robotcar_gps"
    version = "2"
    description = ("Oxford RobotCar raw GPS (gps/gps.csv): poses interpolated at the image timestamps, "
                   "else the 5 Hz fixes; heading = course over ground")
    file_patterns = ("gps.csv",)
    header = COLUMNS
    default_conf = RECORDS_CONF

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        progress(0.0, f"reading {path.name}")
        table = read_table(path, COLUMNS, int_cols=(0,), float_cols=USED, files=self.files)
        c = table.columns
        rec = Records(timestamps_us=c[0], lla=(c[2], c[3], c[4]), headings_deg=course_over_ground_deg(table.stack(LLA)))
        note = f"headings: course over ground between fixes (held while a step is under {MIN_COURSE_STEP_M} m)"
        trajectory = build_trajectory(self, path, conf, rec, "GPS", "no orientations (GPS only)", progress, (note,))
        return utm_positions(trajectory, c[0], (c[2][0], c[3][0]), (c[8], c[9], c[10]), conf["origin_lla"])


def register(registry: Registry) -> None:
    registry.add_parser(RobotCarGpsParser)
