"""The curation pipelines shared by the API and the CLI: sample, match, build location classes,
each returning its result and its export record (``exports.py``).

Inputs are :class:`exports.Traversal` objects (a loaded trajectory with its parser, conf and path)
and plain parameters; nothing here knows about HTTP or argparse.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from odoviz_server.curation.exports import (
    Traversal,
    correspondences_record,
    default_camera,
    image_paths,
    location_classes_record,
    sampled_poses_record,
)
from odoviz_server.curation.locations import LocationClasses, build_location_classes, check_count, discretise
from odoviz_server.curation.matching import Matches, MatchParams, match_traversals
from odoviz_server.curation.sampling import Steps, sample_steps, steps_of
from odoviz_server.model.memo import Memo
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory_store import LoadedTrajectory


@dataclass(frozen=True)
class Sampled:
    """Kept pose positions (K,) int64 and the thresholds used (parser defaults filled in)."""

    indices: np.ndarray
    every_m: float
    every_deg: float

    @property
    def settings(self) -> dict[str, float]:
        return {"every_m": self.every_m, "every_deg": self.every_deg}


def sample(traversal: Traversal, every_m: float | None = None, every_deg: float | None = None,
           steps: Steps | None = None) -> Sampled:
    """Adaptive sampling (Algorithm 1) with the parser's defaults for omitted thresholds.

    Args:
        steps: the trajectory's prefix sums when already at hand. Omitted, :func:`steps_of` gives
            the ones kept with the trajectory (computed on its first sampling), so that every
            later call, from a slider, the API, the CLI or a job, costs one ``sample_steps``.
    """
    defaults = traversal.parser.default_sampling
    tau_d = defaults.every_m if every_m is None else every_m
    tau_theta = defaults.every_deg if every_deg is None else every_deg
    if steps is None:
        steps = steps_of(traversal.trajectory)
    return Sampled(sample_steps(steps, tau_d, tau_theta), tau_d, tau_theta)


def sampled_export(traversal: Traversal, sampled: Sampled, base: Path | None) -> dict[str, Any]:
    """The sampled-poses export record."""
    return sampled_poses_record(traversal, sampled.indices, sampled.settings, base)


def match(reference: Traversal, queries: np.ndarray, targets: Sequence[Traversal], params: MatchParams,
          progress: Progress = no_progress) -> list[Matches]:
    """Eq. 3.1 correspondences of the ``queries`` (positions in the reference) in each target."""
    return match_traversals(reference.trajectory, queries, [t.trajectory for t in targets], params,
                            progress=progress)


def correspondences_export(reference: Traversal, targets: Sequence[Traversal], matches: Sequence[Matches],
                           sampling: Mapping[str, Any], params: MatchParams, camera: str | None,
                           base: Path | None) -> dict[str, Any]:
    """The correspondences export record (original ``classes_and_imagePaths`` and the richer form)."""
    settings = {"sampling": dict(sampling), "matching": params.to_dict(), "camera": camera}
    return correspondences_record(reference, targets, matches, settings, base, camera)


@dataclass(frozen=True)
class Locations:
    """Result of :func:`locations`: per-pose location ids, the classes, and the dense matches used."""

    location_ids: np.ndarray
    classes: LocationClasses
    matches: list[Matches]
    record: dict[str, Any]


def locations(reference: Traversal, targets: Sequence[Traversal], *, d_loc_m: float = 1.0,
              theta_loc_deg: float = 15.0, g_plus: int = 10, g_minus: int = 5,
              params: MatchParams | None = None, camera: str | None = None, base: Path | None = None,
              progress: Progress = no_progress) -> Locations:
    """Dense-match every valid reference pose in each target, cut the reference into locations
    (docs/methods.md §4), group them into classes, and build the location-classes export record."""
    check_count("g_minus", g_minus, 0)
    params = params or MatchParams()
    ids = discretise(reference.trajectory, d_loc_m, theta_loc_deg)
    dense = match(reference, np.flatnonzero(reference.trajectory.valid), targets, params, progress)
    traversals = [reference, *targets]
    cameras = [default_camera(t, camera) for t in traversals]
    classes = build_location_classes(ids, dense, image_paths(traversals, cameras, base), g_plus)
    settings = {"d_loc_m": d_loc_m, "theta_loc_deg": theta_loc_deg, "g_plus": g_plus, "g_minus": g_minus,
                "matching": params.to_dict(), "camera": camera}
    record = location_classes_record(reference, targets, ids, classes, settings, base, cameras)
    return Locations(ids, classes, dense, record)


class Sampling(BaseModel):
    """Adaptive sampling thresholds; an omitted value takes the parser's default. ``"inf"`` is ∞."""

    model_config = ConfigDict(extra="forbid")

    every_m: float | None = Field(default=None, description="τ_d in metres (>= 0)")
    every_deg: float | None = Field(default=None, description="τ_θ in degrees (>= 0, 'inf' = uniform)")


def cached_steps(memo: Memo, loaded: LoadedTrajectory) -> Steps:
    """Prefix sums of ``loaded`` for sampling, computed once per trajectory.

    They are kept with the trajectory object itself (:func:`steps_of`), not in ``memo``, so that
    callers without the server's memo (CLI, jobs) share them too; ``memo`` stays in the signature
    for the callers that pass it."""
    del memo
    return steps_of(loaded.trajectory)


def sampled(memo: Memo, loaded: LoadedTrajectory, sampling: Sampling) -> Sampled:
    """Algorithm 1 on the memoised steps, with the parser's defaults for omitted thresholds."""
    return sample(Traversal.of(loaded), sampling.every_m, sampling.every_deg, cached_steps(memo, loaded))
