"""Locations, location classes and the online batch sampler (odoviz_server/curation/locations.py,
docs/methods.md §4)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.curation.locations import (
    BatchSampler,
    Item,
    LocationClass,
    LocationClasses,
    build_location_classes,
    discretise,
    max_separated,
    triplet_counts,
)
from odoviz_server.errors import ConfError
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

META = TrajectoryMeta(dataset="test", parser="test", parser_version="1")


def _traj(x: list[float], headings: list[float] | None = None, valid: list[bool] | None = None) -> Trajectory:
    """Poses along the x axis (no GPS: ground-plane distances)."""
    n = len(x)
    pos = np.zeros((n, 3))
    pos[:, 0] = x
    return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=pos, meta=META,
                      headings_deg=None if headings is None else np.array(headings, float),
                      valid=None if valid is None else np.array(valid))


def _loop(steps_m: list[float], steps_deg: list[float], d_loc: float, th_loc: float) -> list[int]:
    """docs/methods.md §4 written as the plain walk, for comparison."""
    ids, cur, d_acc, th_acc = [0], 0, 0.0, 0.0
    for dm, dd in zip(steps_m, steps_deg, strict=True):
        d_acc, th_acc = d_acc + dm, th_acc + dd
        if d_acc > d_loc or th_acc > th_loc:
            cur, d_acc, th_acc = cur + 1, 0.0, 0.0
        ids.append(cur)
    return ids


# -- discretise --------------------------------------------------------------------------------------
def test_distance_threshold_is_strict_by_hand() -> None:
    # From pose 0: 0.5, 1.0 (not > 1: same location), 1.5 (> 1: new); from 1.5: 2.6 is 1.1 away (new).
    ids = discretise(_traj([0, 0.5, 1.0, 1.5, 2.6, 2.7]), d_loc_m=1.0, theta_loc_deg=math.inf)
    assert ids.tolist() == [0, 0, 0, 1, 2, 2]
    assert ids.dtype == np.int64


def test_heading_threshold_wraps_and_is_strict_by_hand() -> None:
    # Heading steps 10, 5 (15 is not > 15), 0, 30 (20 -> 350 across north).
    t = _traj([0.0] * 5, headings=[0, 10, 15, 15, 345])
    assert discretise(t, d_loc_m=1.0, theta_loc_deg=15.0).tolist() == [0, 0, 0, 0, 1]
    t = _traj([0.0] * 5, headings=[0, 10, 20, 20, 350])
    assert discretise(t, d_loc_m=1.0, theta_loc_deg=15.0).tolist() == [0, 0, 1, 1, 2]


def test_invalid_poses_are_minus_one_and_skipped() -> None:
    t = _traj([0, 0.6, 99.0, 1.2, 1.8], valid=[True, True, False, True, True])
    # The invalid pose is not walked: the steps are 0.6, 0.6, 0.6.
    assert discretise(t, 1.0, math.inf).tolist() == [0, 0, -1, 1, 1]


def test_edge_cases() -> None:
    assert discretise(_traj([]), 1.0).tolist() == []
    assert discretise(_traj([3.0]), 1.0).tolist() == [0]
    # Zero threshold: every pose that moves starts a location, a pose that does not stays.
    assert discretise(_traj([0, 1, 1, 2]), 0.0, math.inf).tolist() == [0, 1, 1, 2]
    assert discretise(_traj([0, 5, 10]), math.inf, math.inf).tolist() == [0, 0, 0]


@pytest.mark.parametrize("bad", [-1.0, math.nan, "1", None, True])
def test_bad_thresholds_raise_conf_error(bad: object) -> None:
    with pytest.raises(ConfError, match="d_loc_m"):
        discretise(_traj([0, 1]), d_loc_m=bad)  # type: ignore[arg-type]
    with pytest.raises(ConfError, match="theta_loc_deg"):
        discretise(_traj([0, 1]), theta_loc_deg=bad)  # type: ignore[arg-type]


@settings(max_examples=150, deadline=None)
@given(steps=st.lists(st.tuples(st.integers(0, 4), st.integers(-40, 40)), max_size=60),
       d_loc=st.integers(0, 8), th_loc=st.integers(0, 60))
def test_matches_the_plain_walk(steps: list[tuple[int, int]], d_loc: int, th_loc: int) -> None:
    # Integer steps: prefix-sum differences equal the running sums exactly.
    x = np.concatenate([[0], np.cumsum([s for s, _ in steps])]).tolist()
    h = np.mod(np.concatenate([[0], np.cumsum([a for _, a in steps])]), 360).tolist()
    ids = discretise(_traj(x, h), float(d_loc), float(th_loc))
    assert ids.tolist() == _loop([s for s, _ in steps], [abs(a) for _, a in steps], d_loc, th_loc)


def test_real_robotcar_run(registry: Registry, shared_data: Path) -> None:
    t = registry.parser("robotcar_ins")().load(shared_data / "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv", {})
    ids = discretise(t, 1.0, 15.0)
    assert ids.min() == 0 and np.all(np.diff(ids) >= 0)
    n = int(ids.max()) + 1
    # No location spans much more than d_loc; count at least the path length over ~1.x m.
    from odoviz_server.model.geo import path_length_m
    assert n >= path_length_m(gps_lla=t.gps_lla) / 2.0
    coarse = discretise(t, 5.0, math.inf)
    assert coarse.max() < ids.max()


# -- classes -----------------------------------------------------------------------------------------
def _matches(queries: list[int], matched: list[int]) -> SimpleNamespace:
    return SimpleNamespace(queries=np.array(queries, np.int64), matches=np.array(matched, np.int64))


def test_classes_by_hand() -> None:
    ids = np.array([0, 0, 1, 2, -1, 3, 4])  # 5 locations, pose 4 invalid
    target_a = _matches([0, 1, 2, 3, 5, 6], [10, -1, 11, 12, 13, -1])
    target_b = _matches([3, 6], [7, 8])
    lc = build_location_classes(ids, [target_a, target_b], lambda t, p: f"t{t}/{p}.png", g_plus=2)
    assert len(lc) == 3 and lc.n_locations == 5 and lc.n_traversals == 3 and lc.g_plus == 2
    assert [c.locations for c in lc] == [(0, 1), (2, 3), (4,)]
    assert [(i.traversal, i.pose, i.location) for i in lc[0].items] == [(0, 0, 0), (0, 1, 0), (1, 10, 0),
                                                                         (0, 2, 1), (1, 11, 1)]
    assert [(i.traversal, i.pose, i.location) for i in lc[1].items] == [(0, 3, 2), (1, 12, 2), (2, 7, 2),
                                                                         (0, 5, 3), (1, 13, 3)]
    assert lc[2].items == (Item(0, 6, 4, "t0/6.png"), Item(2, 8, 4, "t2/8.png"))
    assert lc.sizes().tolist() == [5, 5, 2]
    assert lc[0].items[2].image == "t1/10.png"


def test_classes_without_image_function_and_bad_matches() -> None:
    lc = build_location_classes(np.array([0, 1]), [])
    assert [i.image for c in lc for i in c.items] == [None, None]
    with pytest.raises(ConfError, match="target 0"):
        build_location_classes(np.array([0, 1]), [_matches([5], [0])])
    with pytest.raises(ConfError, match="g_plus"):
        build_location_classes(np.array([0, 1]), [], g_plus=0)


# -- batch sampler -----------------------------------------------------------------------------------
def _classes(sizes: list[int]) -> LocationClasses:
    return LocationClasses(
        tuple(LocationClass(c, (c,), tuple(Item(0, 100 * c + k, c, f"{c}/{k}") for k in range(n)))
              for c, n in enumerate(sizes)), g_plus=1, n_locations=len(sizes), n_traversals=1)


def _check_epoch(sampler: BatchSampler, epoch: int) -> list:
    batches = sampler.batches(epoch)
    scheduled = []
    for b in batches:
        cls = b.classes.tolist()
        assert all(abs(a - c) > sampler.g_minus for i, a in enumerate(cls) for c in cls[i + 1:])
        assert len(set(b.items)) == len(b.items)  # without replacement, no class twice
        assert b.labels.tolist() == np.repeat(b.classes, sampler.n_s).tolist()
        assert all(sampler.classes[int(c)].items[int(i)] == it
                   for c, i, it in zip(b.labels, b.item_indices, b.items, strict=True))
        scheduled += b.classes[b.scheduled].tolist()
    assert sorted(scheduled) == sampler.eligible.tolist()  # every eligible class once per epoch
    return batches


def test_methods_example_b30_two_positives_27_negatives() -> None:
    sampler = BatchSampler(_classes([5] * 200), L=10, n_s=3, g_minus=5, seed=1)
    assert sampler.batch_size == 30
    batches = _check_epoch(sampler, 0)
    assert len(sampler) == len(batches) >= 20
    for b in batches:
        assert len(b) == 30 and len(b.classes) == 10
        pos, neg = triplet_counts(b.labels)
        assert set(pos.tolist()) == {2} and set(neg.tolist()) == {27}
        assert int((pos * neg)[0]) == 54  # valid triplets per anchor


def test_small_classes_are_skipped() -> None:
    sizes = [5, 2, 5, 1, 5, 5, 5, 5, 5, 5, 5, 5, 5, 5]
    sampler = BatchSampler(_classes(sizes), L=3, n_s=3, g_minus=1)
    assert sampler.skipped.tolist() == [1, 3]
    batches = _check_epoch(sampler, 0)
    assert all(not ({1, 3} & set(b.classes.tolist())) for b in batches)


def test_late_batches_are_topped_up_with_fillers() -> None:
    sampler = BatchSampler(_classes([3] * 40), L=4, n_s=2, g_minus=3)
    fillers = 0
    for epoch in range(5):
        for b in _check_epoch(sampler, epoch):
            assert len(b.classes) == 4 and b.scheduled[0]
            fillers += int((~b.scheduled).sum())
    assert fillers > 0  # 40 classes, 3 apart: the last classes of an epoch tend to be neighbours


def test_deterministic_per_seed_and_epoch() -> None:
    def key(s: BatchSampler) -> list:
        return [b.items for b in s]

    a, b = (BatchSampler(_classes([6] * 80), L=5, n_s=3, g_minus=2, seed=7) for _ in range(2))
    assert key(a) == key(b)
    a.set_epoch(1)
    assert key(a) != key(b)
    b.set_epoch(1)
    assert key(a) == key(b)
    assert key(BatchSampler(_classes([6] * 80), L=5, n_s=3, g_minus=2, seed=8)) != key(a)


@pytest.mark.parametrize("kwargs, field", [
    ({"L": 1}, "L"), ({"L": 2.0}, "L"), ({"L": True}, "L"), ({"n_s": 1}, "n_s"), ({"n_s": "3"}, "n_s"),
    ({"g_minus": -1}, "g_minus"), ({"g_minus": math.nan}, "g_minus"), ({"seed": 1.5}, "seed"),
])
def test_bad_parameters_raise_conf_error(kwargs: dict, field: str) -> None:
    with pytest.raises(ConfError, match=field):
        BatchSampler(_classes([5] * 100), **kwargs)
    with pytest.raises(ConfError, match="epoch"):
        BatchSampler(_classes([5] * 100)).set_epoch(-1)


def test_infeasible_separation_raises_conf_error() -> None:
    # 30 classes with g_minus = 5: at most 5 are pairwise > 5 apart (0, 6, 12, 18, 24).
    assert max_separated(np.arange(30), 5) == 5
    with pytest.raises(ConfError, match="only 5 of 30"):
        BatchSampler(_classes([5] * 30), L=10, n_s=3, g_minus=5)


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(0, 6), min_size=1, max_size=80), L=st.integers(2, 6),
       n_s=st.integers(2, 4), g_minus=st.integers(0, 4), seed=st.integers(0, 2**32), epoch=st.integers(0, 3))
def test_sampler_properties(sizes: list[int], L: int, n_s: int, g_minus: int, seed: int, epoch: int) -> None:  # noqa: N803
    classes = _classes(sizes)
    eligible = np.flatnonzero(np.array(sizes) >= n_s)
    if max_separated(eligible, g_minus) < L:
        with pytest.raises(ConfError):
            BatchSampler(classes, L, n_s, g_minus, seed)
        return
    sampler = BatchSampler(classes, L, n_s, g_minus, seed)
    for b in _check_epoch(sampler, epoch):
        assert all(len(sampler.classes[int(c)]) >= n_s for c in b.classes)
        assert len(b) == n_s * len(b.classes) <= n_s * L
