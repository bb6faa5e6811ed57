"""The bounded folder search the review and HTMap plugins share."""

from __future__ import annotations

import os
from pathlib import Path

from odoviz_server.io.folders import find_folders


def has_marker(entries: list[os.DirEntry[str]]) -> bool:
    return any(e.name == "marker.txt" for e in entries)


def tree(root: Path, folders: list[str]) -> None:
    for folder in folders:
        (root / folder).mkdir(parents=True, exist_ok=True)
        (root / folder / "marker.txt").write_text("x")


def test_breadth_first_sorted_skipping_hidden_and_symlinks(tmp_path: Path) -> None:
    tree(tmp_path, ["b", "a/deep", ".hidden", "c"])
    (tmp_path / "link").symlink_to(tmp_path / "a", target_is_directory=True)
    found, truncated = find_folders(tmp_path, has_marker, max_depth=3)
    assert [f.path.relative_to(tmp_path).as_posix() for f in found] == ["b", "c", "a/deep"] and not truncated
    assert [e.name for e in found[0].entries] == ["marker.txt"]


def test_every_bound_says_truncated(tmp_path: Path) -> None:
    tree(tmp_path, ["a/b/c", "x", "y", "z"])
    found, truncated = find_folders(tmp_path, has_marker, max_depth=1)
    assert {f.path.name for f in found} == {"x", "y", "z"} and truncated  # a/b left unvisited
    found, truncated = find_folders(tmp_path, has_marker, max_depth=5, max_found=2)
    assert len(found) == 2 and truncated
    found, truncated = find_folders(tmp_path, has_marker, max_depth=5, max_dirs=1)
    assert found == [] and truncated
    assert find_folders(tmp_path, has_marker, max_depth=5, budget_s=-1.0) == ([], True)
