"""The trajectories under a data-root folder: the files some parser recognises, found by walking it.

The viewer's Data folder and the data-root page (``/``, through ``GET /api/found``) offer these
instead of every file: a user meets ``README.txt`` or ``demo.json`` nowhere a trajectory is expected.
Recognising a file is the registry's detection (each parser's content sniffer plus path keywords,
on the head of the file), so a new parser plugin's files are found with no change here. Images (and
the binary files that come in thousands beside them, :data:`SKIPPED_SUFFIXES`) are skipped unread; symlinks leading out of the data root and hidden
entries are left out; the walk is bounded in depth and in entries visited, so a folder of 100,000
images costs one directory listing and no reads.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from odoviz_server.errors import NotFoundError, OdovizError
from odoviz_server.model.trajectory_store import ParserLookup
from odoviz_server.paths import resolve_in_root

#: Suffixes that are never trajectories (not even read): images, and the binary files that sit
#: beside them in thousands (lidar scans, arrays, archives, videos).
SKIPPED_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm", ".webp",
                            ".bin", ".npy", ".npz", ".pcd", ".ply", ".mat", ".zip", ".gz", ".tar", ".mp4",
                            ".avi", ".mkv", ".h5", ".pt", ".pth"})
#: Folder levels below the one asked for that are walked.
MAX_DEPTH = 6
#: Folders and non-image files looked at in one walk at most (image files cost only their listing
#: and count towards :data:`MAX_LISTED`); past either the answer says ``truncated``.
MAX_VISITED = 2_000
MAX_LISTED = 500_000
#: Trajectories reported at most.
MAX_FOUND = 500


@dataclass(frozen=True)
class FoundTrajectory:
    """A recognised file: ``path`` relative to the data root (``/``-separated), the ``parser`` that
    would read it and its ``dataset``; ``poses`` when this server has loaded it already, else None."""

    path: str
    parser: str
    dataset: str
    poses: int | None = None

    def label(self, folder: str = "") -> str:
        """What a chooser shows: the path below ``folder``, the parser, and the pose count if known."""
        shown = self.path[len(folder) + 1:] if folder and self.path.startswith(folder + "/") else self.path
        count = f", {self.poses:,} poses" if self.poses is not None else ""
        return f"{shown} ({self.parser}{count})"


@dataclass(frozen=True)
class Found:
    """The trajectories under ``folder`` ("" = the root), in path order; ``truncated`` when the walk
    stopped at :data:`MAX_VISITED` entries or :data:`MAX_FOUND` trajectories."""

    folder: str
    trajectories: tuple[FoundTrajectory, ...]
    truncated: bool = False


def find_trajectories(root: Path, folder: str, lookup: ParserLookup, *, recursive: bool = True,
                      known_poses: Mapping[tuple[str, str], int] | None = None) -> Found:
    """The files under data-root ``folder`` that a parser of ``lookup`` recognises.

    Args:
        root: the data root.
        folder: ``/``-separated, relative to ``root`` ("" = the root).
        lookup: the parsers (the registry).
        recursive: walk sub-folders too (to :data:`MAX_DEPTH`), else this folder's files only.
        known_poses: (path, parser name) -> pose count of the trajectories already loaded
            (``TrajectoryStore.summaries()``).

    Raises:
        PathError: ``folder`` lies outside the data root.
        NotFoundError: it is not a folder.
    """
    start = resolve_in_root(root, folder)
    if not start.is_dir():
        raise NotFoundError(f"{folder!r} is not a folder")
    base = Path(os.path.realpath(root))
    known = known_poses or {}
    rel_start = "/".join(p for p in folder.split("/") if p and p != ".")
    found: list[FoundTrajectory] = []
    visited = listed = 0
    truncated = False
    stack: list[tuple[str, int]] = [(rel_start, 0)]
    while stack and not truncated:
        rel, depth = stack.pop()
        try:
            with os.scandir(base / rel if rel else base) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError:
            continue
        subfolders = []
        listed += len(entries)
        for entry in entries:
            if PurePosixPath(entry.name).suffix.lower() in SKIPPED_SUFFIXES or entry.name.startswith("."):
                continue
            visited += 1
            if visited > MAX_VISITED or listed > MAX_LISTED or len(found) >= MAX_FOUND:
                truncated = True
                break
            if not _inside(entry, base):
                continue
            child = f"{rel}/{entry.name}" if rel else entry.name
            if entry.is_dir():
                if recursive and depth < MAX_DEPTH:
                    subfolders.append(child)
            elif entry.is_file():
                hit = _recognise(lookup, Path(root) / child)
                if hit is not None:
                    found.append(FoundTrajectory(child, hit[0], hit[1], known.get((child, hit[0]))))
        stack.extend((sub, depth + 1) for sub in reversed(subfolders))
    found.sort(key=lambda t: t.path)
    return Found(rel_start, tuple(found), truncated)


def _recognise(lookup: ParserLookup, path: Path) -> tuple[str, str] | None:
    """(parser name, dataset) of the parser that would read ``path``, None when none does."""
    try:
        parser = lookup.detect(path)  # the path as named: its folders carry the parsers' keywords
    except (OdovizError, OSError):
        return None
    return parser.name, parser.dataset


def _inside(entry: os.DirEntry[str], base: Path) -> bool:
    try:
        return not entry.is_symlink() or Path(os.path.realpath(entry.path)).is_relative_to(base)
    except OSError:
        return False


def poses_by_path(summaries: list[dict[str, object]]) -> dict[tuple[str, str], int]:
    """(path, parser) -> poses of loaded trajectories' summaries (``TrajectoryStore.summaries()``)."""
    out: dict[tuple[str, str], int] = {}
    for s in summaries:
        path, parser, poses = s.get("path"), s.get("parser"), s.get("poses")
        if isinstance(path, str) and isinstance(parser, str) and isinstance(poses, int):
            out[(path, parser)] = poses
    return out
