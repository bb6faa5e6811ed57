"""Files that are promised but not written yet, and who can make them on request.

The demo writes its text files first and its ~21,000 images afterwards, in the background, so the
server answers within seconds (docs/demo.md). Whoever reads an image asks :func:`ensure` before it
decides the file is missing: a registered maker that owns the path writes it at once (atomically,
``io/atomic.py``), so a reader never sees a half-written file nor a placeholder for an image that is
merely late. Makers are kept per process: the server registers the demo's; a process that registered
none (a job worker) sees plain files.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Protocol


class FileMaker(Protocol):
    """Something that can write some files on request."""

    def make(self, path: Path) -> bool:
        """Write ``path`` now if it is one of this maker's files and missing; returns whether
        ``path`` is one of its files (it then exists on return)."""


_makers: list[FileMaker] = []
_lock = threading.Lock()


def register(maker: FileMaker) -> None:
    """Ask ``maker`` about missing files from now on (until :func:`unregister`)."""
    with _lock:
        if maker not in _makers:
            _makers.append(maker)


def unregister(maker: FileMaker) -> None:
    """Stop asking ``maker`` (idempotent)."""
    with _lock:
        if maker in _makers:
            _makers.remove(maker)


def ensure(path: Path) -> bool:
    """Whether ``path`` is a file now, after asking the registered makers to write it if it is
    missing (one stat when it exists or nobody promised anything)."""
    if path.is_file():
        return True
    with _lock:
        makers = list(_makers)
    return any(maker.make(path) for maker in makers) and path.is_file()
