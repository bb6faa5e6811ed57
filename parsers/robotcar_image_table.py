"""Oxford RobotCar per-image pose table (``<run>/<run>.csv``): one INS record joined to each image.

The table OdoViz's own RobotCar examples read: the INS columns of ``gps/ins.csv`` (``ins_status`` …
``yaw``) with, in front, ``image_name`` (the image's µs timestamp, which is its file name
``<µs>.png``), ``gpstimestamp`` (the µs timestamp of the INS record joined to it) and ``time_diff``
(µs between the two). Each row is one pose at its image's time, with that record's position and
orientation as they are (no interpolation: the join was made when the table was written). Positions
come from the northing/easting/down columns as for ``gps/ins.csv`` (``robotcar_ins.utm_positions``).
Images are ``<run>/stereo/centre/<image_name>.png`` (conf ``camera`` picks another folder), the run
being the table's folder.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from odoviz_server.model.geo import lla_to_enu
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.rotations import euler_zyx_to_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.parsers._robotcar import (
    DATASET,
    NED_BODY,
    RobotCarParser,
    image_names,
    read_only,
    read_table,
)
from odoviz_server.parsers.robotcar_ins import utm_positions
from odoviz_server.registry import Registry

COLUMNS = ("image_name", "gpstimestamp", "time_diff", "ins_status", "latitude", "longitude", "altitude",
           "northing", "easting", "down", "utm_zone", "velocity_north", "velocity_east", "velocity_down",
           "roll", "pitch", "yaw")
#: image_name, gpstimestamp, time_diff: exact int64 µs.
INTS = (0, 1, 2)
#: latitude, longitude, altitude, northing, easting, down, roll, pitch, yaw.
FLOATS = (4, 5, 6, 7, 8, 9, 14, 15, 16)
#: Ends with "records" on purpose: utm_positions then takes the UTM columns row by row (t.indices).
POSE_SOURCE = "per-image INS records"


class RobotCarImageTableParser(RobotCarParser):
    name = "robotcar_image_table"
    version = "1"
    description = ("Oxford RobotCar per-image pose table (<run>/<run>.csv: image_name, gpstimestamp, "
                   "time_diff, then the INS columns): one pose per image, images under stereo/centre")
    file_patterns = ("*.csv",)
    header = COLUMNS
    default_conf: ClassVar[Mapping[str, Any]] = {"camera": "stereo_centre", "origin_lla": None}

    @classmethod
    def companions(cls, path: Path, conf: Mapping[str, Any]) -> Sequence[Path]:
        """None: the poses come from the table alone (images are looked up when shown)."""
        return ()

    @classmethod
    def companion_folder(cls, path: Path) -> Path:
        """The run folder, the table's own: the image folders are in it."""
        return path.parent

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        progress(0.0, f"reading {path.name}")
        c = read_table(path, COLUMNS, int_cols=INTS, float_cols=FLOATS, files=self.files).columns
        t_us = c[0]
        lla = np.column_stack([c[4], c[5], c[6]])
        given = conf["origin_lla"]
        origin = (float(given[0]), float(given[1]), float(given[2])) if given is not None else \
            (float(lla[0, 0]), float(lla[0, 1]), float(lla[0, 2]))
        gap_ms = float(np.max(np.abs(c[2]))) / 1e3
        meta = TrajectoryMeta(
            dataset=DATASET, parser=self.name, parser_version=self.version, source_files=(str(path),),
            origin_lla=origin, pose_source=POSE_SOURCE,
            notes=(f"{len(t_us)} images, each with the INS record the table joined to it "
                   f"(at most {gap_ms:.1f} ms apart, time_diff)",),
            frame=f"positions: ENU metres (x east, y north, z up) about origin_lla; {NED_BODY}",
            orientation_frame="ned")
        n = len(t_us)
        trajectory = Trajectory(
            timestamps_s=read_only(t_us / 1e6), timestamps_us=read_only(np.ascontiguousarray(t_us)),
            positions_xyz_m=read_only(lla_to_enu(lla, origin)), gps_lla=read_only(lla),
            headings_deg=read_only(np.mod(np.degrees(c[16]), 360.0)),  # yaw: 0 = north, clockwise (NED)
            orientations_wxyz=read_only(euler_zyx_to_wxyz(c[14], c[15], c[16])),
            valid=read_only(np.ones(n, bool)), indices=read_only(np.arange(n)),
            images=image_names(t_us, conf["camera"]), meta=meta)
        progress(1.0, f"{n} poses")
        return utm_positions(trajectory, c[1], (float(c[4][0]), float(c[5][0])), (c[7], c[8], c[9]),
                             conf["origin_lla"])


def register(registry: Registry) -> None:
    registry.add_parser(RobotCarImageTableParser)
