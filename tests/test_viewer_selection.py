"""The info panel's text of a selected pose, and how poses are placed in the z-up scene."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.demo import generate
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.viewer.geometry import apply_offsets
from odoviz_server.viewer.layers import sizes_for, view_offsets
from odoviz_server.viewer.selection import NONE, details_markdown, pose_details


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[TrajectoryStore, Path]:
    root = generate(tmp_path_factory.mktemp("sel") / "demo", images=False)
    return TrajectoryStore(build_registry(use_entry_points=False), root / ".." / "cache"), root


def open_(store: tuple[TrajectoryStore, Path], relative: str) -> LoadedTrajectory:
    return store[0].open(store[1] / relative)


def test_details_with_gps(store: tuple[TrajectoryStore, Path]) -> None:
    loaded = open_(store, "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv")
    rows = dict(pose_details(loaded, 10))
    assert list(rows)[:8] == ["Index", "Timestamp", "Lat", "Lon", "Alt", "Heading", "Position", "Image name"]
    assert rows["Index"].startswith("10 ")
    lat = float(rows["Lat"].rstrip("°"))
    assert lat == pytest.approx(loaded.trajectory.gps_lla[10, 0], abs=1e-6)
    assert "UTC" in rows["Timestamp"] and rows["Image name"] != NONE
    text = details_markdown(loaded, 10, "1: ins.csv")
    assert "| Index | 10" in text and "openstreetmap.org" in text and "map_action=pano" in text


def test_details_without_gps(store: tuple[TrajectoryStore, Path]) -> None:
    loaded = open_(store, "kitti/poses/00.txt")
    rows = dict(pose_details(loaded, 3))
    assert rows["Lat"] == rows["Lon"] == rows["Alt"] == NONE
    text = details_markdown(loaded, 3, "kitti")
    assert "openstreetmap" not in text
    # Both path lengths, the ground plane named as KITTI's camera frame declares it.
    summary = loaded.summary
    assert f"Length: 3D {summary['path_length_3d_m']:.1f} m · ground plane x-z (up -y) " \
           f"{summary['path_length_ground_m']:.1f} m" in text


def test_scene_is_z_up_for_every_demo_format(store: tuple[TrajectoryStore, Path]) -> None:
    """Each parser's ground plane ends up horizontal, so time on z never replaces a ground coordinate."""
    for relative in ("oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv", "kitti/poses/00.txt",
                     "new_college/ImageCollectionCoordinates.txt", "cmu_seasons/slice2/model.nvm"):
        loaded = open_(store, relative)
        xyz = loaded.trajectory.positions_xyz_m[loaded.trajectory.valid]
        view = apply_offsets(xyz, view_offsets(loaded.parser))
        a, b = loaded.parser.ground_axes
        ground_span = np.ptp(xyz[:, [a, b]], axis=0)
        assert np.allclose(np.sort(np.ptp(view[:, :2], axis=0)), np.sort(ground_span), rtol=1e-9), relative


def test_sizes_grow_with_the_scene() -> None:
    assert sizes_for(100.0)[1] < sizes_for(2000.0)[1]
    assert sizes_for(0.0)[1] > 0 and sizes_for(1e9)[1] <= 40.0
