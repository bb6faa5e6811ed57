"""Adaptive and uniform sampling of a trajectory (docs/methods.md §2, Algorithm 1).

Walk the poses in time order accumulating distance ``d_acc += Δd`` and absolute heading change
``θ_acc += |Δθ|``; keep a pose when ``d_acc ≥ τ_d`` **or** ``θ_acc > τ_θ`` and reset both. The first
pose is always kept. Uniform sampling is ``τ_θ = ∞``.

Speed: both accumulators reset together, so the pose kept after pose ``i`` is the first ``j > i``
whose prefix sums have grown by the thresholds since ``i``: a walk along the kept chain, one binary
search per accumulator and kept pose (K·log M for K kept of M poses, not M·log M). Accumulators are
differences of prefix sums, equal to the running sums up to float rounding (~1e-12 relative).
The prefix sums depend only on the trajectory, so :func:`steps_of` computes them once per
trajectory object and keeps them with it (``Trajectory.derived``): the viewer's slider, the API,
the CLI, jobs and matching all reuse them.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from dataclasses import dataclass

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.model.geo import heading_difference_deg, step_lengths_m
from odoviz_server.model.trajectory import Trajectory


@dataclass(frozen=True)
class Steps:
    """Per-step increments of a pose sequence, ready for repeated sampling (a slider being dragged).

    Attributes:
        poses: (M,) int64 positions in the trajectory of the poses walked (its valid poses).
        cum_m: (M,) float64 distance walked from the first of them, metres (ground plane / haversine).
        cum_deg: (M,) float64 absolute heading change accumulated from the first, degrees.
        finite: whether both sums are free of NaN (NaN headings make ``cum_deg`` NaN from there on;
            :func:`sample_steps` then takes numpy's ordering of NaN, as it always did); None:
            not known, checked on each use.
    Arrays from :func:`steps_of` are read-only: one Steps is shared by every user of a trajectory.
    """

    poses: np.ndarray
    cum_m: np.ndarray
    cum_deg: np.ndarray
    finite: bool | None = None

    def __len__(self) -> int:
        return len(self.poses)


def steps_of(trajectory: Trajectory, ground_axes: tuple[int, int] | None = None) -> Steps:
    """The :class:`Steps` of ``trajectory``'s valid poses, computed once per trajectory object and
    ``ground_axes`` and then kept with it.

    Distances are haversine on GPS where the trajectory has it, ground-plane Euclidean otherwise
    (``ground_axes``, by default the trajectory's ``meta.ground_axes``: KITTI's ground plane is x–z,
    ``(0, 2)``). Heading changes wrap at 360°; a
    trajectory without headings never triggers on angle.
    """
    if ground_axes is None:
        ground_axes = trajectory.meta.ground_axes
    axes = (int(ground_axes[0]), int(ground_axes[1]))
    return trajectory.derived(("sampling.steps", axes), lambda: _compute_steps(trajectory, axes))


def _compute_steps(trajectory: Trajectory, ground_axes: tuple[int, int]) -> Steps:
    poses = np.flatnonzero(trajectory.valid)
    gps = trajectory.gps_lla[poses] if trajectory.gps_lla is not None else None
    step_m = step_lengths_m(trajectory.positions_xyz_m[poses], gps, ground_axes) if len(poses) > 1 \
        else np.zeros(0)
    if trajectory.headings_deg is not None and len(poses) > 1:
        headings = trajectory.headings_deg[poses]
        step_deg = np.abs(heading_difference_deg(headings[:-1], headings[1:]))
    else:
        step_deg = np.zeros(max(len(poses) - 1, 0))
    cum_m, cum_deg = _prefix_sum(step_m), _prefix_sum(step_deg)
    for a in (poses, cum_m, cum_deg):
        a.flags.writeable = False
    finite = not (np.isnan(cum_m).any() or np.isnan(cum_deg).any())
    return Steps(poses=poses, cum_m=cum_m, cum_deg=cum_deg, finite=finite)


def sample_steps(steps: Steps, every_m: float, every_deg: float = math.inf) -> np.ndarray:
    """Algorithm 1 on precomputed steps: (K,) int64 sorted positions of the kept poses in the trajectory.

    Args:
        steps: from :func:`steps_of`.
        every_m: τ_d, metres (≥ 0; ∞ = never by distance).
        every_deg: τ_θ, degrees (≥ 0; ∞ = never by angle, i.e. uniform distance sampling).
    """
    check_thresholds(every_m, every_deg)
    m = len(steps)
    if m == 0:
        return np.zeros(0, np.int64)
    finite = steps.finite if steps.finite is not None else not (np.isnan(steps.cum_m).any()
                                                                or np.isnan(steps.cum_deg).any())
    if finite:
        return steps.poses[np.asarray(_walk(steps, float(every_m), float(every_deg)), np.int64)]
    # First j with cum_m[j] - cum_m[i] >= τ_d (side="left": equality keeps) and first j with
    # cum_deg[j] - cum_deg[i] > τ_θ (side="right": equality does not keep), for every i at once.
    by_distance = np.searchsorted(steps.cum_m, steps.cum_m + every_m, side="left")
    by_angle = np.searchsorted(steps.cum_deg, steps.cum_deg + every_deg, side="right")
    # A zero threshold keeps the very next pose: j must lie after i.
    following = np.maximum(np.minimum(by_distance, by_angle), np.arange(1, m + 1)).tolist()
    kept = [0]
    i = 0
    while (i := following[i]) < m:
        kept.append(i)
    return steps.poses[np.asarray(kept, np.int64)]


def _walk(steps: Steps, every_m: float, every_deg: float) -> list[int]:
    """Positions in ``steps`` of the kept poses: from each kept ``i`` the next is the first ``j > i``
    with ``cum_m[j] >= cum_m[i] + τ_d`` (bisect_left) or ``cum_deg[j] > cum_deg[i] + τ_θ``
    (bisect_right), searched in ``[i + 1, M)``: the same comparisons, in the same float64 arithmetic,
    as the vectorised form below, but only for the K kept poses. Needs NaN-free sums (a NaN compares
    false both ways in Python, where numpy sorts it last)."""
    m = len(steps)
    # The arrays' memoryviews index as Python floats, without a list copy of the arrays.
    cum_m, cum_deg = np.asarray(steps.cum_m).data, np.asarray(steps.cum_deg).data
    kept = [0]
    i = 0
    while True:
        lo = i + 1
        j = bisect_left(cum_m, cum_m[i] + every_m, lo, m)
        if j > lo:  # the angle can only bring it earlier
            j = min(j, bisect_right(cum_deg, cum_deg[i] + every_deg, lo, j))
        if j >= m:
            return kept
        kept.append(j)
        i = j


def adaptive_sample(trajectory: Trajectory, every_m: float, every_deg: float = math.inf,
                    ground_axes: tuple[int, int] | None = None) -> np.ndarray:
    """Adaptive sampling of ``trajectory`` (uniform when ``every_deg`` is ∞); see the module docstring.

    Returns:
        (K,) int64 sorted positions (0-based, into ``trajectory``) of the kept poses.
    """
    return sample_steps(steps_of(trajectory, ground_axes), every_m, every_deg)


def check_thresholds(every_m: float, every_deg: float) -> None:
    """Raise ConfError unless both thresholds are numbers ≥ 0 (∞ allowed, NaN not)."""
    for name, value in (("every_m", every_m), ("every_deg", every_deg)):
        if isinstance(value, bool) or not isinstance(value, int | float) or math.isnan(value) or value < 0:
            raise ConfError(f"sampling: {name} must be a number >= 0 (or infinity), got {value!r}")


def _prefix_sum(steps: np.ndarray) -> np.ndarray:
    """(n,) increments -> (n + 1,) running totals starting at 0."""
    out = np.empty(len(steps) + 1)
    out[0] = 0.0
    np.cumsum(steps, out=out[1:])
    return out
