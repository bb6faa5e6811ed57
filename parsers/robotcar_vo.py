"""Oxford RobotCar visual odometry (``<run>/vo/vo.csv``): relative poses between consecutive stereo
frames, chained into absolute poses in the frame of the first one.

Each row ``source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw`` is the SE(3) transform
T = [R | t] with R = Rz(yaw)·Ry(pitch)·Rx(roll) and t = (x, y, z) metres. As in the RobotCar SDK, the
absolute pose at row k's source timestamp is T_0·T_1·…·T_k; the first pose is the identity at row 0's
destination timestamp (the frame the first relative pose starts from), so N rows give N + 1 poses.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.io.textio import line_of_row
from odoviz_server.model.parser_base import Offsets, Progress, no_progress
from odoviz_server.model.rotations import euler_zyx_to_matrix, matrix_to_wxyz, yaw_deg_from_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.parsers._robotcar import STEREO, RobotCarParser, image_names, read_table
from odoviz_server.registry import Registry

COLUMNS = ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw")


def relative_transforms(xyz_rpy: np.ndarray) -> np.ndarray:
    """(N, 6) x, y, z (metres), roll, pitch, yaw (radians) to (N, 4, 4) SE(3) matrices."""
    t = np.zeros((len(xyz_rpy), 4, 4))
    t[:, :3, :3] = euler_zyx_to_matrix(xyz_rpy[:, 3], xyz_rpy[:, 4], xyz_rpy[:, 5])
    t[:, :3, 3] = xyz_rpy[:, :3]
    t[:, 3, 3] = 1.0
    return t


def chain(transforms: np.ndarray) -> np.ndarray:
    """Running products P_k = T_0·T_1·…·T_k of (N, 4, 4) transforms, as (N, 4, 4).

    A Hillis-Steele prefix scan: log2(N) batched matrix products instead of N small ones in Python.
    """
    p = np.array(transforms, np.float64)
    step = 1
    while step < len(p):
        p[step:] = p[:-step] @ p[step:]  # the right side is computed in full before assignment
        step *= 2
    return p


class RobotCarVoParser(RobotCarParser):
    name = "robotcar_vo"
    version = "1"
    description = ("Oxford RobotCar visual odometry (vo/vo.csv): relative stereo poses chained into "
                   "absolute poses in the frame of the first")
    file_patterns = ("vo.csv",)
    cameras = STEREO
    header = COLUMNS
    # The first pose's frame is the vehicle's (x forward, y right, z down): half a turn about x
    # puts it z-up for the viewer.
    default_offsets = Offsets(rotation_deg=(180.0, 0.0, 0.0))

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        self.resolve_conf(conf)
        progress(0.0, f"reading {path.name}")
        table = read_table(path, COLUMNS, int_cols=(0, 1), float_cols=range(2, 8), files=self.files)
        times = np.concatenate([table.columns[1][:1], table.columns[0]])
        if times[1] <= times[0]:
            # The chain starts at row 0's destination frame, which must come before its source frame.
            raise ParseError(path, f"destination_timestamp {times[0]} must precede source_timestamp {times[1]}",
                             line=line_of_row(table.data, 0, skip_lines=1), field="destination_timestamp")
        poses = np.concatenate([np.eye(4)[None], chain(relative_transforms(table.stack(range(2, 8))))])
        wxyz = matrix_to_wxyz(poses[:, :3, :3])
        progress(1.0, f"{len(times)} poses")
        return Trajectory(
            timestamps_s=times / 1e6, timestamps_us=times, positions_xyz_m=poses[:, :3, 3],
            orientations_wxyz=wxyz, headings_deg=yaw_deg_from_wxyz(wxyz), images=image_names(times, "stereo_centre"),
            meta=TrajectoryMeta(
                dataset=self.dataset, parser=self.name, parser_version=self.version, source_files=(str(path),),
                frame="VO frame of the first pose (x forward, y right, z down), metres; orientations: body "
                      "to that frame; headings: yaw about z (clockwise seen from above), 0 = initial forward",
                pose_source="VO relative poses chained (image timestamps)"))


def register(registry: Registry) -> None:
    registry.add_parser(RobotCarVoParser)
