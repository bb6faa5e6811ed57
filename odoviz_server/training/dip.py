"""The VAE objective and the DIP-VAE regulariser (docs/scene_descriptors.md, "Objective").

Per batch of B images with encoder outputs μ, log σ² (B, D) and reconstructions x̂:

* reconstruction ``R = mean_b Σ_pixels (x̂ − x)²`` (a Gaussian likelihood of fixed variance, summed
  over the 3·S·S pixel values of an image, averaged over the batch);
* ``KL = mean_b ½ Σ_d (μ² + σ² − 1 − log σ²)``: the closed form of D_KL(N(μ, σ²) ‖ N(0, I));
* DIP (Kumar et al. 2018), on a covariance C (D, D) estimated over the batch:
  ``λ_od Σ_{i≠j} C_ij² + λ_d Σ_i (C_ii − 1)²`` with ``C = Cov[μ]`` (DIP-I) or
  ``C = Cov[μ] + mean_b diag(σ²)`` (DIP-II, the covariance of z under the aggregate posterior).

The loss is ``R + β·KL + DIP``; the plain VAE baseline is β = 1 without DIP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from odoviz_server.errors import ConfError

Variant = Literal["vae", "dip_i", "dip_ii"]
VARIANTS: tuple[str, ...] = ("vae", "dip_i", "dip_ii")


@dataclass(frozen=True)
class LossConfig:
    """Weights of the objective's terms.

    Attributes:
        variant: ``"vae"`` (no DIP term), ``"dip_i"`` or ``"dip_ii"``.
        lambda_od: weight of the squared off-diagonal entries of C.
        lambda_d: weight of the squared distance of C's diagonal from 1.
        beta: weight of the KL term (1: the ELBO).
    """

    variant: Variant = "dip_i"
    lambda_od: float = 10.0
    lambda_d: float = 100.0
    beta: float = 1.0

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ConfError(f"loss variant {self.variant!r}: expected one of {', '.join(VARIANTS)}")
        if min(self.lambda_od, self.lambda_d, self.beta) < 0:
            raise ConfError("lambda_od, lambda_d and beta must be >= 0")


def reconstruction_loss(recon: Tensor, x: Tensor) -> Tensor:
    """Σ over an image's values of (x̂ − x)², averaged over the batch; ``recon``, ``x`` (B, 3, S, S)."""
    return (recon - x).pow(2).flatten(1).sum(1).mean()


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """(B,) D_KL(N(μ_b, diag σ_b²) ‖ N(0, I)) per sample, in nats; ``mu``, ``logvar`` (B, D)."""
    return 0.5 * (mu.pow(2) + logvar.exp() - 1.0 - logvar).sum(1)


def batch_covariance(mu: Tensor) -> Tensor:
    """(D, D) covariance of the rows of ``mu`` (B, D) over the batch: E[μμᵀ] − E[μ]E[μ]ᵀ (divided by
    B, not B − 1: the batch stands for the data distribution, as in the DIP-VAE paper)."""
    centred = mu - mu.mean(0, keepdim=True)
    return centred.T @ centred / mu.shape[0]


def dip_covariance(mu: Tensor, logvar: Tensor, variant: Variant) -> Tensor:
    """The (D, D) matrix the DIP term pushes towards I: Cov[μ] (DIP-I) or Cov[μ] + E[diag σ²] (DIP-II)."""
    cov = batch_covariance(mu)
    if variant == "dip_ii":
        cov = cov + torch.diag(logvar.exp().mean(0))
    return cov


def dip_regulariser(mu: Tensor, logvar: Tensor, variant: Variant, lambda_od: float, lambda_d: float) -> Tensor:
    """λ_od Σ_{i≠j} C_ij² + λ_d Σ_i (C_ii − 1)² with C from :func:`dip_covariance`; 0 for ``"vae"``."""
    if variant == "vae":
        return mu.new_zeros(())
    cov = dip_covariance(mu, logvar, variant)
    diag = torch.diagonal(cov)
    off = cov - torch.diag(diag)
    return lambda_od * off.pow(2).sum() + lambda_d * (diag - 1.0).pow(2).sum()


def vae_loss(recon: Tensor, x: Tensor, mu: Tensor, logvar: Tensor, config: LossConfig) -> dict[str, Tensor]:
    """The objective's terms: ``loss`` (to minimise), ``reconstruction``, ``kl`` (batch mean), ``dip``."""
    rec = reconstruction_loss(recon, x)
    kl = kl_divergence(mu, logvar).mean()
    dip = dip_regulariser(mu, logvar, config.variant, config.lambda_od, config.lambda_d)
    return {"loss": rec + config.beta * kl + dip, "reconstruction": rec, "kl": kl, "dip": dip}
