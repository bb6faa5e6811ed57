"""Listing the data root for the viewer's file browser (the "Data" folder of the GUI).

Every folder a client names goes through :func:`~odoviz_server.paths.resolve_in_root`; symlinks that
lead out of the data root are left out, as ``api/file_routes.py`` does. Image files are not offered (they
are never trajectories, and image folders hold thousands), and a listing is capped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from odoviz_server.errors import NotFoundError
from odoviz_server.paths import resolve_in_root

#: Names offered per folder at most (dropdowns with more are unusable anyway).
MAX_ENTRIES = 500
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"})
HERE = "."
UP = ".."


@dataclass(frozen=True)
class Listing:
    """One folder of the data root: ``folder`` ("" = the root, else ``a/b``), its sub-folder and
    file names (sorted), and whether names were left out (over :data:`MAX_ENTRIES`)."""

    folder: str
    folders: tuple[str, ...]
    files: tuple[str, ...]
    truncated: bool = False

    def folder_options(self) -> tuple[str, ...]:
        """Options of the "Folder" dropdown: ".", ".." (below the root), then ``name/`` per sub-folder."""
        up = (UP,) if self.folder else ()
        return (HERE, *up, *(f"{name}/" for name in self.folders))

    def file_path(self, name: str) -> str:
        """The data-root-relative path of file ``name`` of this folder."""
        return str(PurePosixPath(self.folder) / name) if self.folder else name


def list_folder(root: Path, folder: str) -> Listing:
    """The :class:`Listing` of ``folder`` (relative to ``root``).

    Raises:
        PathError: the folder lies outside the data root.
        NotFoundError: it does not exist or is not a directory.
    """
    target = resolve_in_root(root, folder)
    if not target.is_dir():
        raise NotFoundError(f"{folder!r} is not a folder")
    base = Path(os.path.realpath(root))
    folders: list[str] = []
    files: list[str] = []
    with os.scandir(target) as entries:
        for entry in entries:
            if entry.name.startswith(".") or not _inside(entry, base):
                continue
            if entry.is_dir():
                folders.append(entry.name)
            elif entry.is_file() and Path(entry.name).suffix.lower() not in IMAGE_SUFFIXES:
                files.append(entry.name)
    truncated = len(folders) + len(files) > MAX_ENTRIES
    folders.sort()
    files.sort()
    return Listing(normalise(folder), tuple(folders[:MAX_ENTRIES]),
                   tuple(files[:max(MAX_ENTRIES - len(folders), 0)]), truncated)


def navigate(folder: str, choice: str) -> str:
    """The folder reached from ``folder`` by a "Folder" dropdown ``choice`` (".", "..", ``name/``)."""
    if choice == HERE:
        return normalise(folder)
    if choice == UP:
        parent = PurePosixPath(normalise(folder)).parent.as_posix()
        return "" if parent == "." else parent
    return normalise(f"{folder}/{choice}")


def normalise(folder: str) -> str:
    """``folder`` as ``a/b`` without leading, trailing or doubled slashes ("" = the root)."""
    return "/".join(part for part in folder.split("/") if part and part != ".")


def _inside(entry: os.DirEntry[str], base: Path) -> bool:
    try:
        return not entry.is_symlink() or Path(os.path.realpath(entry.path)).is_relative_to(base)
    except OSError:
        return False
