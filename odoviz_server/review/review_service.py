"""Server-side helpers of the top-k retrieval review plugin (``plugins/retrieval_review/``).

Thin edges over the pure cores (``readers.py``, ``descriptors.py``, ``topk.py``, ``metrics.py``):
finding review folders, loading a folder's epochs once per file stamp, the per-epoch review table,
and computing a review from descriptor files (input form (b)). No web types here: every function
takes and returns plain values, errors are the project's typed errors. See docs/review.md.

Image paths of ``data.json`` and of descriptor files resolve against the data root like this: first
relative to the folder of the file that names them, then relative to the data root; the first that
exists wins, else the data-root reading is kept (the image endpoint then answers a placeholder). A
path that leaves the data root is refused (its ``src`` is None).
"""

from __future__ import annotations

import hashlib
import os
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError, PathError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.io.folders import find_folders
from odoviz_server.io.npyfiles import read_member
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import LoadedTrajectory
from odoviz_server.paths import relative_to_root, resolve_in_root
from odoviz_server.review.descriptors import Descriptors, load_descriptors
from odoviz_server.review.metrics import descriptor_metrics, epoch_metrics
from odoviz_server.review.readers import (
    Epoch,
    ImageIndex,
    check_epoch_images,
    find_epochs,
    folder_files,
    load_epoch,
    load_image_index,
    ranked,
)
from odoviz_server.review.topk import top_k

#: Largest K of a review table (the page's k slider goes 1…K).
MAX_TABLE_K = 25
#: Discovery bounds: folder depth below the data root, and wall time (seconds).
DISCOVER_DEPTH = 4
DISCOVER_SECONDS = 2.0
#: Points of the database drawn as the mini-map background (decimated beyond this).
MAP_POINTS = 5_000


# -- discovery ------------------------------------------------------------------------------------
def discover(root: Path, max_depth: int = DISCOVER_DEPTH, budget_s: float = DISCOVER_SECONDS) -> dict[str, Any]:
    """Folders under ``root`` holding ``distances_*.npz`` (:func:`~odoviz_server.io.folders.find_folders`:
    breadth first, at most ``max_depth`` deep, hidden folders and symlinks skipped, ``budget_s`` seconds).

    Returns:
        ``{"folders": [{"folder" (data-root relative), "epoch_files", "has_data_json"}], "truncated"}``.
    """
    found, truncated = find_folders(root, lambda entries: any(_is_epoch_file(e) for e in entries),
                                    max_depth=max_depth, budget_s=budget_s)
    return {"folders": [{"folder": relative_to_root(root, f.path),
                         "epoch_files": sum(_is_epoch_file(e) for e in f.entries),
                         "has_data_json": any(e.name == "data.json" for e in f.entries)} for f in found],
            "truncated": truncated}


def _is_epoch_file(entry: os.DirEntry[str]) -> bool:
    return entry.name.startswith("distances_") and entry.name.endswith(".npz")


# -- form (a): a folder of epochs -----------------------------------------------------------------
@dataclass(frozen=True)
class Folder:
    """A review folder as loaded: its epochs (sorted) and its ``data.json`` index (None if absent)."""

    path: Path
    epochs: tuple[Epoch, ...]
    index: ImageIndex | None

    def epoch(self, number: int) -> Epoch:
        """The epoch numbered ``number``; NotFoundError listing the epochs there are."""
        for e in self.epochs:
            if e.epoch == number:
                return e
        raise NotFoundError(f"no epoch {number} in {self.path.name} (epochs: "
                            f"{', '.join(str(e.epoch) for e in self.epochs)})")


def _stamps(paths: list[Path], files: ConfinedFiles) -> tuple[tuple[str, int, int], ...]:
    out = []
    for p in paths:
        st = files.stat(p)
        out.append((str(p), st.st_size, st.st_mtime_ns))
    return tuple(out)


def folder_key(folder: Path, files: ConfinedFiles | None = None) -> tuple[object, ...]:
    """Memo key of a folder: the stamps of its epoch files and data.json (a changed file, a new key).

    Args:
        files: the opener (default: confined to ``folder``; pass the data root's to accept files
            linked from elsewhere in it).
    Raises:
        NotFoundError: not a folder, or no ``distances_*.npz`` in it.
        PathError: an epoch file or data.json leads outside ``files`` (never stat'ed nor read).
    """
    files = folder_files(folder, files)
    epochs = find_epochs(folder, files)
    if not epochs:
        raise NotFoundError(f"no distances_<epoch>.npz in {folder.name}")
    data = folder / "data.json"
    return ("retrieval_review.folder", _stamps(epochs, files), _stamps([data], files) if files.is_file(data) else ())


def load_folder(memo: Memo, folder: Path, files: ConfinedFiles | None = None) -> Folder:
    """The folder's epochs and index, read once per file stamp (through ``memo``); ``files`` as in
    :func:`folder_key`.

    Raises:
        NotFoundError: no such folder or no epoch file. ParseError: a malformed npz or data.json
            (naming the file), or a slot whose image is not in data.json. PathError: as :func:`folder_key`.
    """
    files = folder_files(folder, files)
    key = folder_key(folder, files)

    def read() -> Folder:
        epochs = tuple(load_epoch(p, files) for p in find_epochs(folder, files))
        data = folder / "data.json"
        index = load_image_index(data, files) if files.is_file(data) else None
        if index is not None:
            for e in epochs:
                check_epoch_images(e, index)
        return Folder(folder, epochs, index)

    return memo.get(key, read)


def folder_summary(root: Path, f: Folder) -> dict[str, Any]:
    """``{"folder", "has_data_json", "epochs": [{"epoch", "file", "batch_size"}], "max_k"}``."""
    return {"folder": relative_to_root(root, f.path), "has_data_json": f.index is not None,
            "epochs": [{"epoch": e.epoch, "file": e.path.name, "batch_size": e.size} for e in f.epochs],
            "max_k": min(MAX_TABLE_K, min(e.size for e in f.epochs) - 1)}


def folder_metrics(memo: Memo, folder: Path, k_max: int, keep_twins: bool,
                   files: ConfinedFiles | None = None) -> list[dict[str, object]]:
    """:func:`odoviz_server.review.metrics.epoch_metrics` of every epoch, memoised by file stamps and
    arguments; ``files`` as in :func:`folder_key`."""
    files = folder_files(folder, files)
    f = load_folder(memo, folder, files)
    key = (folder_key(folder, files), "metrics", k_max, keep_twins)
    return memo.get(key, lambda: [epoch_metrics(e, k_max, keep_twins=keep_twins) for e in f.epochs])


def resolve_image(root: Path, base: Path | None, stored: str) -> str | None:
    """The data-root path of an image named ``stored`` in a file of folder ``base`` (see the module
    docstring; ``base`` None: a folder outside the data root, e.g. a job's, whose paths are read
    relative to the data root only), or None when it would leave the data root."""
    rel_base = "." if base is None else relative_to_root(root, base)
    candidates = ([str(PurePosixPath(rel_base) / stored)] if rel_base not in (".", "") else []) + [stored]
    fallback: str | None = None
    for cand in candidates:
        try:
            path = resolve_in_root(root, cand, must_exist=False)
        except PathError:
            continue
        if path.is_file():
            return relative_to_root(root, path)
        fallback = cand  # the last reading that stays in the root: the data root's
    return fallback


def epoch_table(root: Path, f: Folder, number: int, k: int, keep_twins: bool,
                in_data_root: bool = True) -> dict[str, Any]:
    """The review table of one epoch: one row per anchor slot with its first ``k`` ranked items
    (``in_data_root`` False: the folder is a job's, its data.json names data-root paths only).

    Returns:
        ``{"epoch", "k", "keep_twins", "batch_size", "rows": [{"anchor", "label", "image_index",
        "path", "src", "items": [{"rank", "label", "image_index", "path", "src", "distance",
        "is_match"}]}]}``; ``path`` as stored in data.json (None without it), ``src`` its data-root path
        (see :func:`resolve_image`).
    """
    e = f.epoch(number)
    k = max(1, min(k, MAX_TABLE_K, e.size - 1))
    pairs, dist = ranked(e, keep_twins)
    srcs: dict[str, str | None] = {}

    def image(label: int, idx: int) -> tuple[str | None, str | None]:
        if f.index is None:
            return None, None
        stored = f.index[label][idx]
        if stored not in srcs:
            srcs[stored] = resolve_image(root, f.path if in_data_root else None, stored)
        return stored, srcs[stored]

    rows = []
    for a, (label, idx) in enumerate(e.labels.tolist()):
        items = []
        for r, (lab, img) in enumerate(pairs[a, :k].tolist()):
            if lab < 0:
                continue
            path, src = image(lab, img)
            items.append({"rank": r + 1, "label": lab, "image_index": img, "path": path, "src": src,
                          "distance": float(dist[a, r]), "is_match": lab == label})
        path, src = image(label, idx)
        rows.append({"anchor": a, "label": label, "image_index": idx, "path": path, "src": src, "items": items})
    return {"epoch": e.epoch, "k": k, "keep_twins": keep_twins, "batch_size": e.size, "rows": rows}


# -- a job's review files --------------------------------------------------------------------------
#: Review sets of a job: the evaluations of its own folder (validation) and of its ``test/`` subfolder.
JOB_SETS = {"val": "", "test": "test"}


@dataclass(frozen=True)
class JobReview:
    """Where one job's review files are: ``base`` (inside ``job_dir``) and the sets found in it.

    Attributes:
        job_dir: the job's folder ``state_dir/jobs/<id>/``; every file is read through ``files``,
            an opener confined to it.
        base: the folder holding the epochs: the result of a succeeded job, else the work folder of a
            running (or failed) one, else the mirror beside its checkpoint (``checkpoint/review/``: the
            runner deletes a cancelled job's work folder, docs/training.md).
        sets: names of :data:`JOB_SETS` whose folder holds ``distances_*.npz`` (``val`` first).
    """

    job_dir: Path
    base: Path
    sets: tuple[str, ...]
    files: ConfinedFiles

    def folder(self, name: str) -> Path:
        """The folder of set ``name``; NotFoundError naming the sets there are."""
        if name not in self.sets:
            raise NotFoundError(f"job {self.job_dir.name} has no review set {name!r} "
                                f"(sets: {', '.join(self.sets) or 'none'})")
        return self.base / JOB_SETS[name]


def _has_epochs(folder: Path, files: ConfinedFiles) -> bool:
    try:
        return files.is_dir(folder) and bool(find_epochs(folder, files))
    except (NotFoundError, ParseError):  # gone meanwhile (work/ renamed to result/), or two files of one step
        return False


def job_review(job_dir: Path, result: Path | None) -> JobReview | None:
    """The review files of the job whose folder is ``job_dir`` (``result``: its result folder when it
    succeeded, else None), or None when it has none (yet).

    Raises:
        PathError: an epoch file there is a link leading out of the job's folder (never followed).
    """
    files = ConfinedFiles(job_dir, label=f"the folder of job {job_dir.name}")
    places = [result] if result is not None else [job_dir / "work", job_dir / "checkpoint" / "review"]
    for base in places:
        sets = tuple(name for name, sub in JOB_SETS.items() if _has_epochs(base / sub, files))
        if sets:
            return JobReview(job_dir, base, sets, files)
    return None


# -- form (b): descriptors ------------------------------------------------------------------------
@dataclass(frozen=True)
class Side:
    """Query or database side of a computed review.

    Attributes:
        descriptors: what was read. srcs: (N,) data-root image paths (None entries: none or refused).
        positions: (N, P) float64 metres or None. trajectory_id: the trajectory the rows follow, with
            poses: (N,) int64 pose positions in it (None when not tied to a trajectory).
    """

    descriptors: Descriptors
    srcs: tuple[str | None, ...] | None
    positions: np.ndarray | None
    trajectory_id: str | None = None
    poses: np.ndarray | None = None


@dataclass(frozen=True)
class Review:
    """A computed top-k review (form (b)): the exact top-k of every query and its metrics."""

    id: str
    query: Side
    database: Side
    k: int
    metric: str
    threshold_m: float
    indices: np.ndarray  # (Q, k) int64 database rows, nearest first
    distances: np.ndarray  # (Q, k) float32
    metrics: dict[str, object] | None
    seconds: float


def read_side(root: Path, path: Path, trajectory: LoadedTrajectory | None, poses_key: str = "poses",
              files: ConfinedFiles | None = None) -> Side:
    """Descriptors of one side with their image paths and positions.

    With ``trajectory``, the npz must hold ``poses_key``: (N,) int pose positions in it; positions then
    come from the trajectory's ``positions_xyz_m``. Without, from the npz's ``positions`` (if any).

    Args:
        files: the opener of a file outside the data root (a job's result folder), whose image paths
            are then read relative to the data root only; None: the data root's.
    Raises:
        PathError: ``path`` leads outside the data root ``root`` (or ``files``' folder).
        ParseError: from :func:`load_descriptors`, or a missing / malformed / out-of-range poses array.
    """
    base = path.parent if files is None else None
    files = ConfinedFiles(root) if files is None else files
    d = load_descriptors(path, files=files)
    srcs = tuple(resolve_image(root, base, p) for p in d.paths) if d.paths is not None else None
    if trajectory is None:
        return Side(d, srcs, d.positions)
    poses = _poses(path, poses_key, len(d.descriptors), len(trajectory.trajectory), files)
    return Side(d, srcs, np.asarray(trajectory.trajectory.positions_xyz_m, np.float64)[poses], trajectory.id, poses)


def _poses(path: Path, key: str, n: int, n_poses: int, files: ConfinedFiles) -> np.ndarray:
    z = files.load_npy(path)
    names = z.files if isinstance(z, np.lib.npyio.NpzFile) else []
    if key not in names:
        if names:
            z.close()
        raise ParseError(path, f"missing array (pose positions, needed with a trajectory; found: "
                               f"{', '.join(names) or 'a single .npy array'})", field=key)
    with z:
        a = read_member(path, z, key)
    if not np.issubdtype(a.dtype, np.integer) or a.shape != (n,):
        raise ParseError(path, f"expected ({n},) integers, found {a.dtype} with shape {a.shape}", field=key)
    if n and (a.min() < 0 or a.max() >= n_poses):
        raise ParseError(path, f"pose positions must lie in [0, {n_poses}) (the trajectory's poses)", field=key)
    return a.astype(np.int64)


def review_id(parts: list[object]) -> str:
    """16 hex digits naming a review by its inputs (stamps and parameters)."""
    return hashlib.sha256(repr(parts).encode()).hexdigest()[:16]


def compute_review(rid: str, query: Side, database: Side, k: int, metric: str, threshold_m: float,
                   max_bytes: int) -> Review:
    """Exact top-k (:func:`odoviz_server.review.topk.top_k`, bounded by ``max_bytes``) and its metrics
    (None without positions on both sides)."""
    if query.descriptors.descriptors.shape[1] != database.descriptors.descriptors.shape[1]:
        raise ConfError(f"{query.descriptors.path.name} has {query.descriptors.descriptors.shape[1]}-d "
                        f"descriptors but {database.descriptors.path.name} "
                        f"{database.descriptors.descriptors.shape[1]}-d")
    started = time.perf_counter()
    r = top_k(query.descriptors.descriptors, database.descriptors.descriptors, k, metric=metric,  # type: ignore[arg-type]
              max_bytes=max_bytes)
    metrics = None
    if query.positions is not None and database.positions is not None:
        if query.positions.shape[1] != database.positions.shape[1]:
            raise ConfError(f"query positions are {query.positions.shape[1]}-d but database positions "
                            f"{database.positions.shape[1]}-d")
        metrics = descriptor_metrics(r.indices, r.distances, query.positions, database.positions, threshold_m)
    return Review(rid, query, database, r.indices.shape[1], metric, threshold_m, r.indices, r.distances,
                  metrics, time.perf_counter() - started)


def review_summary(root: Path, r: Review) -> dict[str, Any]:
    """What lists a review: id, files, sizes, parameters, trajectories, whether positions are known."""
    return {"id": r.id, "query": relative_to_root(root, r.query.descriptors.path),
            "database": relative_to_root(root, r.database.descriptors.path),
            "num_queries": len(r.indices), "num_database": len(r.database.descriptors.descriptors),
            "k": r.k, "metric": r.metric, "threshold_m": r.threshold_m,
            "query_trajectory": r.query.trajectory_id, "database_trajectory": r.database.trajectory_id,
            "has_positions": r.metrics is not None, "seconds": round(r.seconds, 4)}


def _pos(side: Side, i: int) -> list[float] | None:
    return None if side.positions is None else [float(v) for v in side.positions[i]]


def review_table(root: Path, r: Review, k: int, offset: int, limit: int) -> dict[str, Any]:
    """Rows ``offset…offset+limit`` of a review in the shape of :func:`epoch_table` (``label`` and
    ``image_index`` None; ``index`` the database row; ``position`` and ``pose`` where known), plus
    the summary, the metrics and a decimated map of the positions."""
    k = max(1, min(k, r.k))
    q, d = r.query, r.database
    span = range(offset, min(offset + limit, len(r.indices)))
    tp = None
    if q.positions is not None and d.positions is not None:
        gap = d.positions[r.indices[span.start:span.stop, :k]] - q.positions[span.start:span.stop, None, :]
        tp = np.einsum("qkp,qkp->qk", gap, gap) <= r.threshold_m ** 2
    rows = []
    for a in span:
        items = [{"rank": j + 1, "index": int(i), "label": None, "image_index": None,
                  "path": d.descriptors.paths[i] if d.descriptors.paths else None,
                  "src": d.srcs[i] if d.srcs else None, "distance": float(r.distances[a, j]),
                  "is_match": None if tp is None else bool(tp[a - offset, j]), "position": _pos(d, int(i)),
                  "pose": None if d.poses is None else int(d.poses[i])}
                 for j, i in enumerate(r.indices[a, :k].tolist())]
        rows.append({"anchor": a, "label": None, "image_index": None,
                     "path": q.descriptors.paths[a] if q.descriptors.paths else None,
                     "src": q.srcs[a] if q.srcs else None, "position": _pos(q, a),
                     "pose": None if q.poses is None else int(q.poses[a]), "items": items})
    return {**review_summary(root, r), "k": k, "offset": offset, "rows": rows, "metrics": r.metrics,
            "map": _map(r)}


def _map(r: Review) -> dict[str, Any] | None:
    """Decimated (≤ MAP_POINTS) x, y of the database and query positions for the mini-map."""
    out = {}
    for name, side in (("database_xy", r.database), ("query_xy", r.query)):
        if side.positions is None:
            return None
        p = side.positions[:, :2]
        step = max(1, -(-len(p) // MAP_POINTS))
        out[name] = np.round(p[::step], 3).tolist()
    return out


class ReviewStore:
    """Computed reviews of one app (a bounded LRU; ids name their inputs, so a repeat is a hit)."""

    def __init__(self, max_items: int = 16) -> None:
        self.max_items = max_items
        self._items: OrderedDict[str, Review] = OrderedDict()
        self._lock = threading.Lock()
        self._listeners: list[Callable[[], None]] = []

    def get(self, rid: str) -> Review:
        """The review ``rid``; NotFoundError when unknown (or dropped)."""
        with self._lock:
            r = self._items.get(rid)
        if r is None:
            raise NotFoundError(f"no computed review with id {rid!r}; POST one first")
        return r

    def find(self, rid: str) -> Review | None:
        with self._lock:
            return self._items.get(rid)

    def put(self, r: Review) -> None:
        with self._lock:
            self._items[r.id] = r
            self._items.move_to_end(r.id)
            while len(self._items) > self.max_items:
                self._items.popitem(last=False)
            listeners = list(self._listeners)
        for listener in listeners:
            listener()

    def all(self) -> list[Review]:
        with self._lock:
            return list(self._items.values())

    def listen(self, callback: Callable[[], None]) -> Callable[[], None]:
        """Call ``callback()`` after each new review; returns a function that stops it."""
        with self._lock:
            self._listeners.append(callback)
        return lambda: self._unlisten(callback)

    def _unlisten(self, callback: Callable[[], None]) -> None:
        with self._lock:
            if callback in self._listeners:
                self._listeners.remove(callback)
