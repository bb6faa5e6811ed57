"""Loading trajectories once: an in-memory LRU in front of an on-disk cache in front of the parsers.

A loaded trajectory is identified by a key over what determines its content: the file's real path,
size and modification time, the parser's name and version, and the resolved conf. The same key names
its disk cache entry, so a restarted server (or the CLI) finds what an earlier one parsed.

Disk entries are single uncompressed ``.npz`` files (``allow_pickle=False``: nothing in them can run
code) holding every Trajectory array plus a JSON meta record (format and reopen speed in
``cache_entry.py``: arrays memory-mapped, image names rebuilt from their timestamps, a cheap sum
per array); they are written to a temp file and renamed into place, so a reader never sees half an entry. An entry that cannot be read back exactly is
deleted and the file parsed again. Concurrent opens of one key parse once: a per-key thread lock
serialises threads of this process and an ``fcntl`` lock on ``<key>.lock`` serialises processes.

Every parser the store builds gets the store's :class:`~odoviz_server.io.confined.ConfinedFiles` as
``parser.files`` (confined to the data root; without one, to the named file's companion folder), so
no file a parser reads can lie outside it, whoever wrote the parser.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import stat as stat_module
import threading
from collections import OrderedDict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, OdovizError, PathError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.model.cache_entry import read_entry, read_npz, write_entry
from odoviz_server.model.limits import InputLimits, trajectory_nbytes
from odoviz_server.model.parser_base import Parser, Progress, no_progress
from odoviz_server.model.summary import summarize
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.paths import relative_to_root
from odoviz_server.settings import DEFAULT_MEMORY_TRAJECTORY_BYTES, Settings

try:  # POSIX; elsewhere only the in-process lock protects a key
    import fcntl
except ImportError:  # pragma: no cover - not on the platforms we run on
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)


class ParserLookup(Protocol):
    """Where the store finds parsers: the plugin registry (``odoviz_server.registry.Registry``). A
    protocol, so the model never imports the registry, which sits above it (docs/architecture.md)."""

    def parser(self, name: str) -> type[Parser]: ...

    def detect(self, path: Path) -> type[Parser]: ...



@dataclass(frozen=True, eq=False)
class LoadedTrajectory:
    """A trajectory the store has loaded, shared read-only by every client.

    Attributes:
        id: stable key (16 hex digits) of file identity, parser and conf; also the cache entry name.
        path: the file as it was opened (absolute).
        parser: the Parser class that read it.
        conf: the resolved conf (defaults filled in).
        trajectory: the poses.
        summary: :func:`summarize` plus ``"id"`` and ``"path"`` (relative to the data root if inside it).
        from_cache: True when no parser ran for this answer (memory or disk cache).
        files: the opener its parser read through (image paths are checked against it too).
    """

    id: str
    path: Path
    parser: type[Parser]
    conf: dict[str, Any]
    trajectory: Trajectory
    summary: dict[str, Any]
    from_cache: bool
    files: ConfinedFiles = field(default=UNCONFINED, compare=False)

    def parser_instance(self) -> Parser:
        """An instance of its parser reading through :attr:`files` (for ``image_path`` and the like)."""
        return bind_parser(self.parser, self.files)


@dataclass(frozen=True)
class SourceStamp:
    """What identifies a file's content cheaply: its real path, size (bytes) and mtime (ns)."""

    realpath: str
    size: int
    mtime_ns: int


def stamp(path: Path) -> SourceStamp:
    """The :class:`SourceStamp` of ``path``; NotFoundError if missing, ConfError if not a file."""
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except OSError:
        raise NotFoundError(f"{Path(path).name}: no such file") from None
    if not stat_module.S_ISREG(st.st_mode):  # from the same stat: no second system call
        raise ConfError(f"{Path(path).name}: not a regular file")
    return SourceStamp(real, st.st_size, st.st_mtime_ns)


def canonical_json(value: Any) -> str:
    """Deterministic compact JSON (sorted keys) used inside cache keys."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), default=str)


def companion_stamps(path: Path, parser: type[Parser], conf: dict[str, Any],
                     files: ConfinedFiles = UNCONFINED) -> list[list[Any]]:
    """[path, size, mtime_ns] of each of the parser's companion files or folders of ``path``
    (size and mtime None when absent), so that a sidecar added, changed or removed changes the key.
    A companion ``files`` refuses is stamped ``"refused"`` (never stat'ed through its link): the
    parser then fails on it, and nothing is cached. See :func:`_companion_stamp` for what is
    remembered between calls."""
    return [_companion_stamp(companion, files) for companion in parser.companions(path, conf)]


#: (root, companion path) -> lstat identities of the root, each folder under it down to the
#: companion, and the companion, when ``files`` last allowed it (see :func:`_companion_stamp`).
_ALLOWED: dict[tuple[str, str], tuple[tuple[int, ...], ...]] = {}
_ALLOWED_MAX = 4096
_DETECTED_KEPT = 1024  # files whose detected parser the store remembers (a few hundred bytes each)


def _companion_stamp(companion: Path, files: ConfinedFiles) -> list[Any]:
    """``[str(companion), size, mtime_ns]`` as ``files.stat`` gives it, or ``[.., None, None]``
    (missing), ``[.., "refused", None]`` (``files`` refuses it).

    ``files.stat`` resolves every folder of the path (tens of ``lstat`` calls and path objects:
    about half of a reopen's key). When it has allowed a companion whose path under the root holds
    no symlink, the store remembers the ``lstat`` identity (device, inode, type, size, mtime, ctime)
    of the root, of each folder below it and of the companion. While every one of them is
    unchanged the answer is the same: with no link below the root the path is its own real path,
    inside the same root. A link planted anywhere on the way, a folder or file moved, replaced or
    written changes a type, an inode or a ctime, and ``files.stat`` decides again. Missing and
    refused companions, and paths through links (labs link runs), always go through ``files.stat``.
    """
    name = str(companion)
    memo = (str(files.root), name)
    chain = _chain(name, files.root)
    seen = None if chain is None else _identities(chain)
    if seen is not None and _ALLOWED.get(memo) == seen:
        return [name, seen[-1][3], seen[-1][4]]
    try:
        confined = files.stat(companion)
    except PathError:
        _ALLOWED.pop(memo, None)
        return [name, "refused", None]
    except (NotFoundError, OSError):
        _ALLOWED.pop(memo, None)
        return [name, None, None]
    # Remembered only when nothing below the root is a link and the stat found the object the
    # lstat saw (nothing changed in between).
    if (seen is not None and not any(stat_module.S_ISLNK(i[2]) for i in seen[1:])
            and (confined.st_dev, confined.st_ino) == seen[-1][:2]):
        if len(_ALLOWED) >= _ALLOWED_MAX:
            _ALLOWED.clear()
        _ALLOWED[memo] = seen
    return [name, confined.st_size, confined.st_mtime_ns]


def _chain(path: str, root: Path | None) -> list[str] | None:
    """The root, each folder below it and ``path`` (absolute, lexically inside ``root``, no ``..``),
    or None for a path that is not; ``[path]`` without a root (unconfined)."""
    if not os.path.isabs(path) or ".." in path.split(os.sep):
        return None
    if root is None:
        return [path]
    top = str(root).rstrip(os.sep)
    if not path.startswith(top + os.sep):
        return None
    parts = path[len(top) + 1:].split(os.sep)
    return [top or os.sep, *(os.path.join(top or os.sep, *parts[:k]) for k in range(1, len(parts) + 1))]


def _identities(paths: list[str]) -> tuple[tuple[int, ...], ...] | None:
    """(st_dev, st_ino, st_mode, size, mtime_ns, ctime_ns) of ``os.lstat`` of each path; None if one fails."""
    out = []
    for path in paths:
        try:
            st = os.lstat(path)
        except (OSError, ValueError):
            return None
        out.append((st.st_dev, st.st_ino, st.st_mode, st.st_size, st.st_mtime_ns, st.st_ctime_ns))
    return tuple(out)


def bind_parser(parser: type[Parser], files: ConfinedFiles) -> Parser:
    """An instance of ``parser`` that reads through ``files``. Set after construction, so a lab's
    parser with its own ``__init__`` (taking no opener) gets it too."""
    instance = parser()
    instance.files = files
    return instance


def cache_key(source: SourceStamp, parser: type[Parser], conf: dict[str, Any],
              companions: list[list[Any]] | None = None) -> str:
    """First 16 hex digits of sha256 over file identity, parser name and version, canonical conf,
    and the companion stamps (see :func:`companion_stamps`)."""
    material = canonical_json([source.realpath, source.size, source.mtime_ns, parser.name, parser.version, conf,
                               companions or []])
    return hashlib.sha256(material.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class _Record:
    """How to get a known id back once the LRU has dropped it."""

    path: Path
    parser: str
    conf: dict[str, Any]
    summary: dict[str, Any]


class TrajectoryStore:
    """Loads trajectories through the registry's parsers, caching them in memory and on disk.

    Args:
        registry: where parsers are found (by name, or by :meth:`Registry.detect`).
        cache_dir: folder of the disk cache (created if missing).
        data_root: summaries name files relative to it, and every file a parser reads must lie in it
            (``self.files``); None (the CLI): each load is confined to the named file's
            ``Parser.companion_folder``.
        memory_items: how many trajectories the in-memory LRU holds.
        memory_bytes: how many bytes of arrays (:func:`trajectory_nbytes`) it holds at most; a
            trajectory larger than this is not kept in memory (each use reads its disk entry).
        input_limits: the largest file each parser is given (default: the Settings defaults).

    Attributes:
        files: the data root's opener (None without a data root): plugins open files through it.
    """

    def __init__(self, registry: ParserLookup, cache_dir: Path, *, data_root: Path | None = None,
                 memory_items: int = 8, memory_bytes: int = DEFAULT_MEMORY_TRAJECTORY_BYTES,
                 input_limits: InputLimits | None = None) -> None:
        self.registry = registry
        self.cache_dir = Path(cache_dir)
        self.cache_dir.mkdir(parents=True, exist_ok=True)
        self.data_root = data_root
        self.files = ConfinedFiles(data_root) if data_root is not None else None
        self.memory_items = memory_items
        self.memory_bytes = memory_bytes
        self.input_limits = InputLimits() if input_limits is None else input_limits
        self._memory_held = 0  # bytes of the trajectories in self._memory (guarded by self._lock)
        self._lock = threading.Lock()  # guards the three dicts below
        self._key_locks: dict[str, threading.Lock] = {}
        self._memory: OrderedDict[str, LoadedTrajectory] = OrderedDict()
        self._known: dict[str, _Record] = {}
        self._detected: OrderedDict[tuple[str, SourceStamp], str] = OrderedDict()  # see _detect

    @classmethod
    def from_settings(cls, registry: ParserLookup, settings: Settings) -> TrajectoryStore:
        """The store a server with ``settings`` uses (the app's and every job's, so a job never loads
        with looser limits than the server): its disk cache ``settings.cache_dir``, confined to
        ``settings.data_root``, memory bounds ``memory_trajectories`` / ``memory_trajectory_bytes``
        and the parser input limits (:meth:`InputLimits.from_settings`)."""
        return cls(registry, settings.cache_dir, data_root=settings.data_root,
                   memory_items=settings.memory_trajectories, memory_bytes=settings.memory_trajectory_bytes,
                   input_limits=InputLimits.from_settings(settings))

    # -- public ------------------------------------------------------------------------------
    def open(self, path: Path, parser: str | None = None, conf: dict[str, Any] | None = None,
             progress: Progress = no_progress) -> LoadedTrajectory:
        """Load ``path`` (already confined to the data root) with parser ``parser`` (None: detect).

        Raises:
            PathError: ``path`` leads outside the data root, or the parser met a companion that does.
            NotFoundError / ConfError: missing file, not a file, bad conf.
            UnknownParserError: unknown parser name, or no parser recognises the file.
            ParseError: from the parser; nothing is cached then.
        """
        path = Path(path)
        identity = self._identify(path, parser, conf, sniff=True)
        assert identity is not None  # sniff=True always identifies (or raises)
        key, parser_cls, resolved, files = identity
        hit = self._from_memory(key)
        if hit is None:
            with self._locked(key):
                hit = self._from_memory(key)  # another thread may have loaded it while we waited
                if hit is None:
                    loaded = self._read_disk(key, path, parser_cls, resolved, files)
                    if loaded is None:
                        loaded = self._parse(key, path, parser_cls, resolved, progress, files)
                    self._remember(loaded)
                    return loaded
        progress(1.0, "already loaded")
        return hit

    def loaded_now(self, path: Path, parser: str | None = None,
                   conf: dict[str, Any] | None = None) -> LoadedTrajectory | None:
        """What :meth:`open` would answer when that trajectory is in memory with its file and
        companions unchanged, else None. Only system calls that stat, no file read (a detection is
        used only when remembered from an earlier open), so an ``async`` route may ask on the event
        loop before it hands a real load to the thread pool.

        Raises:
            As :meth:`open` for a path outside the root, a missing file, a bad conf or parser name.
        """
        identity = self._identify(Path(path), parser, conf, sniff=False)
        return None if identity is None else self._from_memory(identity[0])

    def _identify(self, path: Path, parser: str | None, conf: dict[str, Any] | None, *,
                  sniff: bool) -> tuple[str, type[Parser], dict[str, Any], ConfinedFiles] | None:
        """(cache key, parser class, resolved conf, opener) of a load; None when ``sniff`` is False
        and the file would have to be read to detect its parser."""
        if self.files is not None:
            self.files.resolve(path)  # callers resolved it already; a second look costs one realpath
        source = stamp(path)
        # Detect on the path as the user named it: its folders (e.g. "kitti/poses") carry the keywords.
        parser_cls = self.registry.parser(parser) if parser else self._detect(path, source, sniff)
        if parser_cls is None:
            return None
        resolved = parser_cls.resolve_conf(conf)
        files = self.files_for(path, parser_cls)
        return cache_key(source, parser_cls, resolved, companion_stamps(path, parser_cls, resolved, files)), \
            parser_cls, resolved, files

    def get(self, traj_id: str) -> LoadedTrajectory:
        """The trajectory loaded under ``traj_id``; NotFoundError if this store never loaded it."""
        hit = self._from_memory(traj_id)
        if hit is not None:
            return hit
        with self._lock:
            record = self._known.get(traj_id)
        if record is None:
            raise _unknown(traj_id)
        loaded = self.open(record.path, record.parser, record.conf)
        if loaded.id != traj_id:
            raise NotFoundError(f"trajectory {traj_id!r}: its file changed since it was loaded; load it again")
        return loaded

    def _detect(self, path: Path, source: SourceStamp, sniff: bool = True) -> type[Parser] | None:
        """``registry.detect(path)``, remembered per path as named and file stamp: detection reads
        the file's head, which a reopen of an unchanged file need not do again. None when it is not
        remembered and ``sniff`` is False."""
        key = (str(path), source)
        with self._lock:
            name = self._detected.get(key)
        if name is not None:
            return self.registry.parser(name)
        if not sniff:
            return None
        parser_cls = self.registry.detect(path)
        with self._lock:
            self._detected[key] = parser_cls.name
            while len(self._detected) > _DETECTED_KEPT:
                self._detected.popitem(last=False)
        return parser_cls

    def in_memory(self, traj_id: str) -> LoadedTrajectory | None:
        """The trajectory of ``traj_id`` when it is held in memory now, else None (never reopens,
        so an ``async`` route may call it on the event loop)."""
        return self._from_memory(traj_id)

    def check_known(self, traj_id: str) -> None:
        """NotFoundError, as :meth:`get` raises it, unless this store has loaded ``traj_id``; never
        reopens anything, so an ``async`` route may call it on the event loop."""
        with self._lock:
            if traj_id not in self._memory and traj_id not in self._known:
                raise _unknown(traj_id)

    def files_for(self, path: Path, parser: type[Parser]) -> ConfinedFiles:
        """The opener a load of ``path`` by ``parser`` reads through: the data root's, or without one
        ``path`` itself plus whatever lies in ``parser.companion_folder(path)`` (docs/decisions.md)."""
        if self.files is not None:
            return self.files
        return ConfinedFiles.beside(path, parser.companion_folder(path))

    def summaries(self) -> list[dict[str, Any]]:
        """Summaries of every trajectory this store has loaded, oldest first."""
        with self._lock:
            return [dict(r.summary) for r in self._known.values()]

    def entry_path(self, key: str) -> Path:
        """The disk cache file of ``key``."""
        return self.cache_dir / f"{key}.npz"

    # -- memory --------------------------------------------------------------------------------
    def memory_usage(self) -> tuple[int, int]:
        """(trajectories, bytes of their arrays) the in-memory LRU holds now."""
        with self._lock:
            return len(self._memory), self._memory_held

    def _from_memory(self, key: str) -> LoadedTrajectory | None:
        with self._lock:
            loaded = self._memory.get(key)
            if loaded is None:
                return None
            self._memory.move_to_end(key)
        return loaded if loaded.from_cache else dataclasses.replace(loaded, from_cache=True)

    def _remember(self, loaded: LoadedTrajectory) -> None:
        with self._lock:
            size = trajectory_nbytes(loaded.trajectory)
            old = self._memory.pop(loaded.id, None)
            if old is not None:
                self._memory_held -= trajectory_nbytes(old.trajectory)
            if size <= self.memory_bytes:
                self._memory[loaded.id] = loaded
                self._memory_held += size
            while self._memory and (len(self._memory) > self.memory_items or self._memory_held > self.memory_bytes):
                _, dropped = self._memory.popitem(last=False)
                self._memory_held -= trajectory_nbytes(dropped.trajectory)
            self._known[loaded.id] = _Record(loaded.path, loaded.parser.name, loaded.conf, loaded.summary)

    @contextmanager
    def _locked(self, key: str) -> Iterator[None]:
        """Hold the per-key thread lock, then the per-key file lock (other processes)."""
        with self._lock:
            lock = self._key_locks.setdefault(key, threading.Lock())
        with lock, open(self.cache_dir / f"{key}.lock", "a+b") as handle:
            if fcntl is not None:
                fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                if fcntl is not None:
                    fcntl.flock(handle.fileno(), fcntl.LOCK_UN)

    # -- parse -----------------------------------------------------------------------------------
    def _parse(self, key: str, path: Path, parser_cls: type[Parser], conf: dict[str, Any],
               progress: Progress, files: ConfinedFiles) -> LoadedTrajectory:
        self.input_limits.check(path, parser_cls, conf, files)  # before the parser reads anything
        trajectory = bind_parser(parser_cls, files).load(path, conf, progress)
        if not isinstance(trajectory, Trajectory):
            raise OdovizError(f"parser {parser_cls.name!r} returned {type(trajectory).__name__}, not a Trajectory")
        # Through JSON once, so a fresh summary is exactly what a cached one reads back (lists, not tuples).
        summary = json.loads(json.dumps(summarize(trajectory, parser_cls, conf), default=_plain))
        try:
            write_entry(self.entry_path(key), key, trajectory, summary)
        except OSError as e:  # a full or read-only disk must not stop the server from answering
            log.warning("could not write cache entry %s: %s", key, e)
        return self._loaded(key, path, parser_cls, conf, trajectory, summary, False, files)

    def _read_disk(self, key: str, path: Path, parser_cls: type[Parser],
                   conf: dict[str, Any], files: ConfinedFiles) -> LoadedTrajectory | None:
        entry = self.entry_path(key)
        if not entry.exists():
            return None
        try:
            trajectory, summary = read_entry(entry, key)
        except Exception as e:  # any unreadable entry is rebuilt, never served
            log.warning("cache entry %s is unreadable (%s: %s); parsing again", entry.name, type(e).__name__, e)
            entry.unlink(missing_ok=True)
            return None
        return self._loaded(key, path, parser_cls, conf, trajectory, summary, True, files)

    def _loaded(self, key: str, path: Path, parser_cls: type[Parser], conf: dict[str, Any],
                trajectory: Trajectory, summary: dict[str, Any], from_cache: bool,
                files: ConfinedFiles) -> LoadedTrajectory:
        summary = {"id": key, "path": self._shown(path), **summary,
                   "source_files": [self._shown(Path(f)) if Path(f).is_absolute() else f
                                    for f in summary.get("source_files", [])]}
        return LoadedTrajectory(id=key, path=path, parser=parser_cls, conf=conf, trajectory=trajectory,
                                summary=summary, from_cache=from_cache, files=files)

    def _shown(self, path: Path) -> str:
        """``path`` as answers show it: relative to the data root, never revealing server folders."""
        return relative_to_root(self.data_root, path) if self.data_root is not None else path.name


def _plain(value: Any) -> Any:
    """numpy scalars and arrays in a summary as plain Python values."""
    if isinstance(value, np.generic | np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-able: {type(value).__name__}")


# -- disk format ---------------------------------------------------------------------------------

# The entry format (write_entry / read_entry: aligned, memory-mapped, checksummed) and read_npz
# (any uncompressed .npz held in memory) are in odoviz_server/model/cache_entry.py.


__all__ = ["LoadedTrajectory", "SourceStamp", "TrajectoryStore", "bind_parser", "cache_key", "read_entry", "read_npz", "stamp",
           "write_entry"]


def _unknown(traj_id: str) -> NotFoundError:
    return NotFoundError(f"no loaded trajectory with id {traj_id!r}")
