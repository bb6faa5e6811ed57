"""Oxford RobotCar INS (``<run>/gps/ins.csv``, 50 Hz fused GPS+INS): poses at the stereo (or mono)
image timestamps, interpolated from the INS records, or the records themselves (docs/methods.md §1)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.parsers._robotcar import (
    NED_BODY,
    RECORDS_CONF,
    Records,
    RobotCarParser,
    build_trajectory,
    read_table,
)
from odoviz_server.registry import Registry

COLUMNS = ("timestamp", "ins_status", "latitude", "longitude", "altitude", "northing", "easting", "down",
           "utm_zone", "velocity_north", "velocity_east", "velocity_down", "roll", "pitch", "yaw")
#: latitude, longitude, altitude, roll, pitch, yaw: the only columns read as numbers.
USED = (2, 3, 4, 12, 13, 14)


class RobotCarInsParser(RobotCarParser):
    name = "robotcar_ins"
    version = "1"
    description = ("Oxford RobotCar INS (gps/ins.csv): poses interpolated at the image timestamps "
                   "(stereo.timestamps or the image folder), else the 50 Hz INS records")
    file_patterns = ("ins.csv",)
    header = COLUMNS
    default_conf = RECORDS_CONF

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        progress(0.0, f"reading {path.name}")
        table = read_table(path, COLUMNS, int_cols=(0,), float_cols=USED, files=self.files)
        c = table.columns
        # yaw is the heading in radians, 0 = north, clockwise seen from above (NED).
        rec = Records(timestamps_us=c[0], lla=(c[2], c[3], c[4]), headings_deg=np.mod(np.degrees(c[14]), 360.0),
                      rpy_rad=(c[12], c[13], c[14]))
        return build_trajectory(self, path, conf, rec, "INS", NED_BODY, progress)


def register(registry: Registry) -> None:
    registry.add_parser(RobotCarInsParser)
