"""The Bayes filter (docs/htmap_reference.md §1.7) against literal ports of the reference's loops."""

from __future__ import annotations

import numpy as np
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.htmap.bayes import (
    INTERIOR_WEIGHTS,
    BayesFilter,
    fixed_kernel,
    predict_fixed,
    predict_original,
    update,
)


def literal_predict(p: list[float]) -> list[float]:
    """Element-by-element scatter, as the reference's loops do it (the test oracle)."""
    n = len(p)
    if n <= 8:
        return [1.0 / n] * n
    prior = [0.0] * n
    edge = [0.2, 0.165, 0.143, 0.125]
    if n == 9:
        inner = [0.02, 0.02, 0.07, 0.20, 0.38, 0.20, 0.07, 0.02, 0.02]
    else:
        inner = [0.01, 0.01, 0.06, 0.19, 0.36, 0.19, 0.06, 0.01, 0.01]
    for i in range(n):
        if i < 4:
            for t in range(0, 5 + i):
                prior[t] += edge[i] * p[i]
        elif i > n - 5:
            j = n - 1 - i
            for t in range(n - 5 - j, n):
                prior[t] += edge[j] * p[i]
        else:
            for o in range(-4, 5):
                prior[i + o] += inner[o + 4] * p[i]
    return prior


@pytest.mark.parametrize("n", list(range(1, 40)) + [100, 257])
def test_original_predict_equals_the_literal_port(n: int) -> None:
    p = np.random.default_rng(n).random(n)
    p /= p.sum()
    np.testing.assert_allclose(predict_original(p), literal_predict(p.tolist()), rtol=0, atol=1e-15)


def test_original_interior_mass_shrinks_but_edge_mass_does_not() -> None:
    p = np.zeros(30)
    p[15] = 1.0
    assert predict_original(p).sum() == pytest.approx(0.9)
    p = np.zeros(30)
    p[0] = 1.0
    assert predict_original(p).sum() == pytest.approx(1.0)
    with pytest.raises(ConfError):
        predict_original(np.ones(5) / 5, small_n_uniform=False)


@pytest.mark.parametrize("kind", ["original", "gaussian"])
def test_fixed_predict_conserves_mass_for_every_n(kind: str) -> None:
    g = fixed_kernel(kind, 1.3)
    assert g.sum() == pytest.approx(1.0)
    rng = np.random.default_rng(1)
    for n in range(1, 51):
        p = rng.random(n)
        p /= p.sum()
        prior = predict_fixed(p, g, 0.9, small_n_uniform=False)
        assert abs(prior.sum() - 1.0) < 1e-12, n
        assert (prior > 0).all()


def test_fixed_predict_is_diffusion_plus_uniform_share() -> None:
    g = fixed_kernel()
    np.testing.assert_allclose(g, INTERIOR_WEIGHTS / 0.9)
    p = np.zeros(30)
    p[15] = 1.0
    prior = predict_fixed(p, g, 0.9)
    np.testing.assert_allclose(prior[11:20], 0.9 * g + 0.1 / 30)
    assert prior[0] == pytest.approx(0.1 / 30)
    # the n <= 8 rule stays behind the flag
    np.testing.assert_array_equal(predict_fixed(np.array([1.0, 0, 0]), g), [1 / 3] * 3)


def test_numpy_reflect_padding_would_not_conserve_mass() -> None:
    """Why the module names 'symmetric': BORDER_REFLECT_101 loses or gains mass at the ends."""
    g = fixed_kernel()
    p = np.zeros(12)
    p[0] = 1.0
    wrong = np.convolve(np.pad(p, 4, mode="reflect"), g, mode="valid")
    assert abs(wrong.sum() - 1.0) > 0.05
    assert predict_fixed(p, g, 1.0).sum() == pytest.approx(1.0)


def test_update_follows_the_mean_sigma_rule() -> None:
    prior = np.full(5, 0.2)
    lik = np.array([0.0, 0.0, 0.0, 1.0, 0.1])
    mu, sigma = lik.mean(), lik.std(ddof=1)
    L = np.where(lik > mu + sigma, (lik - sigma) / mu, 1.0)
    np.testing.assert_allclose(update(prior, lik), L * prior / (L * prior).sum())
    assert L[3] > 1 and L[4] == 1
    # n = 1: sigma is NaN, L = 1
    np.testing.assert_array_equal(update(np.array([0.3]), np.array([5.0])), [1.0])
    # NaN likelihoods (chi-square 0/0 in nan_compat mode) leave the prior
    np.testing.assert_allclose(update(prior, np.full(5, np.nan)), prior / prior.sum())
    # no mass: uniform
    np.testing.assert_array_equal(update(np.zeros(4), np.ones(4)), [0.25] * 4)


def test_insertion_rules_per_mode() -> None:
    f = BayesFilter("original")
    for _ in range(3):
        f.add()
    np.testing.assert_array_equal(f.p, [1.0, 0.0, 0.0])
    f = BayesFilter("fixed")
    f.add()
    f.add()
    np.testing.assert_allclose(f.p, [2 / 3, 1 / 3])  # [1, 1/2] renormalised
    f.add()
    assert f.p.sum() == pytest.approx(1.0)
    assert f.p[-1] == pytest.approx(1 / 3 / (1 + 1 / 3))


def test_filter_runs_and_grows_past_its_buffer() -> None:
    for mode in ("original", "fixed"):
        f = BayesFilter(mode)
        rng = np.random.default_rng(2)
        for n in range(1, 1100):
            f.add()
            post = f.update(f.predict(), rng.random(n))
            assert post.sum() == pytest.approx(1.0)
        assert f.n == 1099
        with pytest.raises(ConfError):
            f.update(np.ones(3), np.ones(3))
    with pytest.raises(ConfError):
        BayesFilter("other")
