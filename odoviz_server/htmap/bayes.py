"""HTMap's discrete Bayes filter over past images (docs/htmap_reference.md §1.7), O(n) per step, vectorised.

Element j of the filter is image j (images enter in order, ``disc_recent`` behind the query).
Two prediction modes:

* ``original``: the reference's code. For n ≥ 9 every source scatters its mass: the four first and four
  last sources onto uniform blocks of 5..8 targets at their end (weights 0.2, 0.165, 0.143, 0.125), every
  interior source onto offsets −4..+4 with :data:`INTERIOR_WEIGHTS` (sum 0.90; 1.00 when n = 9). So
  interior mass shrinks 10 % per step while edge mass does not; the update renormalises.
* ``fixed``: the thesis's fixes. ``prior = diffuse·(p ⊛ g) + (1 − diffuse)·Σp/n`` with g of sum 1 and
  half-sample symmetric padding (``numpy.pad(mode='symmetric')``, = scipy.ndimage 'reflect' =
  cv2.BORDER_REFLECT), which conserves the mass for any n. (numpy's 'reflect' is BORDER_REFLECT_101 and
  does not.)

Both modes keep the n ≤ 8 rule "prior = 1/n" behind ``small_n_uniform``.
"""

from __future__ import annotations

import numpy as np

from odoviz_server.errors import ConfError

#: Offsets −4..+4 of an interior source when n > 9 (sum 0.90).
INTERIOR_WEIGHTS = np.array([0.01, 0.01, 0.06, 0.19, 0.36, 0.19, 0.06, 0.01, 0.01])
#: The same when n = 9 (sum 1.00).
INTERIOR_WEIGHTS_9 = np.array([0.02, 0.02, 0.07, 0.20, 0.38, 0.20, 0.07, 0.02, 0.02])
#: Per-target weight of edge sources 0..3 (mirrored at the end), spread over 5..8 targets.
EDGE_WEIGHTS = (0.2, 0.165, 0.143, 0.125)
RADIUS = 4
SMALL_N = 8


def predict_original(p: np.ndarray, small_n_uniform: bool = True) -> np.ndarray:
    """The reference's prediction of (n,) float64 ``p``; returns a new (n,) float64 prior (not normalised).

    Raises:
        ConfError: n ≤ 8 with ``small_n_uniform`` off (the reference defines no scatter for so few).
    """
    p = np.asarray(p, np.float64)
    n = len(p)
    if n <= SMALL_N:
        if not small_n_uniform:
            raise ConfError("the original prediction is undefined for n <= 8 without small_n_uniform")
        return np.full(n, 1.0 / n) if n else np.zeros(0)
    kernel = INTERIOR_WEIGHTS_9 if n == 9 else INTERIOR_WEIGHTS
    interior = p.copy()
    interior[:4] = 0.0
    interior[-4:] = 0.0
    prior = np.convolve(interior, kernel, mode="same")  # the kernel is symmetric: scatter == correlate
    for i, w in enumerate(EDGE_WEIGHTS):
        prior[:5 + i] += w * p[i]
        prior[n - 5 - i:] += w * p[n - 1 - i]
    return prior


def fixed_kernel(kind: str = "original", sigma: float = 1.0) -> np.ndarray:
    """(9,) float64 diffusion kernel of sum 1: the original interior weights / 0.9, or a Gaussian of σ."""
    if kind == "original":
        return INTERIOR_WEIGHTS / INTERIOR_WEIGHTS.sum()
    if kind == "gaussian":
        k = np.arange(-RADIUS, RADIUS + 1, dtype=np.float64)
        g = np.exp(-k * k / (2.0 * sigma * sigma))
        return g / g.sum()
    raise ConfError(f"kernel must be 'original' or 'gaussian', got {kind!r}")


def predict_fixed(p: np.ndarray, kernel: np.ndarray, diffuse: float = 0.9,
                  small_n_uniform: bool = True) -> np.ndarray:
    """The thesis's prediction of (n,) float64 ``p`` with a (2r + 1,) kernel of sum 1; conserves Σp."""
    p = np.asarray(p, np.float64)
    n = len(p)
    if n == 0:
        return np.zeros(0)
    if n <= SMALL_N and small_n_uniform:
        return np.full(n, 1.0 / n)
    r = len(kernel) // 2
    padded = np.pad(p, r, mode="symmetric")  # half-sample symmetric: mass-conserving for any n
    return diffuse * np.convolve(padded, kernel, mode="valid") + (1.0 - diffuse) * p.sum() / n


def update(prior: np.ndarray, lik: np.ndarray) -> np.ndarray:
    """The reference's update: (n,) prior and likelihoods → (n,) posterior of sum 1.

    μ and σ (sample, n − 1) over all likelihoods; ``L = (lik − σ)/μ`` where ``lik > μ + σ``, else 1. With
    n = 1 σ is NaN and every L is 1; NaN likelihoods give L = 1 (the comparison fails). If L ⊙ prior has
    no positive finite sum (not seen in practice), the posterior is uniform.
    """
    prior = np.asarray(prior, np.float64)
    lik = np.asarray(lik, np.float64)
    n = len(prior)
    if n == 0:
        return np.zeros(0)
    mu = float(lik.mean())
    sigma = float(lik.std(ddof=1)) if n > 1 else float("nan")
    with np.errstate(invalid="ignore", divide="ignore"):
        big = lik > mu + sigma
        post = prior * np.where(big, (lik - sigma) / (mu if mu != 0.0 else 1.0), 1.0)
    total = float(post.sum())
    if not (np.isfinite(total) and total > 0.0):
        return np.full(n, 1.0 / n)
    return post / total


class BayesFilter:
    """The filter's state: (n,) posterior over images 0..n−1, growing by one element per insertion.

    Args:
        mode: 'original' or 'fixed'.
        small_n_uniform: the n ≤ 8 uniform rule.
        diffuse, kernel, kernel_sigma: the fixed mode's diffusion (see :func:`predict_fixed`).
    """

    def __init__(self, mode: str = "original", small_n_uniform: bool = True, diffuse: float = 0.9,
                 kernel: str = "original", kernel_sigma: float = 1.0) -> None:
        if mode not in ("original", "fixed"):
            raise ConfError(f"filter_mode must be 'original' or 'fixed', got {mode!r}")
        self.mode = mode
        self.small_n_uniform = small_n_uniform
        self.diffuse = diffuse
        self.kernel = fixed_kernel(kernel, kernel_sigma)
        self._p = np.zeros(1024)
        self.n = 0

    @property
    def p(self) -> np.ndarray:
        """(n,) float64 current posterior (a view)."""
        return self._p[:self.n]

    def add(self) -> None:
        """Insert the next image. Original: the first gets 1, later ones 0. Fixed: 1/n_new, renormalised."""
        if self.n == len(self._p):
            self._p = np.concatenate([self._p, np.zeros(len(self._p))])
        if self.mode == "original":
            self._p[self.n] = 1.0 if self.n == 0 else 0.0
            self.n += 1
            return
        self.n += 1
        self._p[self.n - 1] = 1.0 / self.n
        p = self._p[:self.n]
        p /= p.sum()

    def predict(self) -> np.ndarray:
        """(n,) prior from the current posterior (the state is unchanged until :meth:`update`)."""
        if self.mode == "original":
            return predict_original(self.p, self.small_n_uniform)
        return predict_fixed(self.p, self.kernel, self.diffuse, self.small_n_uniform)

    def update(self, prior: np.ndarray, lik: np.ndarray) -> np.ndarray:
        """Posterior from ``prior`` and (n,) likelihoods; becomes the state; returns it (a view)."""
        if len(prior) != self.n or len(lik) != self.n:
            raise ConfError(f"filter of {self.n} elements got {len(prior)} priors and {len(lik)} likelihoods")
        self._p[:self.n] = update(prior, lik)
        return self.p
