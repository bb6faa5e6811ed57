"""The Python API for notebooks and scripts: what the server does, without HTTP (docs/python.md).

::

    import odoviz_server as ov
    day = ov.open("oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv")
    night = ov.open("oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv")
    s = day.sample(12, 15)          # s.indices (K,) int64, s.positions_xyz_m (K, 3) ...
    m = ov.match(s, night)          # m.matches (K,) int64, -1 = no match; m.delta_m (K,) metres ...
    m.export("pairs.tum", "tum")    # or "kitti", "csv", "json" (docs/exports.md)

It is an edge like the CLI: the same trajectory store (parsers, disk cache), the same curation
pipelines and export writers, and numpy arrays out (read-only views of the loaded trajectory).

Cache and confinement (docs/decisions.md): trajectories are cached where the CLI and ``odoviz serve``
cache them (``$ODOVIZ_STATE_DIR/cache``, default ``~/.cache/odoviz-server/cache``; ``state_dir=``
overrides it), so a file parsed once by any of them is read back by the others. Without ``data_root``
a load reads the named file and its parser's companion folder only (as the CLI does) and exports
write absolute paths; with ``data_root`` the file must lie inside it, a relative path is taken from
it, and exports write paths relative to it (as the server does).
"""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal, sampled_poses_record
from odoviz_server.curation.locations import LocationClasses
from odoviz_server.curation.matching import Matches, MatchParams
from odoviz_server.curation.text_exports import write_export_files
from odoviz_server.errors import ConfError
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore
from odoviz_server.settings import default_state_dir

__all__ = ["Locations", "Match", "OpenTrajectory", "Sample", "locations", "match", "open"]

_lock = threading.Lock()
_registry: Any = None
#: One store per (cache folder, data root), so opening a file twice is a memory hit.
_stores: dict[tuple[Path, Path | None], TrajectoryStore] = {}


def _store(state_dir: Path | str | None, data_root: Path | None) -> TrajectoryStore:
    """The process's store for this cache and data root (built on first use, with the registry)."""
    global _registry
    cache = Path(state_dir).expanduser() / "cache" if state_dir is not None else default_state_dir(os.environ) / "cache"
    with _lock:
        if _registry is None:
            from odoviz_server.registry import build_registry  # the plugins: paid on the first open only

            _registry = build_registry()
        key = (cache, data_root)
        if key not in _stores:
            _stores[key] = TrajectoryStore(_registry, cache, data_root=data_root)
        return _stores[key]


def open(path: Path | str, parser: str | None = None, conf: dict[str, Any] | None = None, *,  # noqa: A001
         data_root: Path | str | None = None, state_dir: Path | str | None = None,
         progress: Progress = no_progress) -> OpenTrajectory:
    """Load a trajectory file (through the disk cache) with ``parser`` (None: detect it) and ``conf``.

    Args:
        path: the file; relative paths are taken from ``data_root`` when given, else the current folder.
        parser: a registered parser name (``"tum"``, ``"kitti"``, ``"robotcar_ins"`` …), None to detect.
        conf: parser options (e.g. ``{"origin_lla": [lat, lon, alt]}`` to put several runs in one frame).
        data_root: confine every file the parser reads to this folder; exports name files relative to it.
        state_dir: where the cache lives (``<state_dir>/cache``); default as for the CLI.

    Raises:
        NotFoundError, PathError (outside ``data_root``), UnknownParserError, ConfError, ParseError.
    """
    root = Path(data_root).expanduser().absolute() if data_root is not None else None
    file = Path(path).expanduser()
    if not file.is_absolute():
        file = (root / file) if root is not None else file.absolute()
    loaded = _store(state_dir, root).open(file, parser, conf, progress)
    return OpenTrajectory(loaded, root)


@dataclass(frozen=True)
class OpenTrajectory:
    """A loaded trajectory: its arrays (read-only numpy), summary, and the curation operations.

    Attributes:
        loaded: the store's record (parser class, resolved conf, summary, cache id).
        base: the data root exports are written relative to (None: absolute paths).
    """

    loaded: LoadedTrajectory
    base: Path | None = None

    @property
    def trajectory(self) -> Trajectory:
        """The model's trajectory (every field; see ``odoviz_server/model/trajectory.py``)."""
        return self.loaded.trajectory

    @property
    def traversal(self) -> Traversal:
        return Traversal.of(self.loaded)

    @property
    def id(self) -> str:
        return self.loaded.id

    @property
    def path(self) -> Path:
        return self.loaded.path

    @property
    def parser(self) -> str:
        return self.loaded.parser.name

    @property
    def summary(self) -> dict[str, Any]:
        """What ``odoviz info`` shows: counts, duration, path length, frame, notes …"""
        return dict(self.loaded.summary)

    @property
    def timestamps_s(self) -> np.ndarray:
        """(N,) float64 seconds."""
        return self.trajectory.timestamps_s

    @property
    def positions_xyz_m(self) -> np.ndarray:
        """(N, 3) float64 metres in ``trajectory.meta.frame`` (ENU about ``meta.origin_lla`` for GPS data)."""
        return self.trajectory.positions_xyz_m

    @property
    def orientations_wxyz(self) -> np.ndarray | None:
        """(N, 4) float64 body-to-frame unit quaternions (w first), or None."""
        return self.trajectory.orientations_wxyz

    @property
    def headings_deg(self) -> np.ndarray | None:
        """(N,) float64 degrees clockwise from north in [0, 360), or None."""
        return self.trajectory.headings_deg

    @property
    def gps_lla(self) -> np.ndarray | None:
        """(N, 3) float64 latitude, longitude (degrees), altitude (metres), or None."""
        return self.trajectory.gps_lla

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: False where a pose has no usable position."""
        return self.trajectory.valid

    def __len__(self) -> int:
        return len(self.trajectory)

    def __repr__(self) -> str:
        return f"<OpenTrajectory {self.path.name} ({self.parser}, {len(self)} poses, id {self.id})>"

    def sample(self, every_m: float | None = None, every_deg: float | None = None) -> Sample:
        """Adaptive sampling (docs/methods.md §2): keep a pose every ``every_m`` metres along the
        ground plane or after more than ``every_deg`` degrees of heading change (``float("inf")``:
        distance only); None takes the parser's default."""
        kept = curation.sample(self.traversal, every_m, every_deg)
        return Sample(self, kept.indices, kept.every_m, kept.every_deg)

    def all_poses(self) -> Sample:
        """Every valid pose, as a :class:`Sample` (dense queries for :func:`match`)."""
        return Sample(self, np.flatnonzero(self.valid), 0.0, 0.0, dense=True)


@dataclass(frozen=True)
class Sample:
    """Kept poses of one trajectory: ``indices`` (K,) int64 pose positions in it, in time order."""

    of: OpenTrajectory
    indices: np.ndarray
    every_m: float
    every_deg: float
    dense: bool = False

    def __len__(self) -> int:
        return len(self.indices)

    @property
    def settings(self) -> dict[str, Any]:
        return {"all": True} if self.dense else {"every_m": self.every_m, "every_deg": self.every_deg}

    @property
    def timestamps_s(self) -> np.ndarray:
        """(K,) seconds of the kept poses."""
        return self.of.timestamps_s[self.indices]

    @property
    def positions_xyz_m(self) -> np.ndarray:
        """(K, 3) metres of the kept poses, in the trajectory's frame."""
        return self.of.positions_xyz_m[self.indices]

    @property
    def headings_deg(self) -> np.ndarray | None:
        h = self.of.headings_deg
        return None if h is None else h[self.indices]

    def record(self) -> dict[str, Any]:
        """The ``sampled_poses`` export record (docs/exports.md)."""
        return sampled_poses_record(self.of.traversal, self.indices, self.settings, self.of.base)

    def export(self, path: Path | str, format: str = "json") -> list[Path]:  # noqa: A002
        """Write the sampled poses as ``format`` (json, tum, kitti, csv); returns the files written
        (KITTI adds ``<stem>_times.txt``)."""
        return write_export_files(Path(path), self.record(), [self.of.traversal], format)


def _queries(q: Sample | OpenTrajectory) -> Sample:
    if isinstance(q, OpenTrajectory):
        return q.sample()
    if isinstance(q, Sample):
        return q
    raise ConfError(f"match: queries must be a Sample or an OpenTrajectory, got {type(q).__name__}")


def _targets(targets: OpenTrajectory | Sequence[OpenTrajectory]) -> tuple[list[OpenTrajectory], bool]:
    single = isinstance(targets, OpenTrajectory)
    found = [targets] if isinstance(targets, OpenTrajectory) else list(targets)
    if not found or not all(isinstance(t, OpenTrajectory) for t in found):
        raise ConfError("match: targets must be one OpenTrajectory or a non-empty list of them")
    return found, single


@dataclass(frozen=True)
class Match:
    """Correspondences (Eq. 3.1) of a sample's poses in one or more target trajectories.

    Arrays are (Q,) when :func:`match` got one target, (T, Q) for a list of T targets.
    """

    queries: Sample
    targets: list[OpenTrajectory]
    per_target: list[Matches]
    params: MatchParams
    single: bool = True
    camera: str | None = None

    def _column(self, name: str) -> np.ndarray:
        stacked = np.stack([getattr(m, name) for m in self.per_target])
        return stacked[0] if self.single else stacked

    @property
    def query_indices(self) -> np.ndarray:
        """(Q,) int64 query pose positions in the reference."""
        return self.queries.indices

    @property
    def matches(self) -> np.ndarray:
        """int64 pose positions in the target, -1 where a query has no match."""
        return self._column("matches")

    @property
    def matched(self) -> np.ndarray:
        return self.matches >= 0

    @property
    def delta_m(self) -> np.ndarray:
        """float64 Δd in metres, NaN where unmatched."""
        return self._column("delta_m")

    @property
    def delta_deg(self) -> np.ndarray:
        """float64 |Δθ| in degrees, NaN where unmatched."""
        return self._column("delta_deg")

    @property
    def loss(self) -> np.ndarray:
        return self._column("loss")

    @property
    def beta_star(self) -> np.ndarray:
        return self._column("beta_star")

    def record(self) -> dict[str, Any]:
        """The ``correspondences`` export record (docs/exports.md)."""
        return curation.correspondences_export(self.queries.of.traversal, [t.traversal for t in self.targets],
                                               self.per_target, self.queries.settings, self.params, self.camera,
                                               self.queries.of.base)

    def export(self, path: Path | str, format: str = "json") -> list[Path]:  # noqa: A002
        """Write the correspondences as ``format``; TUM/KITTI write, per target t, the matched queries'
        reference poses (``<stem>_t{t}_reference``) and their matches (``<stem>_t{t}_target``)."""
        traversals = [self.queries.of.traversal, *(t.traversal for t in self.targets)]
        return write_export_files(Path(path), self.record(), traversals, format)


def match(queries: Sample | OpenTrajectory, targets: OpenTrajectory | Sequence[OpenTrajectory], *,
          camera: str | None = None, progress: Progress = no_progress, **params: float) -> Match:
    """Match ``queries`` (a :class:`Sample`, or a trajectory sampled with its parser's defaults) in
    ``targets`` with Eq. 3.1. ``params``: ``alpha``, ``beta``, ``tau_loss``, ``tau_beta_d_m``,
    ``tau_beta_theta_deg``, ``radius_m`` (defaults: the original matcher's).

    Raises:
        ConfError: an unknown or out-of-range parameter, GPS on one side only, no target.
    """
    sample = _queries(queries)
    found, single = _targets(targets)
    match_params = MatchParams.from_dict(params)
    per_target = curation.match(sample.of.traversal, sample.indices, [t.traversal for t in found], match_params,
                                progress)
    return Match(sample, found, per_target, match_params, single, camera)


@dataclass(frozen=True)
class Locations:
    """Location classes (docs/methods.md §4): ``location_ids`` (N,) int64 per reference pose (−1 =
    invalid), ``classes``, the dense matches used, and the export record."""

    reference: OpenTrajectory
    others: list[OpenTrajectory]
    location_ids: np.ndarray
    classes: LocationClasses
    matches: list[Matches]
    record: dict[str, Any] = field(repr=False)

    def export(self, path: Path | str, format: str = "json") -> list[Path]:  # noqa: A002
        """Write the location classes as ``json`` or ``csv`` (one row per item)."""
        return write_export_files(Path(path), self.record, [], format)


def locations(reference: OpenTrajectory, others: OpenTrajectory | Sequence[OpenTrajectory], *,
              d_loc_m: float = 1.0, theta_loc_deg: float = 15.0, g_plus: int = 10, g_minus: int = 5,
              camera: str | None = None, progress: Progress = no_progress, **params: float) -> Locations:
    """Dense-match every valid reference pose in ``others``, cut the reference into locations and
    group ``g_plus`` consecutive ones into classes (the pipeline of ``odoviz locations``)."""
    found, _ = _targets(others)
    result = curation.locations(reference.traversal, [t.traversal for t in found], d_loc_m=d_loc_m,
                                theta_loc_deg=theta_loc_deg, g_plus=g_plus, g_minus=g_minus,
                                params=MatchParams.from_dict(params), camera=camera, base=reference.base,
                                progress=progress)
    return Locations(reference, found, result.location_ids, result.classes, result.matches, result.record)
