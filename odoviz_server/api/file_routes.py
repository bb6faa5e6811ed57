"""Browsing the data root: JSON directory listings (like nginx's JSON autoindex) and raw downloads.

Every path goes through :func:`resolve_in_root` first. Entries that are symlinks leading outside the
data root (or nowhere) are left out of listings, as they could not be opened anyway.
"""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import orjson
from fastapi import APIRouter, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse

from odoviz_server.api.deps import SettingsDep
from odoviz_server.errors import NotFoundError
from odoviz_server.paths import resolve_in_root

router = APIRouter(tags=["files"])
#: Entries a listing reads on the event loop; a bigger folder is finished in the thread pool.
INLINE_ENTRIES = 64


#: The listing's answer, for the API docs (the route returns the JSON bytes itself).
LISTING: dict[int | str, dict[str, Any]] = {200: {"content": {"application/json": {"schema": {"type": "array", "items": {
    "type": "object", "properties": {"name": {"type": "string"}, "type": {"enum": ["file", "directory"]},
                                     "size": {"type": ["integer", "null"]}, "mtime": {"type": "string"}}}}}}}}


@router.get("/api/files", include_in_schema=False, response_class=Response, responses=LISTING)
@router.get("/api/files/{path:path}", response_class=Response, responses=LISTING)
async def list_files(settings: SettingsDep, path: str = "") -> Response:
    """A directory's entries ``[{"name", "type": "file"|"directory", "size", "mtime"}]`` sorted by
    name (directories first); for a file, its single entry. ``size`` is bytes (None for directories),
    ``mtime`` ISO 8601 UTC.

    The most frequent request of a browsing user, so a small folder is read on the event loop (a few
    system calls, no thread hand-off) and only a folder of more than :data:`INLINE_ENTRIES` entries
    is finished in the thread pool. Returned as JSON bytes, not a list for FastAPI to serialise."""
    target = resolve_in_root(settings.data_root, path)
    if not target.is_dir():
        return _json([_entry(target.name, os.stat(target))])
    listing = _Listing(target, Path(os.path.realpath(settings.data_root)))
    try:
        if not listing.read(INLINE_ENTRIES):
            await run_in_threadpool(listing.read, None)
    finally:
        listing.close()
    return _json(sorted(listing.entries, key=lambda e: (e["type"] != "directory", e["name"])))


class _Listing:
    """The entries of ``folder`` read so far (symlinks out of ``base`` or broken left out)."""

    def __init__(self, folder: Path, base: Path) -> None:
        self.base = base
        self.entries: list[dict[str, Any]] = []
        try:
            self._it = os.scandir(folder)
        except PermissionError:
            raise NotFoundError("directory cannot be read") from None

    def read(self, limit: int | None) -> bool:
        """Read up to ``limit`` more entries (None: all); True once the folder is exhausted."""
        for k, entry in enumerate(self._it):
            if (st := _stat_inside(entry, self.base)) is not None:
                self.entries.append(_entry(entry.name, st))
            if limit is not None and k + 1 >= limit:
                return False
        return True

    def close(self) -> None:
        self._it.close()


def _json(entries: list[dict[str, Any]]) -> Response:
    return Response(orjson.dumps(entries), media_type="application/json")


@router.get("/files/{path:path}", response_class=FileResponse)
def download(settings: SettingsDep, path: str) -> FileResponse:
    """The raw file; honours ``Range`` requests (206 with Content-Range, 416 when unsatisfiable)."""
    target = resolve_in_root(settings.data_root, path)
    if not target.is_file():
        raise NotFoundError(f"{path!r} is a directory, not a file")
    return FileResponse(target)


def _stat_inside(entry: os.DirEntry[str], base: Path) -> os.stat_result | None:
    """The entry's stat (following symlinks), or None when it is a symlink out of ``base`` or broken."""
    try:
        if entry.is_symlink() and not Path(os.path.realpath(entry.path)).is_relative_to(base):
            return None
        return entry.stat()
    except OSError:
        return None


def _entry(name: str, st: os.stat_result) -> dict[str, Any]:
    is_dir = (st.st_mode & 0o170000) == 0o040000
    mtime = datetime.fromtimestamp(st.st_mtime, tz=UTC).isoformat().replace("+00:00", "Z")
    return {"name": name, "type": "directory" if is_dir else "file", "size": None if is_dir else st.st_size,
            "mtime": mtime}
