"""The triplet losses (Eqs. 4.7–4.9, Table 4.1) against literal loops over every triplet, and the
online batch arithmetic (Eqs. 4.3–4.6) against hand computation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from odoviz_server.curation.locations import (
    BatchSampler,
    Item,
    LocationClass,
    LocationClasses,
    triplet_counts,
)

torch = pytest.importorskip("torch")

from odoviz_server.training import losses  # noqa: E402  (needs torch, skipped above without it)


def batch(L: int = 4, n_s: int = 3, dim: int = 5, seed: int = 0) -> tuple[list[list[float]], list[int]]:  # noqa: N803
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(L * n_s, dim))
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x.tolist(), [c for c in range(L) for _ in range(n_s)]


def dist(a: list[float], b: list[float]) -> float:
    return math.sqrt(sum((u - v) ** 2 for u, v in zip(a, b, strict=True)))


def J(d_pos: float, d_neg: float, margin: float | str) -> float:  # noqa: N802  (the thesis's name)
    gap = d_pos - d_neg
    return math.log1p(math.exp(gap)) if margin == "soft" else max(gap + margin, 0.0)  # type: ignore[operator]


def triplets(labels: list[int]):
    """Every valid (anchor, positive, negative), by a literal loop."""
    b = len(labels)
    for i in range(b):
        for p in range(b):
            for n in range(b):
                if p != i and labels[p] == labels[i] and labels[n] != labels[i]:
                    yield i, p, n


def loop_batch_all(x, labels, margin):
    return sum(J(dist(x[i], x[p]), dist(x[i], x[n]), margin) for i, p, n in triplets(labels))


def loop_hardest(x, labels, i):
    pos = [dist(x[i], x[p]) for p in range(len(x)) if p != i and labels[p] == labels[i]]
    neg = [dist(x[i], x[n]) for n in range(len(x)) if labels[n] != labels[i]]
    return pos, neg


def loop_batch_hard(x, labels, margin):
    total = 0.0
    for i in range(len(x)):
        pos, neg = loop_hardest(x, labels, i)
        total += J(max(pos), min(neg), margin)
    return total


def loop_custom(x, labels, margin, alpha, beta):
    total = 0.0
    for i in range(len(x)):
        pos, neg = loop_hardest(x, labels, i)
        total += J(max(pos), min(neg), margin) + alpha * sum(pos) + beta / sum(neg)
    return total


def torch_loss(name, x, labels, **kw):
    return float(losses.batch_loss(name, torch.tensor(x, dtype=torch.float64), torch.tensor(labels), **kw))


@pytest.mark.parametrize("margin", ["soft", 0.2, 0.0])
def test_batch_all_equals_the_loop_over_every_triplet(margin):
    x, labels = batch()
    assert torch_loss("batch_all", x, labels, margin=margin) == pytest.approx(loop_batch_all(x, labels, margin),
                                                                             rel=1e-9)


@pytest.mark.parametrize("margin", ["soft", 0.5])
def test_batch_hard_equals_the_loop(margin):
    x, labels = batch(seed=1)
    assert torch_loss("batch_hard", x, labels, margin=margin) == pytest.approx(loop_batch_hard(x, labels, margin),
                                                                              rel=1e-9)


@pytest.mark.parametrize(("alpha", "beta", "margin"), [(0.75, 0.75, "soft"), (0.25, 1.0, 0.3), (0.0, 0.0, "soft")])
def test_custom_loss_equals_the_loop(alpha, beta, margin):
    x, labels = batch(L=5, n_s=2, seed=2)
    got = torch_loss("custom", x, labels, margin=margin, alpha=alpha, beta=beta)
    assert got == pytest.approx(loop_custom(x, labels, margin, alpha, beta), rel=1e-9)


def test_custom_loss_by_hand_on_four_points():
    # Two classes on a line: a0 = 0, a1 = 1 (class 0); b0 = 3, b1 = 5 (class 1). α = β = 0.75, soft margin.
    x = [[0.0], [1.0], [3.0], [5.0]]
    sp = lambda v: math.log(1 + math.exp(v))  # noqa: E731
    by_hand = ((sp(1 - 3) + 0.75 * 1 + 0.75 / (3 + 5))      # anchor 0: d+ = 1, d- = {3, 5}
               + (sp(1 - 2) + 0.75 * 1 + 0.75 / (2 + 4))    # anchor 1: d+ = 1, d- = {2, 4}
               + (sp(2 - 2) + 0.75 * 2 + 0.75 / (3 + 2))    # anchor 2: d+ = 2, d- = {3, 2}
               + (sp(2 - 4) + 0.75 * 2 + 0.75 / (5 + 4)))   # anchor 3: d+ = 2, d- = {5, 4}
    assert torch_loss("custom", x, [0, 0, 1, 1]) == pytest.approx(by_hand, rel=1e-12)


def test_soft_margin_matches_table_4_1():
    # Table 4.1: the soft-margin "total" ln(1 + e^Δ) and the margin part total − Δ, printed
    # truncated (not rounded) to two decimals: ln(1 + e^2) = 2.1269 is listed as 2.12.
    total = [0.69, 1.31, 2.12, 3.04, 4.01, 5.00]
    margin = [0.69, 0.31, 0.12, 0.04, 0.01, 0.00]
    for delta in range(6):
        value = float(losses.triplet_term(torch.tensor(float(delta)), torch.tensor(0.0), "soft"))
        assert math.floor(value * 100) / 100 == pytest.approx(total[delta])
        assert math.floor((value - delta) * 100) / 100 == pytest.approx(margin[delta])


def test_anchor_without_positive_adds_nothing():
    x, labels = [[0.0, 1.0], [1.0, 0.0], [0.6, 0.8]], [0, 0, 1]  # the class-1 image has no positive
    d01, d02, d12 = dist(x[0], x[1]), dist(x[0], x[2]), dist(x[1], x[2])
    expected = J(d01, d02, "soft") + 0.75 * d01 + 0.75 / d02 + J(d01, d12, "soft") + 0.75 * d01 + 0.75 / d12
    assert torch_loss("custom", x, labels) == pytest.approx(expected, rel=1e-9)


def test_gradients_are_finite_for_identical_embeddings():
    x = torch.ones(6, 4, dtype=torch.float64, requires_grad=True)
    loss = losses.batch_loss("custom", torch.nn.functional.normalize(x, dim=1), torch.tensor([0, 0, 1, 1, 2, 2]))
    loss.backward()
    assert torch.isfinite(x.grad).all()


def test_unknown_loss_is_a_conf_error():
    from odoviz_server.errors import ConfError

    with pytest.raises(ConfError, match="batch_all, batch_hard, custom"):
        losses.batch_loss("semi_hard", torch.zeros(2, 2), torch.tensor([0, 1]))


# -- batch arithmetic (Eqs. 4.3-4.6) ------------------------------------------------------------
def classes(n_classes: int, per_class: int) -> LocationClasses:
    return LocationClasses(tuple(LocationClass(c, (c,), tuple(Item(0, c * per_class + k, c, f"{c}_{k}.png")
                                                              for k in range(per_class)))
                                 for c in range(n_classes)), 1, n_classes, 1)


def test_batch_arithmetic_for_L10_ns3_matches_the_thesis():
    sampler = BatchSampler(classes(80, 5), L=10, n_s=3, g_minus=5, seed=3)
    first = sampler.batches(0)[0]
    # Eq. 4.3: b = L·n_s = 10·3 = 30
    assert len(first) == 10 * 3 == 30
    positives, negatives = triplet_counts(first.labels)
    # Eq. 4.4: n_s − 1 = 2 positives; Eq. 4.5: (L − 1)·n_s = 9·3 = 27 negatives per anchor
    assert set(positives.tolist()) == {2} and set(negatives.tolist()) == {27}
    # Eq. 4.6: 2 × 27 = 54 triplets per anchor, counted by the literal loop; 30·54 = 1620 in the batch
    per_anchor = np.bincount([i for i, _, _ in triplets(first.labels.tolist())], minlength=30)
    assert set(per_anchor.tolist()) == {54}
    # The classes of a batch are pairwise more than g- = 5 apart.
    gaps = np.abs(first.classes[:, None] - first.classes[None, :])
    assert (gaps[~np.eye(10, dtype=bool)] > 5).all()


def test_batch_all_sums_exactly_the_54_triplets_per_anchor():
    # With every embedding at one point, each triplet costs softplus(0) = ln 2: the sum counts them.
    sampler = BatchSampler(classes(80, 5), L=10, n_s=3, g_minus=5, seed=3)
    labels = torch.from_numpy(sampler.batches(0)[0].labels)
    same = torch.zeros(30, 8, dtype=torch.float64)
    assert float(losses.batch_loss("batch_all", same, labels)) == pytest.approx(30 * 54 * math.log(2), rel=1e-9)
