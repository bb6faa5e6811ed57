"""The one door to the file system for parsers, plugins and jobs: :class:`ConfinedFiles`.

A client's path is confined to the data root by :func:`odoviz_server.paths.resolve_in_root`, but a
parser or plugin also opens files *derived* from it: KITTI's ``times.txt``, RobotCar's
``stereo.timestamps``, an HTMap folder's ``htmap_img2loc_N.txt``. Any of them may be a symlink a
user planted to point at ``/etc/passwd``. Every such file is opened through one ConfinedFiles,
which resolves the path through every symlink and refuses it (:class:`PathError`, naming the path
relative to the root, never its content) unless the real file lies inside the root.

The store hands one to each parser (``Parser.files``), plugins reach it as ``store.files`` and jobs
as ``env.files()`` (see docs/parsers.md, "Opening files"). When no data root applies (the CLI on a
file the user named), the root is the folder holding that file's dataset, and the named file itself
is allowed wherever its links lead (docs/decisions.md).

Rules, in order, for an absolute ``path``:

* a file the user named explicitly (``named``) is allowed as it is;
* a path that is lexically outside the root (e.g. a parser looking three folders up) *does not
  exist* for :meth:`~ConfinedFiles.exists` and friends and is refused by the readers;
* a path inside the root whose real path leaves it (a planted link, or a link in one of its
  folders) is refused with PathError by every method except :meth:`~ConfinedFiles.inside`, even
  when the link's target does not exist, so that the answer never tells whether a file outside
  the root exists.

Relative paths are taken relative to the root with all of ``resolve_in_root``'s lexical checks
(``..``, encodings, NUL), so a plugin may pass a client's path straight in.
"""

from __future__ import annotations

import fnmatch
import os
import stat as stat_module
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from odoviz_server.errors import NotFoundError, ParseError, PathError
from odoviz_server.io.npyfiles import NPY_ERRORS
from odoviz_server.io.textio import checked_text
from odoviz_server.paths import relative_to_root, resolve_in_root

_PROC_FD = Path("/proc/self/fd")
_FLAGS = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NONBLOCK", 0)


class ConfinedFiles:
    """Reads files only inside ``root`` (resolved through symlinks).

    Args:
        root: the folder everything must lie in; None: no confinement (a parser used directly from
            Python; the server, the jobs and the CLI never use that).
        named: files the user named explicitly, allowed wherever they are (the CLI's file).
        label: how errors call the root, e.g. ``"the data root"``.

    Thread-safe and stateless: one instance serves every request of a server.
    """

    def __init__(self, root: Path | None, *, named: Iterable[Path] = (), label: str = "the data root") -> None:
        self._root = None if root is None else Path(os.path.abspath(root))
        self._real_root = None if root is None else Path(os.path.realpath(root))
        self._named = frozenset(os.path.abspath(p) for p in named)
        self._named_real = frozenset(os.path.realpath(p) for p in named)
        self.label = label

    @classmethod
    def unconfined(cls) -> ConfinedFiles:
        """An opener that allows every path (direct use of a parser in a script or a test)."""
        return cls(None, label="anywhere")

    @classmethod
    def beside(cls, named: Path, folder: Path) -> ConfinedFiles:
        """The opener of the CLI: ``named`` (the user's file) and whatever lies inside ``folder``."""
        return cls(folder, named=(named,), label=f"{Path(folder).name or folder}/ (the folder of {Path(named).name})")

    @property
    def root(self) -> Path | None:
        """The root as given (absolute), None when unconfined."""
        return self._root

    @property
    def confined(self) -> bool:
        return self._root is not None

    def __repr__(self) -> str:
        return f"ConfinedFiles({self._root})"

    # -- checks ------------------------------------------------------------------------------------
    def shown(self, path: Path | str) -> str:
        """``path`` as errors show it: relative to the root when inside it (lexically), else its name."""
        if self._root is None:
            return str(path)
        return relative_to_root(self._root, os.path.normpath(os.path.abspath(path)))

    def resolve(self, path: Path | str) -> Path:
        """The real (symlink-free) path of ``path``.

        Raises:
            PathError: ``path`` is outside the root, or leads outside it through a symlink (the
                message names the path relative to the root and nothing of what it points to).
        """
        path = Path(path)
        if self._root is None or self._real_root is None:
            return Path(os.path.realpath(path))
        if not path.is_absolute():
            return resolve_in_root(self._root, path.as_posix(), must_exist=False)
        if os.path.abspath(path) in self._named:
            return Path(os.path.realpath(path))
        if not self._lexically_inside(path):
            raise PathError(f"{self.shown(path)!r} lies outside {self.label}")
        real = _realpath(path, self.shown)
        if not real.is_relative_to(self._real_root):
            raise PathError(f"{self.shown(path)!r} leads outside {self.label} through a symlink")
        return real

    def inside(self, path: Path | str) -> bool:
        """Whether ``path`` may be read (never raises)."""
        try:
            self.resolve(path)
        except PathError:
            return False
        return True

    def exists(self, path: Path | str) -> bool:
        """Whether ``path`` exists inside the root: False when missing or lexically outside it.

        Raises:
            PathError: ``path`` lies in the root but leads outside it (a planted symlink is an
                error, never silently skipped, so the user learns why a companion was not used).
        """
        real = self._real_or_none(path)
        return real is not None and os.path.exists(real)

    def is_file(self, path: Path | str) -> bool:
        """As :meth:`exists`, for a regular file."""
        real = self._real_or_none(path)
        return real is not None and os.path.isfile(real)

    def is_dir(self, path: Path | str) -> bool:
        """As :meth:`exists`, for a folder."""
        real = self._real_or_none(path)
        return real is not None and os.path.isdir(real)

    def stat(self, path: Path | str) -> os.stat_result:
        """``os.stat`` of the confined path; NotFoundError when missing, PathError as :meth:`resolve`."""
        real = self.resolve(path)
        try:
            return os.stat(real)
        except OSError:
            raise NotFoundError(f"{self.shown(path)!r} does not exist") from None

    # -- folders -----------------------------------------------------------------------------------
    def iterdir(self, folder: Path | str) -> list[Path]:
        """The entries of ``folder`` (sorted by name) as ``folder / name``; the entries themselves are
        not checked (each is when it is opened). NotFoundError when ``folder`` is not a folder."""
        real = self.resolve(folder)
        try:
            names = sorted(os.listdir(real))
        except OSError:
            raise NotFoundError(f"{self.shown(folder)!r} is not a folder") from None
        return [Path(folder) / name for name in names]

    def glob(self, folder: Path | str, pattern: str) -> list[Path]:
        """The entries of ``folder`` whose names match the shell ``pattern`` (one level, sorted)."""
        return [p for p in self.iterdir(folder) if fnmatch.fnmatch(p.name, pattern)]

    # -- reading -----------------------------------------------------------------------------------
    def open_bytes(self, path: Path | str) -> BinaryIO:
        """The confined regular file ``path`` opened for binary reading (the caller closes it).

        The file is opened by its real path without following a symlink, and the opened file is
        checked again (by its descriptor, where ``/proc`` exists), so a link swapped in between
        the check and the open is refused too. FIFOs and devices are refused (ParseError): reading
        one would block or never end.

        Raises:
            PathError, NotFoundError, ParseError (not a regular file).
        """
        real = self.resolve(path)
        try:
            fd = os.open(real, _FLAGS)
        except FileNotFoundError:
            raise NotFoundError(f"{self.shown(path)!r} does not exist") from None
        except OSError as e:
            if e.errno == getattr(os, "ELOOP", -1):  # O_NOFOLLOW met a link planted after resolve()
                raise PathError(f"{self.shown(path)!r} changed into a symlink while it was opened") from None
            raise ParseError(self.shown(path), f"cannot be opened ({e.strerror})") from None
        try:
            self._check_opened(fd, path)
            os.set_blocking(fd, True)
            return os.fdopen(fd, "rb")
        except BaseException:
            os.close(fd)
            raise

    def read_bytes(self, path: Path | str) -> bytes:
        """The whole file's bytes (see :meth:`open_bytes`)."""
        with self.open_bytes(path) as f:
            return f.read()

    def read_text_bytes(self, path: Path | str) -> bytes:
        """The bytes of a text file without a UTF-8 BOM, as parsers hand them to numpy's tokenizer;
        ParseError if empty, binary or not UTF-8 (:func:`odoviz_server.io.textio.checked_text`)."""
        return checked_text(path, self.read_bytes(path))

    def read_text(self, path: Path | str) -> str:
        """The file decoded as UTF-8 without a BOM (same checks as :meth:`read_text_bytes`)."""
        return self.read_text_bytes(path).decode("utf-8")

    def read_head(self, path: Path | str, size: int = 4096) -> str:
        """The first ``size`` bytes as text (errors replaced), for sniffing."""
        with self.open_bytes(path) as f:
            raw = f.read(size)
        return raw.removeprefix(b"\xef\xbb\xbf").decode("utf-8", errors="replace")

    def load_npy(self, path: Path | str) -> Any:
        """``np.load`` of a confined ``.npy`` / ``.npz`` without pickles: an ndarray, or an NpzFile
        that owns the open file (close it, e.g. ``with z:``).

        Raises:
            PathError, NotFoundError; ParseError when numpy cannot read it (the message never
            quotes the file's bytes).
        """
        f = self.open_bytes(path)
        try:
            loaded = np.load(f, allow_pickle=False)
        except NPY_ERRORS as e:
            f.close()
            raise ParseError(path, f"not a readable .npy/.npz file ({type(e).__name__})") from None
        except BaseException:
            f.close()
            raise
        if isinstance(loaded, np.lib.npyio.NpzFile):
            loaded.fid = f  # type: ignore[assignment]  # NpzFile.close() then closes our file too
        else:
            f.close()
        return loaded

    # -- internals ---------------------------------------------------------------------------------
    def _lexically_inside(self, path: Path) -> bool:
        assert self._root is not None and self._real_root is not None
        normal = Path(os.path.normpath(os.path.abspath(path)))
        return normal.is_relative_to(self._root) or normal.is_relative_to(self._real_root)

    def _real_inside(self, real: Path) -> bool:
        assert self._real_root is not None
        return real.is_relative_to(self._real_root) or str(real) in self._named_real

    def _real_or_none(self, path: Path | str) -> Path | None:
        """The confined real path, None when lexically outside the root; PathError for a link out."""
        if self._root is not None and Path(path).is_absolute() and os.path.abspath(path) not in self._named \
                and not self._lexically_inside(Path(path)):
            return None
        return self.resolve(path)

    def _check_opened(self, fd: int, path: Path | str) -> None:
        """Refuse what was opened when it is not a regular file or (by ``/proc``) lies outside the root."""
        if not stat_module.S_ISREG(os.fstat(fd).st_mode):
            raise ParseError(self.shown(path), "not a regular file")
        if self._real_root is None:
            return
        try:
            opened = Path(os.readlink(_PROC_FD / str(fd)))
        except OSError:
            return  # no /proc: the O_NOFOLLOW open of the resolved path is the check
        if not self._real_inside(opened):
            raise PathError(f"{self.shown(path)!r} leads outside {self.label}")


def _realpath(path: Path, shown: Callable[[Path], str]) -> Path:
    """``os.path.realpath`` with loops and over-long names as PathError naming ``shown(path)``
    (called only then: it resolves the root again, a cost every successful open would pay)."""
    try:
        return Path(os.path.realpath(path))
    except (OSError, RuntimeError, ValueError) as e:
        raise PathError(f"{shown(path)!r}: cannot resolve ({type(e).__name__})") from None


#: The opener of parsers built without one (see :class:`ConfinedFiles` ``root=None``).
UNCONFINED = ConfinedFiles.unconfined()

__all__ = ["UNCONFINED", "ConfinedFiles"]
