"""Retrieval metrics (docs/methods.md §6, Eqs. 3.7–3.11), pure numpy.

* recall@k = mean over queries of min(|top_k ∩ TP|, 1) (Eq. 3.7); precision@k = mean over queries of
  |top_k ∩ TP| / k (Eq. 3.8), from a boolean (Q, K) "ranked item r is a true positive" matrix.
* ROC AUC and average precision over pair distances (score = −distance): the same step-wise
  definitions as scikit-learn's ``roc_auc_score`` (trapezoids between distinct thresholds, so tied
  scores count one half) and ``average_precision_score`` (Σ (Rₙ − Rₙ₋₁)·Pₙ over distinct thresholds,
  no interpolation).
* NMI of k-means clusters against labels: our own k-means (greedy k-means++ seeding from a seeded numpy
  Generator, Lloyd iterations, several restarts, the lowest inertia wins) and NMI with the arithmetic
  mean of the two entropies as normaliser (scikit-learn's default). The original format has only
  distances, so they are embedded by classical MDS first (exact for Euclidean distances, which
  these are: see docs/retrieval.md).
"""

from __future__ import annotations

import math

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.review.readers import Epoch, ranked

#: Standard VPR true-positive radius, metres.
DEFAULT_THRESHOLD_M = 25.0


# -- recall@k / precision@k (Eqs. 3.7, 3.8) -------------------------------------------------------
def recall_precision_at_k(is_tp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Recall@k and precision@k for k = 1…K.

    Args:
        is_tp: (Q, K) bool, ``is_tp[q, r]``: the item ranked r + 1 for query q is a true positive.

    Returns:
        (K,) float64 recall@k and (K,) float64 precision@k; NaN for every k if Q = 0.
    """
    is_tp = np.asarray(is_tp, bool)
    if is_tp.ndim != 2:
        raise ConfError(f"is_tp must be (Q, K), got shape {is_tp.shape}")
    hits = np.cumsum(is_tp, axis=1, dtype=np.int64)  # |top_k ∩ TP| for every k
    k = np.arange(1, is_tp.shape[1] + 1)
    if len(is_tp) == 0:
        return np.full(len(k), np.nan), np.full(len(k), np.nan)
    return (hits > 0).mean(axis=0), (hits / k).mean(axis=0)


def tp_from_labels(anchor_labels: np.ndarray, ranked_labels: np.ndarray) -> np.ndarray:
    """(Q, K) bool: ranked item shares its anchor's location label. Args: (Q,) and (Q, K) ints."""
    return np.asarray(ranked_labels) == np.asarray(anchor_labels)[:, None]


def tp_from_positions(query_xyz_m: np.ndarray, database_xyz_m: np.ndarray, indices: np.ndarray,
                      threshold_m: float = DEFAULT_THRESHOLD_M) -> np.ndarray:
    """(Q, K) bool: the ranked database item lies within ``threshold_m`` metres of its query.

    Args:
        query_xyz_m: (Q, P) and database_xyz_m: (N, P) positions in metres, one metric frame (P = 2, 3).
        indices: (Q, K) int database indices (e.g. :func:`odoviz_server.review.topk.top_k`'s).
        threshold_m: true-positive radius in metres, ≥ 0 (25 m is standard).
    """
    q, d = np.asarray(query_xyz_m, np.float64), np.asarray(database_xyz_m, np.float64)
    if q.ndim != 2 or d.ndim != 2 or q.shape[1] != d.shape[1]:
        raise ConfError(f"positions must be (Q, P) and (N, P), got {q.shape} and {d.shape}")
    if not (threshold_m >= 0 and math.isfinite(threshold_m)):
        raise ConfError(f"threshold_m must be a finite number >= 0, not {threshold_m}")
    idx = np.asarray(indices)
    if idx.shape[:1] != q.shape[:1] or idx.ndim != 2:
        raise ConfError(f"indices must be ({len(q)}, K), got {idx.shape}")
    if idx.size and (idx.min() < 0 or idx.max() >= len(d)):
        raise ConfError(f"indices must lie in [0, {len(d)})")
    gap = d[idx] - q[:, None, :]
    return np.einsum("qkp,qkp->qk", gap, gap) <= threshold_m**2


# -- ROC AUC and average precision ----------------------------------------------------------------
def _curve(scores: np.ndarray, positives: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative true and false positives at each distinct score threshold, highest score first."""
    s = np.asarray(scores, np.float64)
    y = np.asarray(positives, bool)
    if s.shape != y.shape or s.ndim != 1:
        raise ConfError(f"scores and positives must be equal 1-D arrays, got {s.shape} and {y.shape}")
    if not np.isfinite(s).all():
        raise ConfError("scores must be finite")
    order = np.argsort(-s, kind="stable")
    s, y = s[order], y[order]
    last = np.r_[np.flatnonzero(np.diff(s)), len(s) - 1]  # last index of each run of equal scores
    tps = np.cumsum(y)[last]
    return tps, (last + 1) - tps


def roc_auc(scores: np.ndarray, positives: np.ndarray) -> float:
    """Area under the ROC curve (higher score = more likely positive); NaN without both classes."""
    tps, fps = _curve(scores, positives)
    if len(tps) == 0 or tps[-1] == 0 or fps[-1] == 0:
        return math.nan
    tpr = np.r_[0, tps] / tps[-1]
    fpr = np.r_[0, fps] / fps[-1]
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))


def average_precision(scores: np.ndarray, positives: np.ndarray) -> float:
    """Σ (Rₙ − Rₙ₋₁)·Pₙ over distinct thresholds, highest first; NaN without positives."""
    tps, fps = _curve(scores, positives)
    if len(tps) == 0 or tps[-1] == 0:
        return math.nan
    precision = tps / (tps + fps)
    recall = np.r_[0, tps] / tps[-1]
    return float(np.sum(np.diff(recall) * precision))


def pair_scores(distances: np.ndarray, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Scores (−distance) and positives (same label) of every pair i < j.

    Args:
        distances: (B, B) float pairwise distances; labels: (B,) int location labels.

    Returns:
        (B(B−1)/2,) float64 scores and (B(B−1)/2,) bool positives.
    """
    i, j = np.triu_indices(len(labels), k=1)
    lab = np.asarray(labels)
    return -np.asarray(distances, np.float64)[i, j], lab[i] == lab[j]


# -- k-means, NMI, classical MDS ------------------------------------------------------------------
def _sq_dist(x: np.ndarray, c: np.ndarray, xx: np.ndarray) -> np.ndarray:
    """(N, K) squared distances of points to centres (clamped at 0 against rounding)."""
    return np.maximum(xx[:, None] - 2 * x @ c.T + np.einsum("ij,ij->i", c, c)[None, :], 0)


def _kmeans_pp(x: np.ndarray, k: int, xx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding: each new centre is the best (lowest potential) of 2 + ⌊ln k⌋
    candidates drawn with probability ∝ squared distance to the nearest centre chosen so far."""
    trials = 2 + int(math.log(k))
    centres = [x[rng.integers(len(x))]]
    d2 = _sq_dist(x, centres[0][None, :], xx)[:, 0]
    for _ in range(1, k):
        total = d2.sum()
        if total <= 0:  # every point coincides with a centre: any choice is as good
            pick = rng.integers(len(x), size=trials)
        else:
            pick = rng.choice(len(x), size=trials, p=d2 / total)
        cand = np.minimum(d2[None, :], _sq_dist(x, x[pick], xx).T)  # (trials, N) potentials
        best = int(cand.sum(axis=1).argmin())
        centres.append(x[pick[best]])
        d2 = cand[best]
    return np.array(centres)


def _lloyd(x: np.ndarray, centres: np.ndarray, xx: np.ndarray, max_iter: int,
           tol: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Lloyd iterations until assignments stop changing (or centres move ≤ tol); returns the result."""
    assign = np.full(len(x), -1)
    for _ in range(max_iter):
        d2 = _sq_dist(x, centres, xx)
        new = d2.argmin(axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
        moved = centres.copy()
        for c in range(len(centres)):
            members = assign == c
            # an empty cluster takes the point farthest from its centre, so k clusters survive
            moved[c] = x[members].mean(axis=0) if members.any() else x[d2.min(axis=1).argmax()]
        shift = float(((moved - centres) ** 2).sum())
        centres = moved
        if shift <= tol:
            break
    d2 = _sq_dist(x, centres, xx)
    assign = d2.argmin(axis=1)
    return assign, centres, float(d2[np.arange(len(x)), assign].sum())


def kmeans(x: np.ndarray, k: int, *, seed: int = 0, restarts: int = 10, max_iter: int = 300,
           tol: float = 1e-10) -> tuple[np.ndarray, np.ndarray, float]:
    """Deterministic k-means of points ``x``.

    Args:
        x: (N, D) float points; k: clusters, 1 ≤ k ≤ N; seed: seeds the numpy Generator;
        restarts: independent k-means++ starts (the lowest inertia wins, ties: the first).

    Returns:
        (N,) int64 cluster of each point, (k, D) float64 centres, inertia (sum of squared distances).
    """
    x = np.asarray(x, np.float64)
    if x.ndim != 2 or not np.isfinite(x).all():
        raise ConfError(f"k-means needs finite (N, D) points, got shape {x.shape}")
    if not 1 <= k <= len(x) or restarts < 1:
        raise ConfError(f"k-means needs 1 <= k <= N ({len(x)}) and restarts >= 1, got k={k}, restarts={restarts}")
    rng = np.random.default_rng(seed)
    xx = np.einsum("ij,ij->i", x, x)
    best = _lloyd(x, _kmeans_pp(x, k, xx, rng), xx, max_iter, tol)
    for _ in range(restarts - 1):
        run = _lloyd(x, _kmeans_pp(x, k, xx, rng), xx, max_iter, tol)
        if run[2] < best[2]:
            best = run
    return best[0].astype(np.int64), best[1], best[2]


def _entropy(counts: np.ndarray) -> float:
    p = counts[counts > 0] / counts.sum()
    return float(-(p * np.log(p)).sum())


def nmi(labels_true: np.ndarray, labels_pred: np.ndarray) -> float:
    """Normalised mutual information, MI / ((H(true) + H(pred)) / 2), natural logs.

    Both labellings with one class (or none): 1.0 (a perfect match); MI ≈ 0 otherwise: 0.0.
    """
    a, b = np.asarray(labels_true).ravel(), np.asarray(labels_pred).ravel()
    if a.shape != b.shape:
        raise ConfError(f"label arrays differ in length: {a.shape} vs {b.shape}")
    ua, ia = np.unique(a, return_inverse=True)
    ub, ib = np.unique(b, return_inverse=True)
    if len(ua) == len(ub) and len(ua) <= 1:
        return 1.0
    table = np.zeros((len(ua), len(ub)))
    np.add.at(table, (ia, ib), 1)
    n = table.sum()
    nz = table > 0
    outer = table.sum(axis=1)[:, None] * table.sum(axis=0)[None, :]
    mi = float((table[nz] / n * (np.log(table[nz] * n) - np.log(outer[nz]))).sum())
    if abs(mi) < 1e-15:
        return 0.0
    return mi / ((_entropy(table.sum(axis=1)) + _entropy(table.sum(axis=0))) / 2)


def classical_mds(distances: np.ndarray, rel_tol: float = 1e-9) -> np.ndarray:
    """Points whose Euclidean distances reproduce ``distances`` (exactly when they are Euclidean).

    B = −½ J D² J (J the centring matrix); coordinates are the eigenvectors of B scaled by √λ for
    every eigenvalue λ > rel_tol·λ_max (negative ones, non-Euclidean parts, are dropped).

    Args:
        distances: (B, B) symmetric float distances.

    Returns:
        (B, r) float64 coordinates, r ≥ 1.
    """
    d = np.asarray(distances, np.float64)
    d = (d + d.T) / 2  # symmetrise rounding asymmetry
    sq = d * d
    gram = -0.5 * (sq - sq.mean(axis=0)[None, :] - sq.mean(axis=1)[:, None] + sq.mean())
    w, v = np.linalg.eigh(gram)
    keep = w > rel_tol * max(float(w.max()), 0.0)
    if not keep.any():
        return np.zeros((len(d), 1))
    return v[:, keep] * np.sqrt(w[keep])


# -- per epoch ------------------------------------------------------------------------------------
def _json_float(v: float) -> float | None:
    return None if math.isnan(v) else float(v)


def epoch_metrics(epoch: Epoch, k_max: int = 25, *, seed: int = 0, keep_twins: bool = True) -> dict[str, object]:
    """All metrics of one epoch, as a JSON-ready dict (NaN → None).

    Every batch slot is an anchor; its ranking excludes itself (:func:`odoviz_server.review.readers.ranked`);
    a true positive shares its location label. ROC AUC and AP run over all slot pairs i < j; NMI
    clusters the classical-MDS embedding of the distances into as many clusters as the batch has labels.

    Args:
        epoch: a loaded epoch. k_max: K, the largest k (clamped to the shortest ranking, B − 1 with
            twins). seed: k-means seed. keep_twins: False drops, from rankings and from the pairs,
            other slots showing the anchor's image (:func:`odoviz_server.review.readers.ranked`).

    Returns:
        ``{"epoch", "batch_size", "num_locations", "k", "recall_at_k", "precision_at_k", "roc_auc",
        "average_precision", "nmi"}``; ``k`` lists 1…K.
    """
    if isinstance(k_max, bool) or not isinstance(k_max, int) or k_max < 1:
        raise ConfError(f"k_max must be an integer >= 1, not {k_max!r}")
    pairs, _ = ranked(epoch, keep_twins)
    k = min(k_max, int((pairs[:, :, 0] >= 0).sum(axis=1).min()))
    labels = epoch.labels[:, 0]
    recall, precision = recall_precision_at_k(tp_from_labels(labels, pairs[:, :k, 0]))
    scores, positives = pair_scores(epoch.distances, labels)
    if not keep_twins:
        i, j = np.triu_indices(epoch.size, k=1)
        distinct = (epoch.labels[i] != epoch.labels[j]).any(axis=1)
        scores, positives = scores[distinct], positives[distinct]
    n_loc = len(np.unique(labels))
    clusters, _, _ = kmeans(classical_mds(epoch.distances), n_loc, seed=seed)
    return {
        "epoch": epoch.epoch, "batch_size": epoch.size, "num_locations": n_loc,
        "k": list(range(1, k + 1)),
        "recall_at_k": [_json_float(v) for v in recall],
        "precision_at_k": [_json_float(v) for v in precision],
        "roc_auc": _json_float(roc_auc(scores, positives)),
        "average_precision": _json_float(average_precision(scores, positives)),
        "nmi": _json_float(nmi(labels, clusters)),
    }


def descriptor_metrics(indices: np.ndarray, distances: np.ndarray, query_xyz_m: np.ndarray,
                       database_xyz_m: np.ndarray, threshold_m: float = DEFAULT_THRESHOLD_M) -> dict[str, object]:
    """Metrics of a computed top-k (input form (b)), as a JSON-ready dict (NaN → None).

    A retrieved item is a true positive if it lies within ``threshold_m`` metres of its query.
    ROC AUC and AP run over the retrieved (query, item) pairs (the full Q × N pair set is too large
    to score); queries with no database image within the threshold count as misses.

    Args:
        indices: (Q, K) int and distances: (Q, K) float, from :func:`odoviz_server.review.topk.top_k`.
        query_xyz_m: (Q, P), database_xyz_m: (N, P) positions in metres.

    Returns:
        ``{"num_queries", "threshold_m", "k", "recall_at_k", "precision_at_k", "roc_auc",
        "average_precision"}``.
    """
    is_tp = tp_from_positions(query_xyz_m, database_xyz_m, indices, threshold_m)
    dist = np.asarray(distances, np.float64)
    if dist.shape != is_tp.shape:
        raise ConfError(f"distances must have the shape of indices {is_tp.shape}, got {dist.shape}")
    recall, precision = recall_precision_at_k(is_tp)
    return {
        "num_queries": len(is_tp), "threshold_m": float(threshold_m),
        "k": list(range(1, is_tp.shape[1] + 1)),
        "recall_at_k": [_json_float(v) for v in recall],
        "precision_at_k": [_json_float(v) for v in precision],
        "roc_auc": _json_float(roc_auc(-dist.ravel(), is_tp.ravel())),
        "average_precision": _json_float(average_precision(-dist.ravel(), is_tp.ravel())),
    }
