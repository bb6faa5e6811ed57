"""Online triplet losses over one batch (thesis Eqs. 4.2, 4.7–4.9, Table 4.1; docs/training.md).

A batch holds b embeddings with location-class labels. Every anchor ``i`` forms a triplet with each
*positive* ``p`` (same label, ``p ≠ i``) and each *negative* ``n`` (another label); the triplet loss
of distances ``d⁺ = d(x_i, x_p)`` and ``d⁻ = d(x_i, x_n)`` is

* the hinge (Eq. 4.2): ``J = max(d⁺ − d⁻ + m, 0)``, or
* the soft margin (Table 4.1): ``J = ln(1 + exp(d⁺ − d⁻))`` (softplus; no margin to tune).

Losses (sums over the batch, as the thesis writes them, not means):

* batch all (Eq. 4.7): ``Σ_i Σ_{p,n} J(d_ip, d_in)`` over every valid triplet;
* batch hard (Eq. 4.8): ``Σ_i J(max_p d_ip, min_n d_in)``: the hardest positive and negative;
* custom (Eq. 4.9): ``Σ_i [J(max_p d_ip, min_n d_in) + α·Σ_p d_ip + β / Σ_n d_in]``: batch hard plus a
  pull on all positives and a push on all negatives (against a hyper-sparse or hyper-dense space).

Anchors without a positive or without a negative (only in an incomplete batch) add nothing.
Distances are Euclidean (not squared), as the thesis's L2-normalised embeddings use.
"""

from __future__ import annotations

from typing import Any

from odoviz_server.errors import ConfError
from odoviz_server.training.torch_support import require_torch

#: Smallest squared distance fed to the square root, so the gradient stays finite at d = 0.
_EPS = 1e-12
LOSSES = ("batch_all", "batch_hard", "custom")


def pairwise_distances(x: Any) -> Any:
    """(b, b) Euclidean distances of the rows of ``x`` (b, D); the diagonal is (numerically) 0."""
    torch = require_torch()
    sq = (x * x).sum(dim=1)
    d2 = sq[:, None] + sq[None, :] - 2.0 * (x @ x.T)
    d = torch.sqrt(torch.clamp(d2, min=_EPS))
    return d * (1.0 - torch.eye(len(x), dtype=x.dtype, device=x.device))


def label_masks(labels: Any) -> tuple[Any, Any]:
    """(b, b) bool positive mask (same label, not the anchor itself) and negative mask (other label)."""
    torch = require_torch()
    same = labels[:, None] == labels[None, :]
    eye = torch.eye(len(labels), dtype=torch.bool, device=labels.device)
    return same & ~eye, ~same


def triplet_term(d_pos: Any, d_neg: Any, margin: float | str = "soft") -> Any:
    """J(d⁺, d⁻) elementwise: the hinge with margin ``margin`` (≥ 0) or, for ``"soft"``, softplus."""
    torch = require_torch()
    gap = d_pos - d_neg
    if margin == "soft":
        return torch.nn.functional.softplus(gap)
    if isinstance(margin, str) or margin < 0:
        raise ConfError(f"margin must be a number >= 0 or 'soft', got {margin!r}")
    return torch.clamp(gap + float(margin), min=0.0)


def batch_all(d: Any, labels: Any, margin: float | str = "soft") -> Any:
    """Eq. 4.7: the sum of J over every valid triplet (i, p, n) of the batch."""
    pos, neg = label_masks(labels)
    valid = pos[:, :, None] & neg[:, None, :]  # (anchor, positive, negative)
    terms = triplet_term(d[:, :, None], d[:, None, :], margin)
    return (terms * valid).sum()


def hardest(d: Any, labels: Any) -> tuple[Any, Any, Any]:
    """(b,) hardest-positive distance, (b,) hardest-negative distance, (b,) bool anchor has both."""
    torch = require_torch()
    pos, neg = label_masks(labels)
    far = torch.where(pos, d, torch.full_like(d, -torch.inf)).max(dim=1).values
    near = torch.where(neg, d, torch.full_like(d, torch.inf)).min(dim=1).values
    usable = pos.any(dim=1) & neg.any(dim=1)
    return torch.where(usable, far, 0.0), torch.where(usable, near, 0.0), usable


def batch_hard(d: Any, labels: Any, margin: float | str = "soft") -> Any:
    """Eq. 4.8: the sum over anchors of J(hardest positive, hardest negative)."""
    far, near, usable = hardest(d, labels)
    return (triplet_term(far, near, margin) * usable).sum()


def custom(d: Any, labels: Any, margin: float | str = "soft", alpha: float = 0.75, beta: float = 0.75) -> Any:
    """Eq. 4.9: Σ_i [J(hardest) + α·Σ_p d_ip + β / Σ_n d_in] over anchors with a positive and a negative."""
    torch = require_torch()
    pos, neg = label_masks(labels)
    far, near, usable = hardest(d, labels)
    pull = (d * pos).sum(dim=1)
    push = (d * neg).sum(dim=1)
    per_anchor = triplet_term(far, near, margin) + alpha * pull + beta / torch.where(usable, push, 1.0)
    return (per_anchor * usable).sum()


def batch_loss(name: str, embeddings: Any, labels: Any, *, margin: float | str = "soft", alpha: float = 0.75,
               beta: float = 0.75) -> Any:
    """The loss ``name`` (``batch_all``, ``batch_hard``, ``custom``) of a batch of embeddings (b, D)
    with integer labels (b,): a scalar tensor."""
    d = pairwise_distances(embeddings)
    if name == "batch_all":
        return batch_all(d, labels, margin)
    if name == "batch_hard":
        return batch_hard(d, labels, margin)
    if name == "custom":
        return custom(d, labels, margin, alpha, beta)
    raise ConfError(f"loss {name!r}: expected one of {', '.join(LOSSES)}")
