"""The trajectories under a folder (model/found.py, GET /api/found): recognised files only, every
level, inside the data root, with pose counts of what the server loaded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.errors import NotFoundError, PathError
from odoviz_server.model.found import FoundTrajectory, find_trajectories, poses_by_path
from odoviz_server.registry import Registry
from odoviz_server.settings import Settings

KITTI_LINE = "1 0 0 0 0 1 0 0 0 0 1 0\n"
TUM_LINE = "1.0 0 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n"


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    data = tmp_path / "data"
    (data / "kitti" / "poses").mkdir(parents=True)
    (data / "kitti" / "poses" / "00.txt").write_text(KITTI_LINE * 3)
    (data / "tum" / "deep" / "er").mkdir(parents=True)
    (data / "tum" / "deep" / "er" / "fr1.txt").write_text(TUM_LINE)
    (data / "README.txt").write_text("not a trajectory\n")
    (data / "demo.json").write_text('{"generator": "x"}\n')
    (data / "kitti" / "image_2").mkdir()
    (data / "kitti" / "image_2" / "000000.png").write_bytes(b"\x89PNG")
    (data / ".hidden.txt").write_text(TUM_LINE)
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "fr2.txt").write_text(TUM_LINE)
    os.symlink(outside, data / "escape")
    return data


def test_only_recognised_files_every_level(root: Path, registry: Registry) -> None:
    found = find_trajectories(root, "", registry)
    assert [(t.path, t.parser) for t in found.trajectories] == [("kitti/poses/00.txt", "kitti"),
                                                               ("tum/deep/er/fr1.txt", "tum")]
    assert not found.truncated
    assert find_trajectories(root, "tum", registry).trajectories[0].label("tum") == "deep/er/fr1.txt (tum)"
    assert find_trajectories(root, "", registry, recursive=False).trajectories == ()


def test_pose_counts_of_loaded_trajectories(root: Path, registry: Registry) -> None:
    known = poses_by_path([{"path": "kitti/poses/00.txt", "parser": "kitti", "poses": 3}, {"path": 1}])
    found = find_trajectories(root, "kitti", registry, known_poses=known)
    assert found.trajectories == (FoundTrajectory("kitti/poses/00.txt", "kitti", "KITTI Odometry", 3),)
    assert found.trajectories[0].label("kitti") == "poses/00.txt (kitti, 3 poses)"


def test_stays_inside_the_root(root: Path, registry: Registry) -> None:
    with pytest.raises(PathError):
        find_trajectories(root, "../", registry)
    with pytest.raises(PathError):
        find_trajectories(root, "escape", registry)
    with pytest.raises(NotFoundError):
        find_trajectories(root, "README.txt", registry)


def test_api_lists_them_and_the_counts_once_loaded(root: Path, tmp_path: Path) -> None:
    client = TestClient(create_app(Settings(data_root=root, state_dir=tmp_path / "state")))
    answer = client.get("/api/found")
    assert answer.status_code == 200
    assert [t["path"] for t in answer.json()["trajectories"]] == ["kitti/poses/00.txt", "tum/deep/er/fr1.txt"]
    assert answer.json()["trajectories"][0]["poses"] is None
    assert client.post("/api/trajectories", json={"path": "kitti/poses/00.txt"}).status_code == 200
    assert client.get("/api/found/kitti").json()["trajectories"][0]["poses"] == 3
    assert client.get("/api/found/README.txt").status_code == 404
    assert client.get("/api/found/escape").status_code == 403
