"""Pose correspondences across traversals (docs/methods.md §3, Eq. 3.1), with a spatial index.

For each query pose ``x`` (positions into a *reference* trajectory, usually its adaptively sampled
poses) find the pose ``y`` of a *target* trajectory with the least loss (Eq. 3.1)::

    loss = α·Δd + β*·Δθ_norm,   Δθ_norm = |Δθ| / 180°,
    β*   = β·θ_acc / τ_βθ  if θ_acc > τ_βθ, else β.

* ``Δd`` (metres): the haversine distance (R = 6,378,137 m) when both trajectories have GPS;
  the ground-plane Euclidean distance (``ground_axes`` of ``positions_xyz_m``: the reference's
  ``meta.ground_axes`` unless given) when neither has, which is only meaningful if both are in one
  frame (e.g. ENU about the same ``origin_lla``, or one KITTI sequence against itself): nothing can
  check that, beyond refusing targets whose declared ground plane differs. One with GPS and one without: ConfError.
* ``Δθ``: the absolute wrapped heading difference in [0°, 180°]; the loss uses it normalised by
  180° (the original divided by π), so β = 12 weighs a 180° mismatch as 12 m. Where either trajectory
  has no headings, Δθ = 0 (distance-only matching) and ``delta_deg`` reports that 0.
* ``θ_acc`` (degrees): the absolute heading change accumulated along the *reference* from the
  query pose over its valid poses up to and including the first one at least ``τ_βd`` metres further
  on (the end of the trajectory if none is): a prefix-sum difference, so it is vectorised.
* Candidates: the target's valid poses (with finite coordinates) with ``Δd ≤ radius_m``. A query's
  match is its lowest-loss candidate (ties: the lower target position) if that loss ``≤ τ_loss``.
* One-to-one per target traversal, in one pass as in the original: when several queries pick the
  same target pose, the lowest loss keeps it (ties: the query that comes first in ``queries``) and
  the others get **no match** (they do not fall back to their second-best candidate).
* Invalid query poses get no match, and ``beta_star`` NaN.

Spatial index (never an all-pairs matrix): both sides are projected to a plane (the ground plane,
or for GPS an equirectangular projection whose worst-case distortion over the data is bounded
exactly, so that no candidate is missed) and the target poses are sorted by ``row · W + x`` with rows
a quarter of the search radius high. Each query looks up one key window per row within reach (as
wide as the ellipse that holds every pose within the radius) with ``searchsorted``; the windows'
pairs are expanded with numpy in chunks of at most ``PAIR_BUDGET`` pairs, and their exact Δd (for
GPS the haversine, computed from unit vectors) decides. Since ``loss ≥ α·Δd``, the search radius
is ``min(radius_m, τ_loss/α)``. See docs/matching.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import PurePath
from typing import Any

import numpy as np

from odoviz_server.curation.sampling import steps_of
from odoviz_server.errors import ConfError
from odoviz_server.model.geo import EARTH_RADIUS_M
from odoviz_server.model.parser_base import Progress
from odoviz_server.model.trajectory import Trajectory, check_positions

#: Most (query, candidate) pairs processed at once: ~100 bytes each, small enough to stay in cache.
PAIR_BUDGET = 1 << 17
#: Rows of the index per search radius (more rows: windows closer to the search circle, more lookups).
ROWS_PER_RADIUS = 4
#: Relative widening of search windows, far above float rounding, so no boundary candidate is missed.
_MARGIN = 1e-6


# -- parameters -------------------------------------------------------------------------------
@dataclass(frozen=True)
class MatchParams:
    """Parameters of Eq. 3.1 (defaults: the original Oxford matcher).

    Attributes:
        alpha: weight of Δd (per metre), finite ≥ 0.
        beta: weight of Δθ normalised by 180° (β = 12: a 180° mismatch costs 12), finite ≥ 0.
        tau_loss: keep a match only if loss ≤ tau_loss (≥ 0, ∞ allowed).
        tau_beta_d_m: θ_acc is accumulated along the reference over the next τ_βd metres (≥ 0, ∞ allowed).
        tau_beta_theta_deg: τ_βθ, degrees (> 0, ∞ allowed: then β* = β always).
        radius_m: candidates farther than this are discarded, metres (finite > 0).
    """

    alpha: float = 1.0
    beta: float = 12.0
    tau_loss: float = 10.0
    tau_beta_d_m: float = 10.0
    tau_beta_theta_deg: float = 15.0
    radius_m: float = 30.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            _check_param(f.name, value)
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> MatchParams:
        """Params from a (partial) mapping; missing keys take the defaults.

        Raises:
            ConfError: an unknown key, or a value of the wrong type, NaN, negative or out of range.
        """
        if values is not None and not isinstance(values, Mapping):
            raise ConfError(f"matching: parameters must be a mapping, got {type(values).__name__}")
        values = dict(values or {})
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(values) - set(known))
        if unknown:
            raise ConfError(f"matching: unknown parameter(s) {unknown}; known: {known}")
        return cls(**values)

    def to_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


#: name -> (lowest allowed value, whether it may equal it, whether ∞ is allowed)
_RANGES: dict[str, tuple[float, bool, bool]] = {
    "alpha": (0.0, True, False), "beta": (0.0, True, False), "tau_loss": (0.0, True, True),
    "tau_beta_d_m": (0.0, True, True), "tau_beta_theta_deg": (0.0, False, True), "radius_m": (0.0, False, False),
}


def _check_param(name: str, value: Any) -> None:
    """Raise ConfError unless ``value`` is a real number in the range ``_RANGES[name]`` allows."""
    low, inclusive, infinite = _RANGES[name]
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfError(f"matching: {name} must be a number, got {value!r}")
    value = float(value)
    ok = not math.isnan(value) and (value >= low if inclusive else value > low) and \
        (infinite or math.isfinite(value))
    if not ok:
        bound = f"{'>=' if inclusive else '>'} {low:g}" + ("" if infinite else ", finite")
        raise ConfError(f"matching: {name} must be a number {bound}, got {value!r}")


# -- result -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Matches:
    """For each query pose, at most one match in one target traversal.

    Attributes:
        queries: (Q,) int64 positions in the reference trajectory (as given).
        matches: (Q,) int64 positions in the target trajectory, -1 = no match.
        delta_m: (Q,) float64 Δd in metres, NaN where unmatched.
        delta_deg: (Q,) float64 |Δθ| in degrees, NaN where unmatched (0 where headings are absent).
        beta_star: (Q,) float64 β* used for that query (NaN for invalid query poses).
        loss: (Q,) float64 loss of Eq. 3.1, NaN where unmatched.
    """

    queries: np.ndarray
    matches: np.ndarray
    delta_m: np.ndarray
    delta_deg: np.ndarray
    beta_star: np.ndarray
    loss: np.ndarray

    def __post_init__(self) -> None:
        for f in fields(self):
            a = np.array(getattr(self, f.name), np.int64 if f.name in ("queries", "matches") else np.float64)
            a.flags.writeable = False
            object.__setattr__(self, f.name, a)

    def __len__(self) -> int:
        return len(self.queries)

    @property
    def matched(self) -> np.ndarray:
        """(Q,) bool: True where the query has a match."""
        return self.matches >= 0


# -- the two sides ----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Side:
    """The usable poses of one side: ``rows`` (n,) positions into ``queries`` (query side) or into the
    trajectory (target side), ``plane`` (n, 2) grid coordinates in metres, ``exact`` (n, 2 or 3)
    coordinates for Δd (ground plane, or unit vectors for GPS), ``headings`` (n,) degrees or None."""

    rows: np.ndarray
    plane: np.ndarray
    exact: np.ndarray
    headings: np.ndarray | None


def _name(t: Trajectory, other: Trajectory | None = None) -> str:
    """Short name of ``t`` for messages: its source files' basenames, with parent folders added where
    ``other`` has the same basenames (two RobotCar runs are both ``gps/ins.csv``)."""
    def names(traj: Trajectory, depth: int) -> str:
        parts = [PurePath(s).parts[-depth:] for s in traj.meta.source_files]
        return ", ".join(str(PurePath(*p)) for p in parts if p) or traj.meta.dataset or "<unnamed trajectory>"

    for depth in (1, 2, 3):
        if other is None or names(t, depth) != names(other, depth):
            return names(t, depth)
    return names(t, 1)


def _uses_gps(reference: Trajectory, target: Trajectory) -> bool:
    """True for haversine Δd (both have GPS), False for the ground plane (neither); else ConfError."""
    if reference.has_gps != target.has_gps:
        lacking, having = (target, reference) if reference.has_gps else (reference, target)
        raise ConfError(f"matching: GPS required but absent in {_name(lacking, having)} "
                        f"({_name(having, lacking)} has GPS, so distances are haversine)")
    return reference.has_gps



def _usable(t: Trajectory, gps: bool, ground_axes: tuple[int, int]) -> np.ndarray:
    """(N,) bool: valid poses whose coordinates (GPS or ground plane) are finite."""
    coords = t.gps_lla[:, :2] if gps and t.gps_lla is not None else t.positions_xyz_m[:, list(ground_axes)]
    return t.valid & np.isfinite(coords).all(axis=1)


def _side(t: Trajectory, poses: np.ndarray, rows: np.ndarray, gps: bool, ground_axes: tuple[int, int],
          headings: bool) -> _Side:
    """The :class:`_Side` of trajectory ``t``'s poses ``poses`` (``rows``: what to call them)."""
    h = np.mod(t.headings_deg[poses], 360.0) if headings and t.headings_deg is not None else None
    if gps and t.gps_lla is not None:
        lat, lon = np.radians(t.gps_lla[poses, 0]), np.radians(t.gps_lla[poses, 1])
        unit = np.column_stack([np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon), np.sin(lat)])
        return _Side(rows, np.column_stack([lon, lat]), unit, h)  # plane: radians until _project
    ground = t.positions_xyz_m[poses][:, list(ground_axes)]
    return _Side(rows, ground, ground, h)


def _project(query: _Side, target: _Side, radius_m: float) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Equirectangular (x, y) metres of both GPS sides and the window half-widths (r_x, r_y) that are
    sure to hold every pose within ``radius_m`` of a query.

    y = R·φ, so |Δy| ≤ Δd exactly. x = R·cos φ0·wrap(λ − λ0): the haversine gives
    |sin(Δλ/2)| ≤ sin(Δd/2R) / cos φ_max over the data, which bounds |Δx|. Where that bound fails
    (near a pole) or the data reach the longitude seam opposite λ0, r_x is infinite (whole rows).
    """
    lonlat = np.concatenate([query.plane, target.plane])
    lam0 = math.atan2(np.sin(lonlat[:, 0]).mean(), np.cos(lonlat[:, 0]).mean())
    phi0 = 0.5 * (lonlat[:, 1].min() + lonlat[:, 1].max())
    cos_min = float(np.cos(np.abs(lonlat[:, 1]).max()))
    s = math.sin(radius_m / (2 * EARTH_RADIUS_M)) / cos_min if cos_min > 0 else math.inf
    dlam = 2 * math.asin(s) if s < 1 else math.inf
    wrapped = [np.mod(side.plane[:, 0] - lam0 + math.pi, 2 * math.pi) - math.pi for side in (query, target)]
    if dlam == math.inf or np.abs(np.concatenate(wrapped)).max() + dlam >= math.pi:
        r_x = math.inf
    else:
        r_x = EARTH_RADIUS_M * math.cos(phi0) * dlam * (1 + _MARGIN)
    xy = [np.column_stack([EARTH_RADIUS_M * math.cos(phi0) * w, EARTH_RADIUS_M * side.plane[:, 1]])
          for w, side in zip(wrapped, (query, target), strict=True)]
    return xy[0], xy[1], r_x, radius_m * (1 + _MARGIN)


# -- losses -----------------------------------------------------------------------------------
def _beta_star(reference: Trajectory, queries: np.ndarray, params: MatchParams,
               ground_axes: tuple[int, int]) -> np.ndarray:
    """(Q,) β* of each query (NaN where the query pose is invalid), from θ_acc along the reference."""
    steps = steps_of(reference, ground_axes)
    out = np.full(len(queries), math.nan)
    k = np.searchsorted(steps.poses, queries)
    ok = k < len(steps.poses)
    ok[ok] = steps.poses[k[ok]] == queries[ok]
    k = k[ok]
    # First pose at least τ_βd further on (not before the query: zero steps repeat cum_m values).
    j = np.searchsorted(steps.cum_m, steps.cum_m[k] + params.tau_beta_d_m, side="left")
    j = np.minimum(np.maximum(j, k), len(steps.poses) - 1)
    theta_acc = steps.cum_deg[j] - steps.cum_deg[k]
    tau = params.tau_beta_theta_deg
    scaled = params.beta * theta_acc / tau if math.isfinite(tau) else np.full(len(k), params.beta)
    out[ok] = np.where(theta_acc > tau, scaled, params.beta)
    return out


@dataclass
class _Best:
    """Best candidate per query of one chunk: rows (query-side rows), target positions, Δd, |Δθ|, loss."""

    rows: np.ndarray
    target: np.ndarray
    delta_m: np.ndarray
    delta_deg: np.ndarray
    loss: np.ndarray


def _best_of_pairs(q_row: np.ndarray, t_pos: np.ndarray, d: np.ndarray, dtheta: np.ndarray,
                   loss: np.ndarray) -> _Best:
    """Per query (pairs grouped by ``q_row``), the pair of least loss; ties: the lower ``t_pos``."""
    starts = np.flatnonzero(np.r_[True, q_row[1:] != q_row[:-1]])
    sizes = np.diff(np.r_[starts, len(q_row)])
    least = np.minimum.reduceat(loss, starts)
    is_least = loss == np.repeat(least, sizes)
    first_t = np.minimum.reduceat(np.where(is_least, t_pos, np.iinfo(np.int64).max), starts)
    pick = np.flatnonzero(is_least & (t_pos == np.repeat(first_t, sizes)))
    return _Best(q_row[pick], t_pos[pick], d[pick], dtheta[pick], loss[pick])


# -- the spatial index ------------------------------------------------------------------------
@dataclass(frozen=True)
class _Grid:
    """Sorted keys ``row·width + x`` of the target poses (rows of height ``row_h`` along y).

    Every target within the ellipse |Δx/r_x|² + |Δy/r_y|² ≤ 1 of a query (which holds each pose
    within the search radius) lies in the key window of one of the rows ρ − span … ρ + span about the
    query's row ρ; each row's window is as wide as the ellipse at that row's nearest y (``ellipse``
    False: as wide as r_x in every row). ``slack`` and ``y_slack`` absorb float rounding; ``width``
    exceeds the x extent by more than 2·(r_x + slack), so windows of different rows never overlap.
    """

    keys: np.ndarray
    origin: tuple[float, float]
    row_h: float
    width: float
    span: int
    r_x: float
    r_y: float
    ellipse: bool
    slack: float
    y_slack: float

    @classmethod
    def build(cls, target_xy: np.ndarray, query_xy: np.ndarray, r_x: float, r_y: float) -> tuple[_Grid, np.ndarray]:
        """The grid of ``target_xy`` (n, 2) and the (n,) order that sorts the targets by key."""
        both = np.concatenate([target_xy, query_xy])
        lo, hi = both.min(axis=0), both.max(axis=0)
        extent_x, extent_y = float(hi[0] - lo[0]), float(hi[1] - lo[1])
        ellipse = r_x <= extent_x and r_y > 0
        r_x = min(r_x, extent_x)  # |Δx| never exceeds the extent: an infinite r_x means whole rows
        row_h = max(r_y / ROWS_PER_RADIUS, extent_y / 2**30, 1e-9)
        span = max(1, math.ceil(r_y / row_h))
        nrows = extent_y / row_h + 2 * span + 2
        width0 = extent_x + 2 * r_x + 1.0
        slack = 16 * float(np.spacing(2 * nrows * width0)) + 16 * float(np.spacing(max(extent_x, 1.0)))
        y_slack = 1e-9 * r_y + 16 * float(np.spacing(extent_y + nrows * row_h))
        grid = cls(np.zeros(0), (float(lo[0]), float(lo[1])), row_h, width0 + 4 * slack, span, r_x, r_y,
                   ellipse, slack, y_slack)
        keys = grid._key(grid._rows(target_xy), target_xy)
        order = np.argsort(keys, kind="stable")
        return dataclasses.replace(grid, keys=keys[order]), order

    def _rows(self, xy: np.ndarray) -> np.ndarray:
        return np.floor((xy[:, 1] - self.origin[1]) / self.row_h)

    def _key(self, rows: np.ndarray, xy: np.ndarray) -> np.ndarray:
        return rows * self.width + (xy[:, 0] - self.origin[0])

    def windows(self, query_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Q, 2·span + 1) int64 [lo, hi) ranges into the sorted targets holding each query's candidates."""
        rows = self._rows(query_xy)
        y = query_xy[:, 1] - self.origin[1]
        lo, hi = [], []
        for j in range(-self.span, self.span + 1):
            row = rows + j
            half = np.full(len(rows), self.r_x)
            if self.ellipse and j != 0:
                # Nearest y of that row to the query, a little less for rounding.
                gap = (y - (row + 1) * self.row_h) if j < 0 else (row * self.row_h - y)
                gap = np.maximum(gap - self.y_slack, 0.0) / self.r_y
                half = self.r_x * np.sqrt(np.maximum(1.0 - gap * gap, 0.0))
            centre = self._key(row, query_xy)
            lo.append(np.searchsorted(self.keys, centre - (half + self.slack), side="left"))
            hi.append(np.searchsorted(self.keys, centre + (half + self.slack), side="right"))
        return np.column_stack(lo), np.column_stack(hi)


@dataclass(frozen=True)
class _Index:
    """The target side sorted by grid key: ``coords`` for Δd (unit x, y, z or ground x, y), each (n,);
    ``headings`` (n,) in [0, 360) or None; ``positions`` (n,) positions in the target trajectory."""

    grid: _Grid
    coords: tuple[np.ndarray, ...]
    headings: np.ndarray | None
    positions: np.ndarray


def _index(query: _Side, target: _Side, gps: bool, radius_m: float) -> tuple[_Index, np.ndarray]:
    """The index of ``target`` for searches within ``radius_m``, and the queries' grid coordinates."""
    if gps:
        q_xy, t_xy, r_x, r_y = _project(query, target, radius_m)
    else:
        q_xy, t_xy = query.plane, target.plane
        r_x = r_y = radius_m * (1 + _MARGIN)
    grid, order = _Grid.build(t_xy, q_xy, r_x, r_y)
    coords = tuple(np.ascontiguousarray(target.exact[order, k]) for k in range(target.exact.shape[1]))
    headings = None if target.headings is None else target.headings[order]
    return _Index(grid, coords, headings, target.rows[order]), q_xy


def _chunks(counts: np.ndarray, budget: int) -> Iterator[slice]:
    """Consecutive slices of queries holding at most ``budget`` pairs each (one query may exceed it)."""
    ends = np.cumsum(counts)
    start = 0
    while start < len(counts):
        base = ends[start - 1] if start else 0
        stop = max(int(np.searchsorted(ends, base + budget, side="right")), start + 1)
        yield slice(start, stop)
        start = stop


def _expand(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q,) pair counts and (P,) positions into the sorted targets of the pairs of (Q, W) windows."""
    counts = np.maximum(hi - lo, 0).ravel()
    first = np.cumsum(counts) - counts
    pos = np.repeat(lo.ravel() - first, counts) + np.arange(int(counts.sum()))
    return counts.reshape(lo.shape).sum(axis=1), pos


def _chord_limit(radius_m: float, gps: bool) -> float:
    """Squared chord (unit sphere) or squared distance at ``radius_m``, widened for rounding."""
    if gps:
        return (2 * math.sin(min(radius_m / (2 * EARTH_RADIUS_M), math.pi / 2))) ** 2 * (1 + _MARGIN)
    return radius_m**2 * (1 + _MARGIN)


def _pairs(query: _Side, idx: _Index, query_xy: np.ndarray, gps: bool, radius_m: float,
           progress: Progress, label: str) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Chunks of (query-side rows, sorted-target positions, Δd) of the pairs with Δd ≤ ``radius_m``.

    Squared chords (GPS) or squared distances are compared first; the exact Δd (haversine from the
    chord: a = (chord/2)², Δd = 2R·asin(√a)) is computed for the pairs that pass only.
    """
    lo, hi = idx.grid.windows(query_xy)
    chunks = list(_chunks(np.maximum(hi - lo, 0).sum(axis=1), PAIR_BUDGET))
    limit = _chord_limit(radius_m, gps)
    for n, part in enumerate(chunks):
        counts, pos = _expand(lo[part], hi[part])
        sq = np.zeros(len(pos))
        for q_axis, t_axis in zip(query.exact.T, idx.coords, strict=True):
            diff = np.repeat(q_axis[part], counts) - t_axis[pos]
            sq += diff * diff
        near = np.flatnonzero(sq <= limit)
        q_rows = np.repeat(np.arange(part.start, part.stop), counts)[near]
        sq = sq[near]
        d = 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.minimum(sq / 4, 1.0))) if gps else np.sqrt(sq)
        keep = d <= radius_m
        progress((n + 1) / len(chunks), label)
        yield q_rows[keep], pos[near][keep], d[keep]


def _match_side(query: _Side, idx: _Index, query_xy: np.ndarray, gps: bool, beta_star: np.ndarray,
                params: MatchParams, progress: Progress, label: str) -> tuple[list[_Best], bool]:
    """Best candidates of every query (before one-to-one), and whether any pair was within
    ``radius_m`` (known only when the search radius is ``radius_m``; else False)."""
    r_search = _search_radius(params)
    weight = beta_star[query.rows] / 180.0  # β* / 180°: Δθ is normalised by 180° (Eq. 3.1)
    found: list[_Best] = []
    any_near = False
    for q_rows, pos, d in _pairs(query, idx, query_xy, gps, r_search, progress, label):
        any_near = any_near or len(d) > 0
        if query.headings is not None and idx.headings is not None:
            dtheta = np.abs(idx.headings[pos] - query.headings[q_rows])
            dtheta = np.minimum(dtheta, 360.0 - dtheta)  # both in [0, 360): wrapped |Δθ| in [0, 180]
        else:
            dtheta = np.zeros(len(d))
        loss = params.alpha * d + weight[q_rows] * dtheta  # Eq. 3.1
        keep = np.flatnonzero(loss <= params.tau_loss)
        if len(keep):
            found.append(_best_of_pairs(q_rows[keep], idx.positions[pos[keep]], d[keep], dtheta[keep], loss[keep]))
    return found, any_near and r_search >= params.radius_m


def _search_radius(params: MatchParams) -> float:
    """Radius of the index search: ``loss ≥ α·Δd``, so no pose beyond τ_loss/α can be kept."""
    return min(params.radius_m, params.tau_loss / params.alpha) if params.alpha > 0 else params.radius_m


def _ever_near(query: _Side, target: _Side, gps: bool, radius_m: float) -> bool:
    """Whether any query lies within ``radius_m`` of any target (stops at the first chunk that does)."""
    idx, query_xy = _index(query, target, gps, radius_m)
    return any(len(d) for _, _, d in _pairs(query, idx, query_xy, gps, radius_m, lambda f, m: None, ""))


def _one_to_one(best: _Best) -> np.ndarray:
    """Indices into ``best`` of the winners: per target pose the least loss, ties the first query."""
    order = np.lexsort((best.rows, best.loss, best.target))
    t = best.target[order]
    first = np.r_[True, t[1:] != t[:-1]]
    return order[first]


# -- public API -------------------------------------------------------------------------------
def match_poses(reference: Trajectory, queries: np.ndarray, target: Trajectory,
                params: MatchParams = MatchParams(), ground_axes: tuple[int, int] | None = None,
                progress: Progress | None = None) -> Matches:
    """Match the query poses of ``reference`` to the poses of ``target`` (Eq. 3.1; module docstring).

    Args:
        reference: the trajectory the queries come from (θ_acc is accumulated along it).
        queries: (Q,) integer positions in ``reference`` (e.g. from ``adaptive_sample``).
        target: the traversal to find matches in.
        params: Eq. 3.1's weights and thresholds.
        ground_axes: the ground plane of ``positions_xyz_m`` (KITTI: ``(0, 2)``), used for Δd without
            GPS and for θ_acc's distances along a reference without GPS. None (the default): the
            reference's ``meta.ground_axes``, which each target without GPS must share.
        progress: optional callback ``(fraction, message)``.
    Returns:
        :class:`Matches` of length Q.
    Raises:
        ConfError: bad params or queries; GPS on one side only; a target without valid poses; a
            target without GPS whose ground plane differs from the reference's (``ground_axes`` None);
            traversals whose usable poses never come within ``radius_m`` of each other.
    """
    return match_traversals(reference, queries, [target], params, ground_axes, progress)[0]


def match_traversals(reference: Trajectory, queries: np.ndarray, targets: Sequence[Trajectory],
                     params: MatchParams = MatchParams(), ground_axes: tuple[int, int] | None = None,
                     progress: Progress | None = None) -> list[Matches]:
    """:func:`match_poses` of the same queries against each of ``targets`` (β* computed once).

    Returns:
        One :class:`Matches` per target, in order; one-to-one holds within each target.
    """
    if not isinstance(params, MatchParams):
        raise ConfError(f"matching: params must be MatchParams, got {type(params).__name__}")
    q = check_positions(queries, len(reference), "matching: queries")
    if ground_axes is None:
        ground_axes = reference.meta.ground_axes
        for target in targets:
            _check_same_plane(reference, target)
    beta_star = _beta_star(reference, q, params, ground_axes)
    out = []
    for n, target in enumerate(targets):
        def report(f: float, msg: str, n: int = n) -> None:
            if progress is not None:
                progress((n + f) / len(targets), msg)

        out.append(_match_one(reference, q, beta_star, target, params, ground_axes, report))
    return out


def _check_same_plane(reference: Trajectory, target: Trajectory) -> None:
    """ConfError when ``target`` is matched on positions (neither has GPS) in another ground plane
    (GPS on one side only is refused by :func:`_uses_gps`, with its own message)."""
    if reference.has_gps or target.has_gps or reference.meta.ground_axes == target.meta.ground_axes:
        return
    planes = ["-".join("xyz"[a] for a in t.meta.ground_axes) for t in (reference, target)]
    raise ConfError(f"matching: {_name(reference, target)} has ground plane {planes[0]} (up {reference.meta.up_axis}) "
                    f"but {_name(target, reference)} has {planes[1]} (up {target.meta.up_axis}): "
                    "positions in different frames cannot be matched")


def _match_one(reference: Trajectory, q: np.ndarray, beta_star: np.ndarray, target: Trajectory,
               params: MatchParams, ground_axes: tuple[int, int], progress: Progress) -> Matches:
    gps = _uses_gps(reference, target)
    nan = np.full(len(q), math.nan)
    result = dict(queries=q, matches=np.full(len(q), -1, np.int64), delta_m=nan, delta_deg=nan.copy(),
                  beta_star=beta_star, loss=nan.copy())
    rows = np.flatnonzero(_usable(reference, gps, ground_axes)[q])
    if len(rows) == 0:
        return Matches(**result)
    t_poses = np.flatnonzero(_usable(target, gps, ground_axes))
    if len(t_poses) == 0:
        raise ConfError(f"matching: {_name(target, reference)} has no valid poses to match against")
    headings = reference.headings_deg is not None and target.headings_deg is not None
    query = _side(reference, q[rows], rows, gps, ground_axes, headings)
    tgt = _side(target, t_poses, t_poses, gps, ground_axes, headings)
    idx, query_xy = _index(query, tgt, gps, _search_radius(params))
    found, near = _match_side(query, idx, query_xy, gps, beta_star, params, progress,
                              f"matching {_name(target, reference)}")
    if not found and not near and not _ever_near(query, tgt, gps, params.radius_m):
        raise ConfError(f"matching: {_name(reference, target)} and {_name(target, reference)} are never "
                        f"within {params.radius_m:g} m of each other")
    if found:
        best = _Best(*(np.concatenate([getattr(b, f.name) for b in found]) for f in fields(_Best)))
        win = _one_to_one(best)
        at = query.rows[best.rows[win]]
        for name, values in (("matches", best.target), ("delta_m", best.delta_m),
                             ("delta_deg", best.delta_deg), ("loss", best.loss)):
            result[name][at] = values[win]
    return Matches(**result)
