"""Bounded searches of the data root for the folders that hold some kind of file (top-k review
inputs, HTMap results), so a page or a viewer folder can offer them without the user typing paths.

Breadth first (sorted by name at each level), never entering hidden folders or following symlinked
ones, and stopped by depth, folders visited, folders found and wall time: a lab's data root may be
large or on a slow network file system.
"""

from __future__ import annotations

import os
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class FoundFolder:
    """A folder that holds what was searched for, with its entries (sorted by name)."""

    path: Path
    entries: Sequence[os.DirEntry[str]]


def find_folders(start: Path, holds: Callable[[Sequence[os.DirEntry[str]]], bool], *, max_depth: int,
                 max_dirs: int = 2000, max_found: int = 100, budget_s: float = 2.0
                 ) -> tuple[list[FoundFolder], bool]:
    """The folders at most ``max_depth`` below ``start`` whose entries satisfy ``holds``.

    Returns:
        (the folders found, truncated): truncated is True when a bound stopped the search, or when
        folders below ``max_depth`` were left unvisited.
    """
    deadline = time.monotonic() + budget_s
    found: list[FoundFolder] = []
    queue: deque[tuple[Path, int]] = deque([(Path(start), 0)])
    visited, deeper = 0, False
    while queue:
        if visited >= max_dirs or len(found) >= max_found or time.monotonic() > deadline:
            return found, True
        folder, depth = queue.popleft()
        visited += 1
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError:
            continue
        if holds(entries):
            found.append(FoundFolder(folder, entries))
        below = [Path(e.path) for e in entries if not e.name.startswith(".") and e.is_dir(follow_symlinks=False)]
        if depth < max_depth:
            queue.extend((p, depth + 1) for p in below)
        elif below:
            deeper = True
    return found, deeper
