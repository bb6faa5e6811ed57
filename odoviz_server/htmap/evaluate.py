"""HTMap's evaluation protocol (docs/htmap_reference.md §4.2, after ``matlab/PR.m``, ``PR_curve.m``) and
the location statistics of a run (docs/htmap_reference.md §4.3, docs/methods.md §8).

Per image i with a detection, c = its **first** loop (HTMap never writes more than one): a TP if the
GT row i holds some j in the window [c − m, c + m + 1] (asymmetric, as HTMap's code has it; clipped to
[0, N − 1]), else a FP (a wrong loop is not also counted as a FN). Without a detection: TN if the GT
row is empty, else FN. P = TP / (TP + FP), R = TP / (TP + FN), NaN when the denominator is 0 (``None``
in the JSON-ready dicts). m (``margin``) defaults to 10, HTMap's ``gt_neigh``; the thesis uses 50 on St Lucia.

Continuity = share of locations holding fewer than ``t_ci`` images; **lower is better** (fewer
fragments). The thesis's t_ci is not recorded (docs/methods.md §8 defines continuity only), so the default
:data:`DEFAULT_T_CI` = 5 is this project's choice (a location of fewer than 5 images is a sliver of
road at any of the sampling distances docs/methods.md §2 lists); pass the thesis value when known.

FPLC and distinctiveness (docs/htmap_reference.md §4.3, **to confirm against the thesis**): for query i,
a false-positive location candidate is an LLC candidate location (s_l > t_llc, from the mapper's
trace) none of whose members (images m < i with ``img2loc[m] == l``) lies within ``margin`` of a GT
match j of i (|m − j| ≤ margin). The active location, which the mapper always searches, is left out
by default (``include_active=True`` keeps it). FPLC is reported as the total and the mean per query
over the queries whose filter was not empty; distinctiveness = 1 / mean FPLC (higher is better).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.htmap.loops import Loops

DEFAULT_MARGIN = 10
DEFAULT_T_CI = 5
DEFAULT_BINS = 20


@dataclass(frozen=True)
class PRCounts:
    """TP, FP, TN, FN counts of one run under HTMap's protocol, and the margin m used."""

    tp: int
    fp: int
    tn: int
    fn: int
    margin: int

    @property
    def precision(self) -> float:
        """TP / (TP + FP); NaN without detections."""
        return self.tp / (self.tp + self.fp) if self.tp + self.fp else math.nan

    @property
    def recall(self) -> float:
        """TP / (TP + FN); NaN when there is nothing to find."""
        return self.tp / (self.tp + self.fn) if self.tp + self.fn else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: counts, margin, and precision/recall with NaN as None."""
        return {"tp": self.tp, "fp": self.fp, "tn": self.tn, "fn": self.fn, "margin": self.margin,
                "precision": _json_float(self.precision), "recall": _json_float(self.recall)}


def _json_float(x: float) -> float | None:
    return None if math.isnan(x) else x


def _check_margin(margin: int) -> int:
    if isinstance(margin, bool) or not isinstance(margin, int | np.integer) or margin < 0:
        raise ConfError(f"margin must be an integer >= 0, got {margin!r}")
    return int(margin)


def pr_counts(loops: Loops, gt: Loops, margin: int = DEFAULT_MARGIN) -> PRCounts:
    """Count TP/FP/TN/FN of ``loops`` against ``gt`` (both over the same N images); O(N log M).

    Raises:
        ConfError: a negative margin, or N differing between the detections and the ground truth.
    """
    m = _check_margin(margin)
    n = loops.n_images
    if gt.n_images != n:
        raise ConfError(f"the detections cover {n} images but the ground truth {gt.n_images}")
    c = loops.first()
    detected = c >= 0
    gt_any = np.diff(gt.indptr) > 0
    # GT rows are sorted, so every pair (i, j) is one sortable key i·N + j; the window holds a GT match
    # iff the keys between i·N + lo and i·N + hi are not empty.
    keys = gt.query * n + gt.indices
    if np.any(keys[1:] < keys[:-1]):  # a GT built by hand may hold unsorted rows
        keys = np.sort(keys)
    i = np.flatnonzero(detected).astype(np.int64)
    lo = np.maximum(c[i] - m, 0)
    hi = np.minimum(c[i] + m + 1, n - 1)
    hits = np.searchsorted(keys, i * n + hi, side="right") - np.searchsorted(keys, i * n + lo, side="left")
    tp = int(np.count_nonzero(hits > 0))
    missed = ~detected
    return PRCounts(tp=tp, fp=len(i) - tp, tn=int(np.count_nonzero(missed & ~gt_any)),
                    fn=int(np.count_nonzero(missed & gt_any)), margin=m)


def evaluate_loops(loops: Loops, gt: Loops, margin: int = DEFAULT_MARGIN) -> dict[str, Any]:
    """:func:`pr_counts` as a JSON-ready dict (precision/recall None where undefined)."""
    return pr_counts(loops, gt, margin).to_dict()


def recall_at_100_precision(runs: Mapping[Any, Loops], gt: Loops, margin: int = DEFAULT_MARGIN) -> dict[str, Any]:
    """Recall at 100 % precision over a sweep (e.g. one run per t_inliers).

    Returns:
        ``recall_at_100_precision``: the highest recall among runs with P = 1 (0.0 if none reaches it),
        ``run``: the key of that run (None if none), ``best``: the run ``PR_curve.m`` keeps (highest P,
        then highest R; NaN counts as lowest), and ``runs``: every run's :meth:`PRCounts.to_dict` with its key.
    """
    if not runs:
        raise ConfError("recall at 100 % precision needs at least one run")
    results = [(key, pr_counts(loops, gt, margin)) for key, loops in runs.items()]
    perfect = [(r.recall, k) for k, r in results if r.precision == 1.0]
    best_r, best_k = max(perfect, key=lambda t: t[0]) if perfect else (0.0, None)
    ranked = max(results, key=lambda kr: (_rank(kr[1].precision), _rank(kr[1].recall)))
    return {"recall_at_100_precision": best_r, "run": best_k, "margin": _check_margin(margin),
            "best": {"run": ranked[0], **ranked[1].to_dict()},
            "runs": [{"run": k, **r.to_dict()} for k, r in results]}


def _rank(x: float) -> float:
    return -1.0 if math.isnan(x) else x


def location_sizes(img2loc: np.ndarray) -> np.ndarray:
    """(L,) int64 images per location, for the location ids that occur, in id order."""
    counts = np.bincount(check_img2loc(img2loc))
    return counts[counts > 0]


def check_img2loc(img2loc: np.ndarray) -> np.ndarray:
    """``img2loc`` as (N,) int64; ConfError unless it is 1-D with integer ids >= 0."""
    a = np.asarray(img2loc)
    if a.ndim != 1 or a.dtype.kind not in "iu" or (a.size and a.min() < 0):
        raise ConfError(f"img2loc must be a 1-D array of location ids >= 0, got {a.dtype} {a.shape}")
    return a.astype(np.int64)


def continuity(img2loc: np.ndarray, t_ci: int = DEFAULT_T_CI) -> float:
    """Share of locations with fewer than ``t_ci`` images (lower is better); NaN without locations."""
    if isinstance(t_ci, bool) or not isinstance(t_ci, int | np.integer) or t_ci < 1:
        raise ConfError(f"t_ci must be an integer >= 1, got {t_ci!r}")
    sizes = location_sizes(img2loc)
    return float(np.count_nonzero(sizes < t_ci) / len(sizes)) if len(sizes) else math.nan


def size_histogram(sizes: np.ndarray, bins: int = DEFAULT_BINS) -> dict[str, list[int]]:
    """Histogram of images per location for a chart, on integer bin edges.

    Returns:
        ``edges`` (B + 1 ints, starting at 1) and ``counts`` (B ints): bin k counts the locations with
        ``edges[k] <= size < edges[k + 1]``; every bin has the same integer width, at most ``bins`` bins.
    """
    if isinstance(bins, bool) or not isinstance(bins, int) or bins < 1:
        raise ConfError(f"bins must be an integer >= 1, got {bins!r}")
    sizes = np.asarray(sizes, np.int64)
    top = int(sizes.max()) if sizes.size else 1
    width = max(1, -(-top // bins))  # ceil(top / bins)
    edges = np.arange(1, top + width + 1, width)
    counts = np.bincount((sizes - 1) // width, minlength=len(edges) - 1)[:len(edges) - 1]
    return {"edges": edges.tolist(), "counts": counts.tolist()}


def location_stats(img2loc: np.ndarray, loops: Loops, t_ci: int = DEFAULT_T_CI,
                   bins: int = DEFAULT_BINS) -> dict[str, Any]:
    """JSON-ready statistics of a run.

    Returns:
        ``n_images``; ``n_locations`` (distinct ids; OdoViz showed ``max_location_id`` instead, one
        less); ``location_ids`` (those that occur, ascending) and ``images_per_location`` (aligned); ``histogram``
        (:func:`size_histogram`); ``continuity`` with its ``t_ci`` (lower is better, None without
        locations); ``loop_count`` (pairs) and ``images_with_loops``.
    """
    per_id = np.bincount(check_img2loc(img2loc))
    ids = np.flatnonzero(per_id)
    sizes = per_id[ids]
    cont = continuity(img2loc, t_ci)
    if loops.n_images != len(img2loc):
        raise ConfError(f"img2loc has {len(img2loc)} images but the loops cover {loops.n_images}")
    return {"n_images": len(img2loc), "n_locations": len(sizes),
            "max_location_id": int(np.max(img2loc)) if len(img2loc) else None,
            "location_ids": ids.tolist(), "images_per_location": sizes.tolist(), "histogram": size_histogram(sizes, bins),
            "continuity": _json_float(cont), "t_ci": int(t_ci), "continuity_lower_is_better": True,
            "loop_count": loops.count, "images_with_loops": int(np.count_nonzero(np.diff(loops.indptr)))}


@dataclass(frozen=True)
class FPLC:
    """False-positive location candidates of a run (see the module docstring).

    Attributes:
        per_query: (N,) int64 false-positive candidates of each image (0 where the filter was empty).
        queries: (N,) bool, the images counted (non-empty filter).
        margin: the margin used; include_active: whether the active location could count.
    """

    per_query: np.ndarray
    queries: np.ndarray
    margin: int
    include_active: bool

    @property
    def total(self) -> int:
        return int(self.per_query.sum())

    @property
    def n_queries(self) -> int:
        return int(np.count_nonzero(self.queries))

    @property
    def mean(self) -> float:
        """Mean FPLC per counted query; NaN without queries."""
        return self.total / self.n_queries if self.n_queries else math.nan

    @property
    def distinctiveness(self) -> float:
        """1 / mean FPLC (inf when no query had a false candidate, NaN without queries)."""
        m = self.mean
        return math.nan if math.isnan(m) else (math.inf if m == 0 else 1.0 / m)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: total, queries, mean, distinctiveness (None where NaN or inf), margin, the flag."""
        d = self.distinctiveness
        return {"fplc_total": self.total, "fplc_queries": self.n_queries, "fplc_mean": _json_float(self.mean),
                "distinctiveness": None if math.isinf(d) else _json_float(d),
                "distinctiveness_infinite": math.isinf(d), "margin": self.margin,
                "include_active": self.include_active, "definition": "to confirm against the thesis"}


def fplc(traces: Sequence[Mapping[str, Any]], img2loc: np.ndarray, gt: Loops, margin: int = DEFAULT_MARGIN,
         include_active: bool = False) -> FPLC:
    """False-positive location candidates per query (docs/htmap_reference.md §4.3), from the mapper's trace.

    Args:
        traces: one dict per image in image order with the trace keys ``filter_size``, ``active``,
            ``llc_ids`` and ``llc_sim`` (``MappingResult.traces`` or ``trace.read_trace``).
        img2loc: (N,) location id per image of the same run.
        gt: the ground truth over the same N images.
        margin: a member m matches a GT j of the query when |m − j| <= margin.
        include_active: also count the always-searched active location (left out by default).

    Raises:
        ConfError: N differing between the traces, img2loc and the ground truth; a bad margin.
    """
    m = _check_margin(margin)
    loc = check_img2loc(img2loc)
    n = len(loc)
    if len(traces) != n or gt.n_images != n:
        raise ConfError(f"FPLC needs one trace per image: {len(traces)} traces, {n} img2loc entries, "
                        f"ground truth over {gt.n_images} images")
    per_query = np.zeros(n, np.int64)
    queries = np.zeros(n, bool)
    for i, t in enumerate(traces):
        if not t["filter_size"]:
            continue
        queries[i] = True
        cands = {int(c) for c in t["llc_ids"]}
        if not include_active:
            cands.discard(int(t["active"]))
        if cands:
            per_query[i] = len(cands - _matched_locations(loc, gt.row(i), i, m))
    return FPLC(per_query, queries, m, bool(include_active))


def _matched_locations(loc: np.ndarray, gt_row: np.ndarray, i: int, m: int) -> set[int]:
    """Locations holding an image m' < i within ``m`` of some GT match in ``gt_row``."""
    if len(gt_row) == 0:
        return set()
    # the union of the windows [j − m, j + m] ∩ [0, i) as a mask over their span only (O(span), not O(i))
    lo = np.clip(np.asarray(gt_row, np.int64) - m, 0, i)
    hi = np.clip(np.asarray(gt_row, np.int64) + m + 1, 0, i)
    a, b = int(lo.min()), int(hi.max())
    if a >= b:
        return set()
    cover = np.zeros(b - a + 1, np.int64)
    np.add.at(cover, lo - a, 1)
    np.add.at(cover, hi - a, -1)
    inside = np.cumsum(cover[:-1]) > 0
    return set(np.unique(loc[a:b][inside]).tolist())
