"""Exact top-k retrieval of Q query descriptors against N database descriptors, in bounded memory.

Two passes per chunk of queries, so the result is *exactly* the brute-force ranking yet the bulk
of the work is float32 matrix products:

1. **Approximate pass** (float32, BLAS): for each database chunk the score
   ``s = ||d||² − 2 q·d`` (the squared Euclidean distance less the per-query constant ``||q||²``)
   is computed with one matrix product, and the ``k' = k + extra`` lowest scores per query are kept
   with ``np.argpartition``, merged with the running best of earlier chunks.
2. **Exact re-rank** (float64): the ``k'`` candidates' distances are recomputed as
   ``Σ (q − d)²`` in float64 and sorted by (distance, database index), so ties go to the lower index.

Why it is exact: the float32 score differs from the true one by at most ``err_q`` (a rigorous
bound from the dot product's rounding error, ``γ_D·||q||·||d||``, and the casts; doubled for safety).
A query is *certified* when the worst kept approximate distance, less ``err_q``, still exceeds the
k-th exact distance: every item not kept is then strictly farther than the k-th result. Queries that
are not certified (near-ties at the k'-th rank, e.g. duplicated descriptors) are recomputed exactly
against the whole database in float64, in chunks. Both paths use the same float64 formula.

Cosine distance (``1 − cos``) is the squared Euclidean distance of the L2-normalised descriptors
halved, so it runs through the same machinery on normalised copies.

Memory: ``max_bytes`` bounds what this module allocates beyond the caller's arrays (float32 copies
of inputs that are not float32 already, norms, the running candidates, one score block with its
argpartition indices, and the re-rank buffers); chunk sizes are derived from it. See docs/retrieval.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.model.parser_base import Progress, no_progress

Metric = Literal["euclidean", "cosine"]

#: Default working-memory budget (bytes): 256 MiB.
DEFAULT_MAX_BYTES = 256 << 20
#: Largest database chunk (rows) per score block: larger blocks gain nothing once BLAS is saturated.
DB_CHUNK_MAX = 16_384
#: Unit roundoff of float32 (round to nearest).
_U32 = 2.0**-24
#: Safety factor on the rounding-error bound: a larger bound only sends more queries to the fallback.
_SAFETY = 2.0


@dataclass(frozen=True)
class TopK:
    """Result of :func:`top_k`.

    Attributes:
        indices: (Q, k) int64 database indices, nearest first; ties go to the lower index.
        distances: (Q, k) float32 distances, ascending per row: Euclidean (descriptor units) or
            cosine distance ``1 − cos`` in [0, 2].
        fallback_queries: how many queries needed the exact float64 fallback (diagnostics).
    """

    indices: np.ndarray
    distances: np.ndarray
    fallback_queries: int = 0


def top_k(queries: np.ndarray, database: np.ndarray, k: int, *, metric: Metric = "euclidean",
          exclude_self: bool = False, max_bytes: int = DEFAULT_MAX_BYTES,
          progress: Progress = no_progress) -> TopK:
    """The exact ``k`` nearest database descriptors of every query.

    Args:
        queries: (Q, D) float array (float16/32/64), finite.
        database: (N, D) float array, finite.
        k: neighbours wanted, ≥ 1; more than the database holds gives all of it (k is clamped).
        metric: ``"euclidean"`` or ``"cosine"`` (descriptors must then be non-zero).
        exclude_self: queries and database are the same set (Q == N, query i is database row i):
            row i never returns index i.
        max_bytes: working-memory budget in bytes (see the module docstring).
        progress: called with (fraction done, message) after each chunk of queries.

    Returns:
        :class:`TopK` with (Q, min(k, N − exclude_self)) indices and distances.

    Raises:
        ConfError: wrong shapes or dtypes, non-finite values, k < 1, zero vectors for cosine, or a
            budget too small for the inputs.
    """
    q64, d64 = _check_inputs(queries, database, k, metric, exclude_self)
    n_eff = len(d64) - int(exclude_self)
    k = min(k, n_eff)
    if len(q64) == 0 or k <= 0:
        return TopK(np.zeros((len(q64), max(k, 0)), np.int64), np.zeros((len(q64), max(k, 0)), np.float32))
    if metric == "cosine":
        q64, d64 = _normalised(q64), _normalised(d64)
    plan = _plan(len(q64), len(d64), q64.shape[1], k, max_bytes, q64, d64, metric == "cosine")
    q32, d32 = np.ascontiguousarray(q64, np.float32), np.ascontiguousarray(d64, np.float32)
    dn = np.einsum("ij,ij->i", d32, d32, dtype=np.float64).astype(np.float32)
    err = _error_bound(q64, d64)
    out_idx = np.empty((len(q64), k), np.int64)
    out_sq = np.empty((len(q64), k), np.float64)
    fallback = 0
    for start in range(0, len(q64), plan.q_chunk):
        rows = slice(start, min(start + plan.q_chunk, len(q64)))
        cand, approx = _candidates(q32[rows], d32, dn, plan, rows.start if exclude_self else None)
        idx, sq, ok = _rerank(q64[rows], d64, cand, approx, err[rows], k, plan)
        if not ok.all():
            bad = np.flatnonzero(~ok)
            fallback += len(bad)
            idx[bad], sq[bad] = _exact_rows(q64[rows][bad], d64, k, plan,
                                            bad + rows.start if exclude_self else None)
        out_idx[rows], out_sq[rows] = idx, sq
        progress(rows.stop / len(q64), f"top-{k}: {rows.stop}/{len(q64)} queries")
    dist = out_sq / 2 if metric == "cosine" else np.sqrt(out_sq)
    return TopK(out_idx, dist.astype(np.float32), fallback)


# -- inputs and planning --------------------------------------------------------------------------
def _check_inputs(queries: np.ndarray, database: np.ndarray, k: int, metric: str,
                  exclude_self: bool) -> tuple[np.ndarray, np.ndarray]:
    """Validated (Q, D) and (N, D) arrays in their own float dtype (float16 widened to float32)."""
    if metric not in ("euclidean", "cosine"):
        raise ConfError(f"metric must be 'euclidean' or 'cosine', not {metric!r}")
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ConfError(f"k must be an integer >= 1, not {k!r}")
    arrays = []
    for name, a in (("queries", queries), ("database", database)):
        a = np.asarray(a)
        if a.ndim != 2 or not np.issubdtype(a.dtype, np.floating):
            raise ConfError(f"{name} must be a 2-D float array (N, D), got {a.dtype} with shape {a.shape}")
        if a.dtype == np.float16:
            a = a.astype(np.float32)
        if not np.isfinite(a).all():
            raise ConfError(f"{name} contains NaN or infinite values")
        arrays.append(a)
    q, d = arrays
    if q.shape[1] != d.shape[1]:
        raise ConfError(f"queries have {q.shape[1]} dimensions but the database has {d.shape[1]}")
    if exclude_self and q.shape != d.shape:
        raise ConfError(f"exclude_self needs queries and database to be the same set, "
                        f"got shapes {q.shape} and {d.shape}")
    return q, d


def _normalised(a: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm in float64; zero rows are an error (their cosine is undefined)."""
    norms = np.sqrt(np.einsum("ij,ij->i", a, a, dtype=np.float64))
    if len(norms) and norms.min() == 0:
        raise ConfError(f"cosine distance is undefined for zero descriptors (row {int(norms.argmin())})")
    return a.astype(np.float64) / norms[:, None]


@dataclass(frozen=True)
class _Plan:
    q_chunk: int  # queries per chunk
    d_chunk: int  # database rows per score block
    keep: int  # k' = candidates kept per query in the approximate pass
    exact_rows: int  # database rows per chunk of the float64 fallback (one query at a time)


def _plan(q: int, n: int, dim: int, k: int, max_bytes: int, q64: np.ndarray, d64: np.ndarray,
          normalised: bool) -> _Plan:
    """Chunk sizes that keep the working memory within ``max_bytes``."""
    keep = min(n, k + max(k, 16))  # extra candidates make the certificate hold for almost every query
    fixed = n * 4 + q * (8 + 8 + 8 * k + 8 * k)  # norms, bounds, results
    fixed += (q + n) * dim * 8 if normalised else 0  # float64 unit-norm copies for cosine
    fixed += (q * dim * 4 if q64.dtype != np.float32 or not q64.flags.c_contiguous else 0)
    fixed += (n * dim * 4 if d64.dtype != np.float32 or not d64.flags.c_contiguous else 0)
    # per query row: the float64 re-rank of k' gathered candidates (gather + difference) and merge
    # buffers, plus a score block row (float32) with its argpartition indices (int64)
    rerank_row = keep * 48 + keep * dim * 16
    budget = max_bytes - fixed
    d_chunk = min(n, DB_CHUNK_MAX, (budget - rerank_row) // 12)
    if d_chunk < 1 or budget < dim * 16:
        raise ConfError(f"max_bytes={max_bytes} is too small for {q} x {n} x {dim} descriptors: "
                        f"at least {fixed + rerank_row + 12} bytes are needed")
    per_row = d_chunk * 12 + rerank_row
    return _Plan(q_chunk=max(1, min(q, budget // per_row)), d_chunk=d_chunk, keep=keep,
                 exact_rows=max(1, min(n, budget // (dim * 16))))


def _error_bound(q64: np.ndarray, d64: np.ndarray) -> np.ndarray:
    """(Q,) float64 bound on |approximate − exact| squared distance for each query, any database row.

    float32 dot product of length D: |error| ≤ γ_D·||q||·||d||, γ_D = D·u/(1 − D·u); the casts of
    q, d and ||d||² to float32 and the two float32 additions add a few u·(||q||·M + M²), M the largest
    database norm. The float64 re-rank's own rounding (D·2⁻⁵³ relative) is added too.
    """
    dim = q64.shape[1]
    gamma = dim * _U32 / (1 - dim * _U32)
    qn = np.sqrt(np.einsum("ij,ij->i", q64, q64, dtype=np.float64))
    big_m = float(np.sqrt(np.einsum("ij,ij->i", d64, d64, dtype=np.float64).max()))
    bound = (2 * gamma + 8 * _U32) * qn * big_m + 4 * _U32 * big_m**2
    bound += (dim + 2) * 2.0**-52 * (qn + big_m) ** 2
    return _SAFETY * bound


# -- approximate pass -----------------------------------------------------------------------------
def _candidates(q32: np.ndarray, d32: np.ndarray, dn: np.ndarray, plan: _Plan,
                self_start: int | None) -> tuple[np.ndarray, np.ndarray]:
    """(q, k') database indices of the lowest float32 scores per query, and those scores (float32).

    ``self_start``: with exclude_self, the database index of the chunk's first query (its own row
    is masked with +inf so it is never a candidate).
    """
    best_idx = np.empty((len(q32), 0), np.int64)
    best_s = np.empty((len(q32), 0), np.float32)
    block = np.empty((len(q32), plan.d_chunk), np.float32)
    for start in range(0, len(d32), plan.d_chunk):
        stop = min(start + plan.d_chunk, len(d32))
        s = block[:, : stop - start]
        np.matmul(q32, d32[start:stop].T, out=s)
        s *= -2
        s += dn[start:stop]
        if self_start is not None:
            _mask_self(s, self_start, start)
        best_idx, best_s = _merge(best_idx, best_s, s, start, plan.keep)
    return best_idx, best_s


def _mask_self(s: np.ndarray, q_start: int, d_start: int) -> None:
    """Set score[i, j] = +inf where query q_start+i is database row d_start+j (in place)."""
    rows = np.arange(len(s))
    cols = rows + q_start - d_start
    inside = (cols >= 0) & (cols < s.shape[1])
    s[rows[inside], cols[inside]] = np.inf


def _merge(best_idx: np.ndarray, best_s: np.ndarray, s: np.ndarray, offset: int,
           keep: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``keep`` lowest scores of the running best and a new block (whose column 0 is ``offset``)."""
    if s.shape[1] > keep:
        part = np.argpartition(s, keep - 1, axis=1)[:, :keep]
    else:
        part = np.broadcast_to(np.arange(s.shape[1]), s.shape)
    idx = np.concatenate([best_idx, part + offset], axis=1)
    sc = np.concatenate([best_s, np.take_along_axis(s, part, axis=1)], axis=1)
    if idx.shape[1] > keep:
        sel = np.argpartition(sc, keep - 1, axis=1)[:, :keep]
        idx, sc = np.take_along_axis(idx, sel, axis=1), np.take_along_axis(sc, sel, axis=1)
    return idx, sc


# -- exact re-rank and fallback -------------------------------------------------------------------
def exact_sq_distances(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances in float64 as ``Σ (q − d)²`` over the last axis.

    Args:
        q: (..., D) and d: (..., D) arrays that broadcast against each other.

    Returns:
        (...) float64. The one formula used by both the re-rank and the fallback, so they agree.
    """
    diff = np.subtract(q, d, dtype=np.float64)
    diff *= diff
    return diff.sum(axis=-1)


def _order(idx: np.ndarray, sq: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The first k per row sorted by (squared distance, index)."""
    o = np.lexsort((idx, sq), axis=1)[:, :k]
    return np.take_along_axis(idx, o, axis=1), np.take_along_axis(sq, o, axis=1)


def _rerank(q64: np.ndarray, d64: np.ndarray, cand: np.ndarray, approx: np.ndarray, err: np.ndarray,
            k: int, plan: _Plan) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact top-k among the candidates, and (q,) bool: is the result certified exact.

    A masked (self) candidate has an infinite approximate score and stays infinite here. If one is
    kept, fewer than k' finite scores exist, so every other row is a candidate: certified.
    """
    sq = exact_sq_distances(q64[:, None, :], d64[cand])
    sq[np.isinf(approx)] = np.inf
    idx, best = _order(cand, sq, k)
    if plan.keep >= len(d64):
        return idx, best, np.ones(len(q64), bool)  # every row is a candidate
    qn2 = np.einsum("ij,ij->i", q64, q64, dtype=np.float64)
    worst_kept = approx.astype(np.float64).max(axis=1) + qn2
    return idx, best, worst_kept - err > best[:, -1]


def _exact_rows(q64: np.ndarray, d64: np.ndarray, k: int, plan: _Plan,
                self_index: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Brute-force float64 top-k of a few queries against the whole database, in chunks."""
    idx = np.empty((len(q64), k), np.int64)
    sq = np.empty((len(q64), k), np.float64)
    for r in range(len(q64)):
        best_i, best_s = np.empty(0, np.int64), np.empty(0, np.float64)
        for start in range(0, len(d64), plan.exact_rows):
            part = exact_sq_distances(q64[r], d64[start:start + plan.exact_rows])
            cols = np.arange(start, start + len(part))
            if self_index is not None:
                part[cols == self_index[r]] = np.inf
            best_i, best_s = np.concatenate([best_i, cols]), np.concatenate([best_s, part])
            o = np.lexsort((best_i, best_s))[:k]
            best_i, best_s = best_i[o], best_s[o]
        idx[r], sq[r] = best_i, best_s
    return idx, sq
