"""``meta.orientation_frame`` (issue 13): the parsers whose orientations are body-to-NED beside ENU/UTM
positions declare it, and the TUM/KITTI exports go by that field, not by the words of ``meta.frame``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.curation.text_exports import (
    ORIENTATION_AS_LOADED,
    ORIENTATION_NED_TO_ENU,
    export_orientations,
)
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import Registry

INS = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
TABLE = "oxford_robotcar/2014-12-10-18-10-50/2014-12-10-18-10-50.csv"
KITTI = "kitti_odometry/KITTI_00_gt.txt"


def st_lucia_run(root: Path) -> Path:
    """A two-record St Lucia GPS/INS log in its documented layout (no real sample exists)."""
    run = root / "st_lucia" / "190809_0845"
    run.mkdir(parents=True)
    t = 1250665500
    rows = [f"{t + i} 0 {-27.5 - 1e-4 * i:.9f} {153.0 + 2e-4 * i:.9f} 20.0 1 2 3 4 0.0 0.0 {math.radians(10 * i):.9f} 7"
            for i in range(3)]
    (run / "090819_0845_Ins0.log").write_text("\n".join(rows) + "\n")
    return run / "090819_0845_Ins0.log"


@pytest.fixture
def store(registry: Registry, tmp_path: Path) -> TrajectoryStore:
    return TrajectoryStore(registry, tmp_path / "cache")


@pytest.mark.parametrize("relative, parser", [(INS, "robotcar_ins"), (TABLE, "robotcar_image_table")])
def test_robotcar_parsers_declare_ned_orientations(store: TrajectoryStore, shared_data: Path, relative: str,
                                                   parser: str) -> None:
    traj = store.open(shared_data / relative, parser).trajectory
    assert traj.orientations_wxyz is not None
    assert traj.meta.orientation_frame == "ned"
    assert "NED" in traj.meta.frame  # and the text for people says so too


def test_st_lucia_declares_ned_orientations(store: TrajectoryStore, tmp_path: Path) -> None:
    traj = store.open(st_lucia_run(tmp_path), "st_lucia", {"camera_log": "none"}).trajectory
    assert traj.orientations_wxyz is not None and traj.meta.orientation_frame == "ned"


def test_frames_of_their_own_stay_as_loaded(store: TrajectoryStore, shared_data: Path) -> None:
    traj = store.open(shared_data / KITTI, "kitti").trajectory
    assert traj.meta.orientation_frame == "frame"
    assert export_orientations(traj)[1] == ORIENTATION_AS_LOADED


def test_exports_go_by_the_field_not_the_frame_text() -> None:
    n = 3
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1))

    def traj(frame: str, orientation_frame: str) -> Trajectory:
        meta = TrajectoryMeta(dataset="t", parser="t", parser_version="1", frame=frame,
                              origin_lla=(51.75, -1.25, 0.0), orientation_frame=orientation_frame)
        return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=np.zeros((n, 3)),
                          orientations_wxyz=q, meta=meta)

    ned, how = export_orientations(traj("ENU positions; plain words", "ned"))
    assert how == ORIENTATION_NED_TO_ENU
    # Body-to-NED identity: body x north, so in ENU the body's x axis is +y (north).
    w, x, y, z = ned[0]
    assert [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)] == pytest.approx([0.0, 1.0, 0.0])
    as_loaded, how = export_orientations(traj("orientations: body to local NED (words only)", "frame"))
    assert how == ORIENTATION_AS_LOADED and np.array_equal(as_loaded, q)
