"""Exact chunked top-k against a brute-force argsort (stable: ties go to the lower index)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError
from odoviz_server.review.topk import _plan, top_k


def brute(q: np.ndarray, d: np.ndarray, k: int, *, cosine: bool = False,
          exclude_self: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Literal float64 all-pairs distances, stable argsort; (Q, k) indices and float32 distances."""
    q, d = q.astype(np.float64), d.astype(np.float64)
    if cosine:
        q = q / np.linalg.norm(q, axis=1, keepdims=True)
        d = d / np.linalg.norm(d, axis=1, keepdims=True)
    sq = ((q[:, None, :] - d[None, :, :]) ** 2).sum(axis=-1)
    if exclude_self:
        np.fill_diagonal(sq, np.inf)
    order = np.argsort(sq, axis=1, kind="stable")[:, :k]
    best = np.take_along_axis(sq, order, axis=1)
    return order, (best / 2 if cosine else np.sqrt(best)).astype(np.float32)


def check(q: np.ndarray, d: np.ndarray, k: int, **kw: object) -> int:
    r = top_k(q, d, k, **kw)  # type: ignore[arg-type]
    want_i, want_d = brute(q, d, r.indices.shape[1], cosine=kw.get("metric") == "cosine",
                           exclude_self=bool(kw.get("exclude_self")))
    assert r.indices.dtype == np.int64 and r.distances.dtype == np.float32
    np.testing.assert_array_equal(r.indices, want_i)
    np.testing.assert_array_equal(r.distances, want_d)
    assert (np.diff(r.distances, axis=1) >= 0).all()
    return r.fallback_queries


@pytest.mark.parametrize("seed", range(6))
def test_random_float32_equals_brute_force(seed: int) -> None:
    rng = np.random.default_rng(seed)
    q = rng.standard_normal((int(rng.integers(1, 40)), 16)).astype(np.float32)
    d = rng.standard_normal((int(rng.integers(1, 400)), 16)).astype(np.float32)
    assert check(q, d, int(rng.integers(1, 30))) == 0


def test_ties_go_to_the_lower_index_via_the_exact_fallback() -> None:
    rng = np.random.default_rng(3)
    q = rng.integers(0, 3, (30, 4)).astype(np.float32)  # few distinct distances: ties everywhere
    d = rng.integers(0, 3, (300, 4)).astype(np.float32)
    assert check(q, d, 10) > 0  # near-ties at rank k' cannot be certified: the fallback ran


def test_duplicated_database_rows() -> None:
    rng = np.random.default_rng(4)
    base = rng.random((50, 8), dtype=np.float32)
    d = base[rng.integers(0, 50, 400)]
    check(base[:20], d, 25, max_bytes=200_000)


def test_k_larger_than_the_database_returns_all_of_it() -> None:
    rng = np.random.default_rng(5)
    q, d = rng.random((4, 3)), rng.random((7, 3))
    r = top_k(q, d, 50)
    assert r.indices.shape == (4, 7)
    check(q, d, 50)
    assert top_k(d, d, 50, exclude_self=True).indices.shape == (7, 6)


def test_chunk_boundaries_give_the_same_result() -> None:
    rng = np.random.default_rng(6)
    q = rng.random((97, 12), dtype=np.float32)
    d = rng.random((1001, 12), dtype=np.float32)
    small = 30_000
    plan = _plan(97, 1001, 12, 7, small, q, d, False)
    assert plan.d_chunk < 1001 and plan.q_chunk < 97  # both sides really are chunked
    a = top_k(q, d, 7, max_bytes=small)
    b = top_k(q, d, 7)
    np.testing.assert_array_equal(a.indices, b.indices)
    check(q, d, 7, max_bytes=small)


def test_several_queries_per_chunk_and_several_database_chunks() -> None:
    rng = np.random.default_rng(11)
    q = rng.random((30, 4), dtype=np.float32)
    d = rng.random((20_000, 4), dtype=np.float32)
    plan = _plan(30, 20_000, 4, 5, 2_500_000, q, d, False)
    assert 1 < plan.q_chunk < 30 and plan.d_chunk < 20_000
    check(q, d, 5, max_bytes=2_500_000)


def test_exclude_self() -> None:
    rng = np.random.default_rng(7)
    x = rng.random((120, 6), dtype=np.float32)
    check(x, x, 9, exclude_self=True, max_bytes=60_000)
    r = top_k(x, x, 9, exclude_self=True)
    assert not (r.indices == np.arange(120)[:, None]).any()


def test_cosine() -> None:
    rng = np.random.default_rng(8)
    q = rng.standard_normal((25, 10)).astype(np.float32)
    d = rng.standard_normal((333, 10)).astype(np.float32)
    check(q, d, 12, metric="cosine")
    r = top_k(q, d, 5, metric="cosine")
    assert ((r.distances >= 0) & (r.distances <= 2)).all()


def test_float64_inputs_are_ranked_by_their_own_values() -> None:
    rng = np.random.default_rng(9)
    q, d = rng.random((10, 5)), rng.random((200, 5))
    d[5] = q[0] + 1e-12  # far below float32 resolution: only the float64 re-rank sees it first
    d[6] = q[0]
    check(q, d, 3)
    assert top_k(q, d, 2).indices[0].tolist() == [6, 5]


def test_progress_reports_every_query_chunk() -> None:
    rng = np.random.default_rng(10)
    q, d = rng.random((50, 4), dtype=np.float32), rng.random((300, 4), dtype=np.float32)
    seen: list[float] = []
    top_k(q, d, 3, max_bytes=40_000, progress=lambda f, m: seen.append(f))
    assert len(seen) > 1 and seen == sorted(seen) and seen[-1] == 1.0


def test_empty_queries() -> None:
    r = top_k(np.zeros((0, 3), np.float32), np.ones((5, 3), np.float32), 2)
    assert r.indices.shape == (0, 2)


@pytest.mark.parametrize("q, d, k, kw", [
    (np.ones((2, 3)), np.ones((4, 2)), 1, {}),  # dimension mismatch
    (np.full((2, 3), np.nan), np.ones((4, 3)), 1, {}),
    (np.ones((2, 3)), np.ones((4, 3)), 0, {}),
    (np.ones((2, 3), np.int64), np.ones((4, 3)), 1, {}),
    (np.ones(3), np.ones((4, 3)), 1, {}),
    (np.zeros((2, 3)), np.ones((4, 3)), 1, {"metric": "cosine"}),
    (np.ones((2, 3)), np.ones((4, 3)), 1, {"metric": "manhattan"}),
    (np.ones((2, 3)), np.ones((4, 3)), 1, {"exclude_self": True}),
    (np.ones((2, 3)), np.ones((4, 3)), 1, {"max_bytes": 100}),
])
def test_bad_input_is_a_conf_error(q: np.ndarray, d: np.ndarray, k: int, kw: dict) -> None:
    with pytest.raises(ConfError):
        top_k(q, d, k, **kw)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 12), st.integers(1, 60), st.integers(1, 5), st.integers(1, 20), st.integers(0, 2**32 - 1),
       st.booleans())
def test_property_equals_brute_force(nq: int, nd: int, dim: int, k: int, seed: int, coarse: bool) -> None:
    rng = np.random.default_rng(seed)
    make = (lambda s: rng.integers(-2, 3, s).astype(np.float32)) if coarse else \
        (lambda s: rng.standard_normal(s).astype(np.float32))
    check(make((nq, dim)), make((nd, dim)), k, max_bytes=20_000)
