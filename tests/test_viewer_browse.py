"""The viewer's file browser: listings confined to the data root, navigation, image files hidden."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from odoviz_server.errors import NotFoundError, PathError
from odoviz_server.viewer.browse import HERE, UP, list_folder, navigate, normalise


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    (tmp_path / "run" / "gps").mkdir(parents=True)
    (tmp_path / "run" / "gps" / "ins.csv").write_text("x")
    (tmp_path / "run" / "stereo").mkdir()
    (tmp_path / "run" / "stereo" / "0001.png").write_bytes(b"")
    (tmp_path / "run" / "times.txt").write_text("0")
    (tmp_path / ".hidden").write_text("")
    outside = tmp_path.parent / f"{tmp_path.name}-outside"
    outside.mkdir()
    os.symlink(outside, tmp_path / "escape")
    return tmp_path


def test_listing_of_the_root_and_a_folder(root: Path) -> None:
    top = list_folder(root, "")
    assert top.folders == ("run",) and top.files == ()  # the symlink out of the root and dot files are left out
    assert top.folder_options() == (HERE, "run/")
    run = list_folder(root, "run")
    assert run.folders == ("gps", "stereo") and run.files == ("times.txt",)
    assert run.folder_options() == (HERE, UP, "gps/", "stereo/")
    assert run.file_path("times.txt") == "run/times.txt"
    assert list_folder(root, "run/stereo").files == ()  # images are never trajectories


def test_navigation(root: Path) -> None:
    assert navigate("", "run/") == "run"
    assert navigate("run", "gps/") == "run/gps"
    assert navigate("run/gps", UP) == "run"
    assert navigate("run", UP) == ""
    assert navigate("run", HERE) == "run"
    assert normalise("/a//b/./") == "a/b"


def test_listing_stays_in_the_root(root: Path) -> None:
    with pytest.raises(PathError):
        list_folder(root, "../")
    with pytest.raises(PathError):
        list_folder(root, "escape")
    with pytest.raises(NotFoundError):
        list_folder(root, "run/times.txt")
    with pytest.raises(NotFoundError):
        list_folder(root, "nowhere")
