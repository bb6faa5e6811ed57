"""Metrics against independent implementations: literal loops and scikit-learn (test-only)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from sklearn.cluster import KMeans
from sklearn.metrics import average_precision_score, normalized_mutual_info_score, roc_auc_score

from odoviz_server.errors import ConfError
from odoviz_server.review.metrics import (
    average_precision,
    classical_mds,
    descriptor_metrics,
    epoch_metrics,
    kmeans,
    nmi,
    pair_scores,
    recall_precision_at_k,
    roc_auc,
    tp_from_labels,
    tp_from_positions,
)
from odoviz_server.review.readers import find_epochs, load_epoch

EMBEDDINGS = "oxford_robotcar/odoviz_robotcar_embeddings"


# -- recall@k / precision@k -----------------------------------------------------------------------
def literal_recall_precision(is_tp: np.ndarray) -> tuple[list[float], list[float]]:
    recall, precision = [], []
    for k in range(1, is_tp.shape[1] + 1):
        hits = [sum(bool(v) for v in row[:k]) for row in is_tp]
        recall.append(sum(min(h, 1) for h in hits) / len(hits))
        precision.append(sum(h / k for h in hits) / len(hits))
    return recall, precision


@settings(max_examples=80, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 15), st.integers(1, 12))))
def test_recall_precision_match_a_literal_loop(is_tp: np.ndarray) -> None:
    recall, precision = recall_precision_at_k(is_tp)
    want_r, want_p = literal_recall_precision(is_tp)
    np.testing.assert_allclose(recall, want_r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(precision, want_p, rtol=0, atol=1e-12)
    assert (np.diff(recall) >= 0).all()


def test_recall_precision_edge_cases() -> None:
    r, p = recall_precision_at_k(np.array([[False, True, True]]))
    assert r.tolist() == [0, 1, 1] and p.tolist() == [0, 0.5, 2 / 3]
    assert np.isnan(recall_precision_at_k(np.zeros((0, 2), bool))[0]).all()
    with pytest.raises(ConfError):
        recall_precision_at_k(np.zeros(3, bool))


def test_tp_from_labels() -> None:
    got = tp_from_labels(np.array([1, 2]), np.array([[1, 2, 1], [3, 2, 2]]))
    assert got.tolist() == [[True, False, True], [False, True, True]]


def test_tp_from_positions_uses_the_threshold_inclusively() -> None:
    q = np.array([[0.0, 0.0], [100.0, 0.0]])
    d = np.array([[25.0, 0.0], [0.0, 25.0001], [90.0, 0.0], [3.0, 4.0]])
    idx = np.array([[0, 1, 3], [2, 0, 3]])
    got = tp_from_positions(q, d, idx)
    want = [[np.hypot(*(d[j] - q[i])) <= 25.0 for j in row] for i, row in enumerate(idx)]
    assert got.tolist() == want == [[True, False, True], [True, False, False]]
    assert tp_from_positions(q, d, idx, threshold_m=5.0).tolist() == [[False, False, True], [False] * 3]


@pytest.mark.parametrize("args", [
    (np.zeros((2, 2)), np.zeros((3, 3)), np.zeros((2, 1), int), 25.0),
    (np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((2, 1), int), -1.0),
    (np.zeros((2, 2)), np.zeros((3, 2)), np.full((2, 1), 3), 25.0),
    (np.zeros((2, 2)), np.zeros((3, 2)), np.zeros((3, 1), int), 25.0),
])
def test_tp_from_positions_bad_input(args: tuple) -> None:
    with pytest.raises(ConfError):
        tp_from_positions(*args)


# -- ROC AUC / AP ---------------------------------------------------------------------------------
scores_and_labels = st.integers(2, 40).flatmap(lambda n: st.tuples(
    arrays(np.float64, n, elements=st.sampled_from([-1.0, 0.0, 0.5, 2.0, 3.25])),  # many ties
    arrays(bool, n)))


@settings(max_examples=150, deadline=None)
@given(scores_and_labels)
def test_roc_auc_and_ap_match_sklearn(data: tuple[np.ndarray, np.ndarray]) -> None:
    s, y = data
    if y.all() or not y.any():
        assert math.isnan(roc_auc(s, y))
        return
    assert roc_auc(s, y) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert average_precision(s, y) == pytest.approx(average_precision_score(y, s), abs=1e-12)


def test_roc_auc_and_ap_on_continuous_scores() -> None:
    rng = np.random.default_rng(0)
    y = rng.random(500) < 0.3
    s = rng.standard_normal(500) + y
    assert roc_auc(s, y) == pytest.approx(roc_auc_score(y, s), abs=1e-12)
    assert average_precision(s, y) == pytest.approx(average_precision_score(y, s), abs=1e-12)
    assert math.isnan(average_precision(s, np.zeros(500, bool)))
    with pytest.raises(ConfError):
        roc_auc(s, y[:10])
    with pytest.raises(ConfError):
        roc_auc(np.r_[s[:-1], np.nan], y)


def test_pair_scores_lists_each_pair_once() -> None:
    d = np.array([[0, 1, 2], [1, 0, 3], [2, 3, 0]], float)
    s, pos = pair_scores(d, np.array([7, 7, 8]))
    assert s.tolist() == [-1, -2, -3] and pos.tolist() == [True, False, False]


# -- NMI, k-means, MDS ----------------------------------------------------------------------------
label_pairs = st.integers(1, 40).flatmap(lambda n: st.tuples(
    arrays(np.int64, n, elements=st.integers(0, 4)), arrays(np.int64, n, elements=st.integers(0, 3))))


@settings(max_examples=150, deadline=None)
@given(label_pairs)
def test_nmi_matches_sklearn(data: tuple[np.ndarray, np.ndarray]) -> None:
    a, b = data
    assert nmi(a, b) == pytest.approx(normalized_mutual_info_score(a, b), abs=1e-12)


def test_nmi_limits() -> None:
    assert nmi([0, 0, 0], [5, 5, 5]) == 1.0
    assert nmi([0, 0, 1, 1], [3, 3, 9, 9]) == pytest.approx(1.0)
    assert nmi([0, 0, 1], [0, 0, 0]) == 0.0
    with pytest.raises(ConfError):
        nmi([0, 1], [0])


def blobs(seed: int, per: int = 40) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = np.array([[0, 0, 0], [6, 6, 0], [0, 6, 6], [6, 0, 6], [3, 3, 10]], float)
    x = np.concatenate([rng.normal(c, 0.5, (per, 3)) for c in centres])
    return x, np.repeat(np.arange(len(centres)), per)


@pytest.mark.parametrize("seed", range(3))
def test_kmeans_inertia_matches_sklearn_on_separable_data(seed: int) -> None:
    x, y = blobs(seed)
    assign, centres, inertia = kmeans(x, 5, seed=seed)
    ref = KMeans(5, n_init=10, random_state=seed).fit(x)
    assert inertia == pytest.approx(ref.inertia_, rel=1e-9)
    assert nmi(y, assign) == pytest.approx(1.0)
    assert inertia == pytest.approx(((x - centres[assign]) ** 2).sum())


def test_kmeans_is_deterministic_and_checks_its_input() -> None:
    x, _ = blobs(4)
    a = kmeans(x, 3, seed=7)
    b = kmeans(x, 3, seed=7)
    assert np.array_equal(a[0], b[0]) and a[2] == b[2]
    assert kmeans(np.zeros((4, 2)), 2)[2] == 0.0  # identical points: no division by zero
    for bad in (dict(k=0), dict(k=len(x) + 1), dict(k=2, restarts=0)):
        with pytest.raises(ConfError):
            kmeans(x, **bad)  # type: ignore[arg-type]


def test_classical_mds_reproduces_euclidean_distances() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal((30, 6))
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    y = classical_mds(d)
    assert y.shape[1] == 6
    np.testing.assert_allclose(np.linalg.norm(y[:, None] - y[None], axis=-1), d, atol=1e-9)


# -- per epoch ------------------------------------------------------------------------------------
def literal_epoch(e, keep_twins: bool = True) -> dict[str, object]:  # type: ignore[no-untyped-def]
    """Independent computation from distances and labels: anchor slot (and twins) excluded, stable order."""
    lab = e.labels[:, 0]
    pair = [tuple(r) for r in e.labels.tolist()]
    tp = []
    for i in range(e.size):
        order = [j for j in np.argsort(e.distances[i], kind="stable")
                 if j != i and (keep_twins or pair[j] != pair[i])]
        tp.append([lab[j] == lab[i] for j in order[:10]])
    iu = [(i, j) for i in range(e.size) for j in range(i + 1, e.size) if keep_twins or pair[i] != pair[j]]
    same = [lab[i] == lab[j] for i, j in iu]
    d = [-e.distances[i, j] for i, j in iu]
    return {"tp": np.array(tp), "auc": roc_auc_score(same, d), "ap": average_precision_score(same, d)}


@pytest.mark.parametrize("keep_twins", [True, False])
def test_epoch_metrics_on_the_real_files(shared_data: Path, keep_twins: bool) -> None:
    for path in find_epochs(shared_data / EMBEDDINGS):
        e = load_epoch(path)
        m = epoch_metrics(e, 10, keep_twins=keep_twins)
        json.dumps(m)
        ref = literal_epoch(e, keep_twins)
        want_r, want_p = literal_recall_precision(ref["tp"])  # type: ignore[arg-type]
        assert m["k"] == list(range(1, 11)) and m["epoch"] == e.epoch and m["num_locations"] == 5
        np.testing.assert_allclose(m["recall_at_k"], want_r, atol=1e-12)  # type: ignore[arg-type]
        np.testing.assert_allclose(m["precision_at_k"], want_p, atol=1e-12)  # type: ignore[arg-type]
        assert m["roc_auc"] == pytest.approx(ref["auc"], abs=1e-9)
        assert m["average_precision"] == pytest.approx(ref["ap"], abs=1e-9)
        assert 0.0 <= m["nmi"] <= 1.0  # type: ignore[operator]


def test_epoch_nmi_clusters_the_mds_embedding_like_sklearn(shared_data: Path) -> None:
    e = load_epoch(find_epochs(shared_data / EMBEDDINGS)[-1])
    emb = classical_mds(e.distances)
    ref = KMeans(5, n_init=10, random_state=0).fit(emb)
    ours = kmeans(emb, 5, seed=0)
    # not separable (93-d, 100 points): both find local optima; ours is within 3 % of sklearn's
    assert ours[2] <= ref.inertia_ * 1.03
    assert epoch_metrics(e)["nmi"] == pytest.approx(normalized_mutual_info_score(e.labels[:, 0], ours[0]))
    assert len(epoch_metrics(e, 500)["k"]) == e.size - 1  # K clamped to B − 1
    with pytest.raises(ConfError):
        epoch_metrics(e, 0)


def test_descriptor_metrics() -> None:
    q = np.array([[0.0, 0.0], [50.0, 0.0]])
    d = np.array([[10.0, 0.0], [200.0, 0.0], [50.0, 20.0]])
    idx = np.array([[0, 1], [1, 2]])
    dist = np.array([[0.1, 0.5], [0.2, 0.3]], np.float32)
    m = descriptor_metrics(idx, dist, q, d)
    assert m["recall_at_k"] == [0.5, 1.0] and m["precision_at_k"] == [0.5, 0.5]
    assert m["roc_auc"] == pytest.approx(roc_auc_score([1, 0, 0, 1], [-0.1, -0.5, -0.2, -0.3]))
    with pytest.raises(ConfError):
        descriptor_metrics(idx, dist[:, :1], q, d)
