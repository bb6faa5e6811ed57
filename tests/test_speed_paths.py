"""What the fast paths of issue 16 must keep: sampling's steps kept with a trajectory and the
kept-chain walk equal to the vectorised form, and disk cache entries that round-trip exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.curation.sampling import Steps, sample_steps, steps_of
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta

META = TrajectoryMeta(dataset="test", parser="test", parser_version="1")


def walk_trajectory(n: int, seed: int = 0) -> Trajectory:
    rng = np.random.default_rng(seed)
    xy = np.cumsum(rng.normal(0, 1, (n, 2)) * (rng.random((n, 1)) < 0.7), axis=0)
    return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=np.column_stack([xy, np.zeros(n)]),
                      headings_deg=rng.uniform(0, 360, n), meta=META)


# -- steps kept with the trajectory ------------------------------------------------------------
def test_steps_are_computed_once_per_trajectory_and_ground_plane() -> None:
    t = walk_trajectory(50)
    first = steps_of(t)
    assert steps_of(t) is first  # the same object: every caller shares one computation
    assert steps_of(t, (0, 2)) is not first and steps_of(t, (0, 2)) is steps_of(t, (0, 2))
    assert all(not a.flags.writeable for a in (first.poses, first.cum_m, first.cum_deg))


def test_a_replaced_trajectory_gets_its_own_steps() -> None:
    t = walk_trajectory(50)
    moved = t.replace(positions_xyz_m=t.positions_xyz_m * 2)
    assert steps_of(moved) is not steps_of(t)
    np.testing.assert_allclose(steps_of(moved).cum_m, 2 * steps_of(t).cum_m)
    fewer = t.select(np.arange(10))
    assert len(steps_of(fewer)) == 10


def test_pipelines_reuse_the_kept_steps() -> None:
    from odoviz_server.curation.pipelines import cached_steps
    from odoviz_server.model.memo import Memo

    t = walk_trajectory(30)

    class Loaded:
        trajectory = t
        parser = type("P", (), {"ground_axes": (0, 1)})

    assert cached_steps(Memo(), Loaded()) is steps_of(t)  # type: ignore[arg-type]


# -- the kept-chain walk -------------------------------------------------------------------------
def vectorised(steps: Steps, every_m: float, every_deg: float) -> np.ndarray:
    """The all-poses searchsorted form that sample_steps used before the walk."""
    m = len(steps)
    by_distance = np.searchsorted(steps.cum_m, steps.cum_m + every_m, side="left")
    by_angle = np.searchsorted(steps.cum_deg, steps.cum_deg + every_deg, side="right")
    following = np.maximum(np.minimum(by_distance, by_angle), np.arange(1, m + 1)).tolist()
    kept, i = [0], 0
    while (i := following[i]) < m:
        kept.append(i)
    return steps.poses[np.asarray(kept, np.int64)]


thresholds = st.one_of(st.just(0.0), st.just(math.inf), st.floats(0.0, 40.0))


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 300), seed=st.integers(0, 10**6), every_m=thresholds, every_deg=thresholds)
def test_walk_equals_the_vectorised_form(n: int, seed: int, every_m: float, every_deg: float) -> None:
    t = walk_trajectory(n, seed)
    steps = steps_of(t)
    np.testing.assert_array_equal(sample_steps(steps, every_m, every_deg), vectorised(steps, every_m, every_deg))


def test_thresholds_equal_to_a_step_sum_keep_as_before() -> None:
    steps = Steps(np.arange(6), np.array([0.0, 1.0, 1.0, 2.0, 3.5, 3.5]), np.array([0.0, 0.0, 5.0, 5.0, 5.0, 20.0]))
    for every_m, every_deg in [(1.0, 5.0), (2.0, 15.0), (0.0, 0.0), (1.5, math.inf), (math.inf, 5.0)]:
        np.testing.assert_array_equal(sample_steps(steps, every_m, every_deg), vectorised(steps, every_m, every_deg))


def test_nan_heading_sums_keep_numpys_order() -> None:
    steps = Steps(np.arange(5), np.array([0.0, 1.0, 2.0, 3.0, 4.0]), np.array([0.0, 1.0, math.nan, math.nan, math.nan]))
    np.testing.assert_array_equal(sample_steps(steps, 1.5, 10.0), vectorised(steps, 1.5, 10.0))


@pytest.mark.parametrize("n", [1, 2])
def test_tiny_trajectories(n: int) -> None:
    steps = steps_of(walk_trajectory(n))
    np.testing.assert_array_equal(sample_steps(steps, 0.0, 0.0), np.arange(n))
