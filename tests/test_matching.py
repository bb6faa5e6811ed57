"""Pose correspondences across traversals (odoviz_server/curation/matching.py, docs/methods.md §3, Eq. 3.1).

``brute_force`` below is the reference implementation: all pairs, plain loops, written for clarity.
The property tests check that the indexed ``match_poses`` agrees with it on random trajectories.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odoviz_server.curation import matching
from odoviz_server.curation.matching import Matches, MatchParams, match_poses, match_traversals
from odoviz_server.curation.sampling import adaptive_sample
from odoviz_server.errors import ConfError
from odoviz_server.model.geo import EARTH_RADIUS_M, haversine_m, heading_difference_deg
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

RUN_1210 = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
RUN_1202 = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"


# -- building trajectories --------------------------------------------------------------------
def make(xy: list | np.ndarray, headings: list | np.ndarray | None = None, valid: list | np.ndarray | None = None,
         name: str = "a.txt", gps_origin: tuple[float, float] | None = None) -> Trajectory:
    """A trajectory with ground positions ``xy`` (N, 2) metres (east, north); with ``gps_origin``
    (lat, lon) also GPS fixes placed at those offsets (small-offset spherical approximation)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    n = len(xy)
    gps = None
    if gps_origin is not None:
        lat0, lon0 = gps_origin
        lat = lat0 + np.degrees(xy[:, 1] / EARTH_RADIUS_M)
        lon = lon0 + np.degrees(xy[:, 0] / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
        gps = np.column_stack([lat, (lon + 180.0) % 360.0 - 180.0, np.zeros(n)])
    meta = TrajectoryMeta(dataset="test", parser="test", parser_version="1", source_files=(f"/data/{name}",))
    return Trajectory(timestamps_s=np.arange(n, dtype=float), positions_xyz_m=np.column_stack([xy, np.zeros(n)]),
                      meta=meta, headings_deg=None if headings is None else np.asarray(headings, float),
                      gps_lla=gps, valid=None if valid is None else np.asarray(valid, bool))  # type: ignore[arg-type]


# -- the brute-force reference ----------------------------------------------------------------
def _distance(a: Trajectory, i: int, b: Trajectory, j: int) -> float:
    if a.gps_lla is not None and b.gps_lla is not None:
        return float(haversine_m(a.gps_lla[i, 0], a.gps_lla[i, 1], b.gps_lla[j, 0], b.gps_lla[j, 1]))
    return math.hypot(*(a.positions_xyz_m[i, :2] - b.positions_xyz_m[j, :2]))


def _dtheta(a: Trajectory, i: int, b: Trajectory, j: int) -> float:
    if a.headings_deg is None or b.headings_deg is None:
        return 0.0
    return abs(float(heading_difference_deg(a.headings_deg[i], b.headings_deg[j])))


def brute_beta_star(reference: Trajectory, pos: int, p: MatchParams) -> float:
    """β* by walking the reference's valid poses from ``pos`` until τ_βd metres are covered."""
    walk = [i for i in range(len(reference)) if reference.valid[i]]
    k = walk.index(pos)
    d_acc = theta_acc = 0.0
    while k + 1 < len(walk) and d_acc < p.tau_beta_d_m:
        d_acc += _distance(reference, walk[k], reference, walk[k + 1])
        theta_acc += _dtheta(reference, walk[k], reference, walk[k + 1])
        k += 1
    return p.beta * theta_acc / p.tau_beta_theta_deg if theta_acc > p.tau_beta_theta_deg else p.beta


def brute_force(reference: Trajectory, queries: np.ndarray, target: Trajectory, p: MatchParams) -> dict:
    """Eq. 3.1 over all pairs, then one-to-one (least loss, then first query, keeps a target pose)."""
    picks = {}  # query number -> (loss, target position, Δd, |Δθ|)
    beta = []
    for qn, i in enumerate(queries):
        beta.append(brute_beta_star(reference, i, p) if reference.valid[i] else math.nan)
        if not reference.valid[i]:
            continue
        best = None
        for j in range(len(target)):
            d = _distance(reference, i, target, j)
            if not target.valid[j] or d > p.radius_m:
                continue
            dth = _dtheta(reference, i, target, j)
            loss = p.alpha * d + beta[-1] * dth / 180.0
            if loss <= p.tau_loss and (best is None or loss < best[0]):
                best = (loss, j, d, dth)
        if best is not None:
            picks[qn] = best
    winners: dict[int, int] = {}
    for qn, (loss, j, _, _) in picks.items():
        if j not in winners or loss < picks[winners[j]][0]:
            winners[j] = qn
    out = {"matches": np.full(len(queries), -1), "loss": np.full(len(queries), math.nan),
           "delta_m": np.full(len(queries), math.nan), "delta_deg": np.full(len(queries), math.nan),
           "beta_star": np.array(beta, float)}
    for j, qn in winners.items():
        loss, _, d, dth = picks[qn]
        out["matches"][qn], out["loss"][qn], out["delta_m"][qn], out["delta_deg"][qn] = j, loss, d, dth
    return out


def ever_near(reference: Trajectory, queries: np.ndarray, target: Trajectory, radius: float) -> bool:
    return any(_distance(reference, i, target, j) <= radius for i in queries if reference.valid[i]
               for j in range(len(target)) if target.valid[j])


def assert_same(m: Matches, want: dict) -> None:
    np.testing.assert_array_equal(m.matches, want["matches"])
    for key in ("loss", "delta_m", "delta_deg", "beta_star"):
        np.testing.assert_allclose(getattr(m, key), want[key], rtol=1e-9, atol=1e-6, equal_nan=True, err_msg=key)


# -- property tests against the brute force ---------------------------------------------------
def random_walk(rng: np.random.Generator, n: int, step_m: float, turn_deg: float, start: np.ndarray,
                heading0: float) -> tuple[np.ndarray, np.ndarray]:
    """(n, 2) positions and (n,) headings of a walk whose heading drifts by up to ``turn_deg`` a step."""
    headings = np.mod(heading0 + np.cumsum(rng.uniform(-turn_deg, turn_deg, n)), 360.0)
    steps = rng.uniform(0, step_m, n)[:, None] * np.column_stack([np.sin(np.radians(headings)),
                                                                  np.cos(np.radians(headings))])
    return start + np.cumsum(steps, axis=0), headings


@st.composite
def scenarios(draw: st.DrawFn) -> tuple[Trajectory, np.ndarray, Trajectory, MatchParams]:
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    gps = draw(st.sampled_from([None, (51.76, -1.26), (-33.9, 151.2), (78.2, 15.6), (0.0, 179.9995)]))
    n_ref, n_tgt = draw(st.integers(1, 50)), draw(st.integers(1, 50))
    # "dense": many reference poses crowd few target poses, so their picks conflict.
    dense = draw(st.booleans())
    step = draw(st.sampled_from([0.5, 3.0, 15.0]))
    ref_xy, ref_h = random_walk(rng, n_ref, step / 4 if dense else step, draw(st.sampled_from([2.0, 30.0, 180.0])),
                                np.zeros(2), rng.uniform(0, 360))
    tgt_xy, tgt_h = random_walk(rng, n_tgt, step, 30.0, rng.normal(0, draw(st.sampled_from([2.0, 20.0, 300.0])), 2),
                                ref_h[0] + rng.normal(0, 20))
    if draw(st.booleans()):  # the target shares the reference's poses, jittered (a revisit)
        take = rng.integers(0, n_ref, n_tgt)
        tgt_xy, tgt_h = ref_xy[take] + rng.normal(0, 1.0, (n_tgt, 2)), ref_h[take] + rng.normal(0, 5, n_tgt)
    headings = draw(st.booleans())
    ref = make(ref_xy, ref_h if headings else None, rng.random(n_ref) > 0.15, name="ref.csv", gps_origin=gps)
    tgt = make(tgt_xy, np.mod(tgt_h, 360) if headings else None, rng.random(n_tgt) > 0.15, name="tgt.csv",
               gps_origin=gps)
    queries = np.sort(rng.choice(n_ref, draw(st.integers(0, n_ref)), replace=False))
    params = MatchParams(alpha=draw(st.sampled_from([0.0, 0.5, 1.0])), beta=draw(st.sampled_from([0.0, 12.0, 40.0])),
                         tau_loss=draw(st.sampled_from([0.0, 3.0, 10.0, 25.0, math.inf])),
                         tau_beta_d_m=draw(st.sampled_from([0.0, 5.0, 10.0, math.inf])),
                         tau_beta_theta_deg=draw(st.sampled_from([5.0, 15.0, math.inf])),
                         radius_m=draw(st.sampled_from([1.0, 8.0, 30.0])))
    return ref, queries, tgt, params


@settings(max_examples=300, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(scenarios(), st.sampled_from([1, 7, matching.PAIR_BUDGET]))
def test_match_poses_equals_brute_force(monkeypatch, scenario, budget):
    ref, queries, tgt, params = scenario
    monkeypatch.setattr(matching, "PAIR_BUDGET", budget)  # tiny budgets split the pairs over many chunks
    valid_queries = any(ref.valid[i] for i in queries)
    if not tgt.valid.any() and valid_queries:
        with pytest.raises(ConfError, match="no valid poses"):
            match_poses(ref, queries, tgt, params)
    elif valid_queries and not ever_near(ref, queries, tgt, params.radius_m):
        with pytest.raises(ConfError, match="never within"):
            match_poses(ref, queries, tgt, params)
    else:
        assert_same(match_poses(ref, queries, tgt, params), brute_force(ref, queries, tgt, params))


@settings(max_examples=100, deadline=None)
@given(scenarios())
def test_matches_are_one_to_one_and_within_the_limits(scenario):
    ref, queries, tgt, params = scenario
    try:
        m = match_poses(ref, queries, tgt, params)
    except ConfError:
        return
    hit = m.matched
    assert len(np.unique(m.matches[hit])) == hit.sum()
    assert (m.delta_m[hit] <= params.radius_m).all() and (m.loss[hit] <= params.tau_loss).all()
    assert tgt.valid[m.matches[hit]].all() and ref.valid[m.queries[hit]].all()
    assert np.isnan(m.loss[~hit]).all() and np.isnan(m.delta_m[~hit]).all()


# -- hand-checked cases (ground plane: exact distances) ----------------------------------------
def test_one_to_one_least_loss_wins_and_loser_gets_nothing():
    # Both queries pick target 0; query 0 (1 m) wins. Query 1 does not fall back to target 1 (3 m).
    ref = make([[1, 0], [2, 0]], [0, 0])
    tgt = make([[0, 0], [5, 0]], [0, 0])
    m = match_poses(ref, np.array([0, 1]), tgt)
    assert m.matches.tolist() == [0, -1] and m.delta_m[0] == 1.0 and math.isnan(m.delta_m[1])
    # Swapping the order of the queries changes nothing: the loss decides, not the order.
    m = match_poses(ref, np.array([1, 0]), tgt)
    assert m.matches.tolist() == [-1, 0]


def test_one_to_one_tie_goes_to_the_first_query():
    ref = make([[0, 3], [3, 0], [0, -3]], [0, 0, 0])
    tgt = make([[0, 0]], [0])
    assert match_poses(ref, np.array([2, 1, 0]), tgt).matches.tolist() == [0, -1, -1]
    assert match_poses(ref, np.array([1, 0, 2]), tgt).matches.tolist() == [0, -1, -1]


def test_candidate_tie_goes_to_the_lower_target_position():
    ref = make([[0, 0]], [0])
    tgt = make([[3, 0], [0, 4], [-3, 0], [0, 3]], [0, 0, 0, 0])
    m = match_poses(ref, np.array([0]), tgt)
    assert m.matches.tolist() == [0] and m.loss[0] == 3.0


@pytest.mark.parametrize(("distance", "kept"), [(30.0, True), (30.001, False)])
def test_radius_cut_off(distance, kept):
    # alpha = 0: the loss ignores distance, so only the 30 m radius can discard the candidate
    # (pose 0, 25 m away but facing the other way, has loss 12 > τ_loss).
    ref, tgt = make([[0, 0]], [0]), make([[0, 25], [0, distance]], [180, 0])
    m = match_poses(ref, np.array([0]), tgt, MatchParams(alpha=0.0))
    assert m.matches.tolist() == ([1] if kept else [-1])


def test_far_candidates_are_never_matched_even_with_unbounded_loss():
    ref, tgt = make([[0, 0]], [0]), make([[0, 29.0], [0, 31.0]], [0, 0])
    m = match_poses(ref, np.array([0]), tgt, MatchParams(tau_loss=math.inf, radius_m=30.0))
    assert m.matches.tolist() == [0] and m.loss[0] == 29.0


@pytest.mark.parametrize(("north", "heading", "kept"), [(10.0, 0.0, True), (10.001, 0.0, False),
                                                        (4.0, 90.0, True), (4.001, 90.0, False)])
def test_tau_loss_edge(north, heading, kept):
    # loss = 1·Δd + 12·|Δθ|/180: 10 + 0 and 4 + 12·90/180 are exactly τ_loss = 10 (kept: ≤).
    ref, tgt = make([[0, 0]], [0]), make([[0, north]], [heading])
    m = match_poses(ref, np.array([0]), tgt)
    assert m.matches.tolist() == ([0] if kept else [-1])
    if kept:
        assert m.loss[0] == 10.0 and m.delta_deg[0] == heading


def _corner_run(turn_at: int, turn_deg: float) -> Trajectory:
    """Poses every metre going east (heading 90°); the heading turns by ``turn_deg`` at pose ``turn_at``."""
    headings = np.where(np.arange(30) >= turn_at, 90.0 + turn_deg, 90.0)
    return make(np.column_stack([np.arange(30.0), np.zeros(30)]), headings)


def test_beta_star_near_a_corner_and_on_a_straight():
    p = MatchParams()
    straight, corner = _corner_run(100, 0.0), _corner_run(5, 90.0)
    assert match_poses(straight, np.array([3]), straight, p).beta_star[0] == 12.0
    # From pose 3 the next 10 m reach pose 13: the 90° turn at pose 5 counts, β* = 12·90/15 = 72.
    assert match_poses(corner, np.array([3]), corner, p).beta_star[0] == pytest.approx(72.0)
    # A candidate 1 m away and 30° off: 1 + 12·30/180 = 3 on the straight, 1 + 72·30/180 = 13 at the corner.
    cand = make([[3, 1]], [120.0])
    assert match_poses(straight.replace(headings_deg=np.full(30, 90.0)), np.array([3]), cand, p).loss[0] == 3.0
    assert match_poses(corner, np.array([3]), cand, p).matches.tolist() == [-1]


@pytest.mark.parametrize(("turn_at", "turn_deg", "beta_star"), [
    (13, 90.0, 72.0),   # the step into pose 13 ends the 10 m window: counted
    (14, 90.0, 12.0),   # one pose later: outside the window
    (5, 15.0, 12.0),    # θ_acc = τ_βθ exactly: β* = β (strictly greater needed)
    (5, 30.0, 24.0),
    (5, -30.0, 24.0),   # turning left counts the same (absolute change)
])
def test_theta_acc_window(turn_at, turn_deg, beta_star):
    run = _corner_run(turn_at, turn_deg)
    assert match_poses(run, np.array([3]), run).beta_star[0] == pytest.approx(beta_star)


def test_beta_star_skips_invalid_reference_poses_and_stops_at_the_end():
    run = _corner_run(27, 90.0)
    valid = np.ones(30, bool)
    valid[[5, 6]] = False
    run = run.replace(valid=valid)
    m = match_poses(run, np.array([25, 5, 29]), run)
    # From 25: poses 26..29 (4 m) include the turn; invalid 5: NaN; the last pose: θ_acc = 0.
    assert m.beta_star[0] == pytest.approx(72.0) and math.isnan(m.beta_star[1]) and m.beta_star[2] == 12.0


def test_heading_wraps_359_to_1():
    ref, tgt = make([[0, 0]], [359.0]), make([[0, 1]], [1.0])
    m = match_poses(ref, np.array([0]), tgt)
    assert m.delta_deg[0] == pytest.approx(2.0) and m.loss[0] == pytest.approx(1 + 12 * 2 / 180)


def test_without_headings_distance_alone_decides():
    ref, tgt = make([[0, 0]]), make([[0, 2], [0, 1]], [180.0, 180.0])
    m = match_poses(ref, np.array([0]), tgt)
    assert m.matches.tolist() == [1] and m.delta_deg[0] == 0.0 and m.loss[0] == 1.0


def test_invalid_poses_are_never_matched():
    ref = make([[0, 0], [10, 0]], [0, 0], valid=[False, True])
    tgt = make([[0, 0], [10, 0], [10, 2]], [0, 0, 0], valid=[True, False, True])
    m = match_poses(ref, np.array([0, 1]), tgt)
    assert m.matches.tolist() == [-1, 2] and m.delta_m[1] == 2.0 and math.isnan(m.beta_star[0])


def test_gps_distance_is_haversine():
    ref = make([[0, 0]], [0], gps_origin=(51.76, -1.26))
    tgt = ref.replace(gps_lla=np.array([[51.76 + 5e-5, -1.26, 0.0]]))
    m = match_poses(ref, np.array([0]), tgt)
    assert m.delta_m[0] == pytest.approx(float(haversine_m(51.76, -1.26, 51.76 + 5e-5, -1.26)), abs=1e-6)
    assert m.delta_m[0] == pytest.approx(EARTH_RADIUS_M * math.radians(5e-5), rel=1e-9)


@pytest.mark.parametrize("far_lons", [[0.0, 90.0], [0.0, 0.001, -0.001]])
def test_gps_matches_across_the_antimeridian_and_on_a_globe_wide_trajectory(far_lons):
    # The target pose lies 2 m east across the 180° meridian; far-away poses make the data span the
    # globe. With three at lon ≈ 0 the longitudes wrap about ≈ 0°, so the pair straddles the seam of
    # the projection and the index must search whole rows of latitude.
    ref = make([[0, 0]], [0], gps_origin=(10.0, 179.99999))
    lla = np.array([[10.0, -179.99999 + 1e-6, 0.0]] + [[10.0, lon, 0.0] for lon in far_lons])
    tgt = make(np.zeros((len(lla), 2)), np.zeros(len(lla)), gps_origin=(10.0, 0.0)).replace(gps_lla=lla)
    m = match_poses(ref, np.array([0]), tgt)
    want = float(haversine_m(10.0, 179.99999, 10.0, -179.99999 + 1e-6))
    assert m.matches.tolist() == [0] and m.delta_m[0] == pytest.approx(want, abs=1e-6) and want < 3


def test_never_overlapping_traversals_name_both_files():
    ref, tgt = make([[0, 0]], [0], name="run_a.csv"), make([[100, 0]], [0], name="run_b.csv")
    with pytest.raises(ConfError, match=r"run_a\.csv and run_b\.csv are never within 30 m of each other"):
        match_poses(ref, np.array([0]), tgt)
    # ...even when the loss would already exclude them (search radius τ_loss/α = 10 m < 30 m).
    with pytest.raises(ConfError, match="never within 50 m"):
        match_poses(ref, np.array([0]), tgt, MatchParams(radius_m=50.0))
    # Within 30 m but not within τ_loss: no error, just no match.
    m = match_poses(ref, np.array([0]), make([[20, 0]], [0]))
    assert m.matches.tolist() == [-1]


def test_same_basenames_are_told_apart_by_their_folders():
    ref = make([[0, 0]], [0], name="2014-12-10/gps/ins.csv")
    tgt = make([[100, 0]], [0], name="2014-12-02/gps/ins.csv")
    with pytest.raises(ConfError, match="2014-12-10/gps/ins.csv and 2014-12-02/gps/ins.csv"):
        match_poses(ref, np.array([0]), tgt)


def test_gps_on_one_side_only_is_an_error():
    with_gps, without = make([[0, 0]], [0], name="g.csv", gps_origin=(51.76, -1.26)), \
        make([[0, 0]], [0], name="e.csv")
    with pytest.raises(ConfError, match="GPS required but absent in e.csv"):
        match_poses(with_gps, np.array([0]), without)
    with pytest.raises(ConfError, match="GPS required but absent in e.csv"):
        match_poses(without, np.array([0]), with_gps)


def test_target_without_valid_poses_is_an_error():
    with pytest.raises(ConfError, match="no valid poses"):
        match_poses(make([[0, 0]], [0]), np.array([0]), make([[0, 0]], [0], valid=[False]))


def test_empty_and_all_invalid_queries_give_no_matches():
    ref, tgt = make([[0, 0], [1, 0]], [0, 0], valid=[False, False]), make([[500, 0]], [0])
    assert len(match_poses(ref, np.array([], np.int64), tgt)) == 0
    assert match_poses(ref, np.array([0, 1]), tgt).matches.tolist() == [-1, -1]


@pytest.mark.parametrize("queries", [np.array([[0]]), np.array([0.5]), np.array([0, 2]), np.array([-1])])
def test_bad_queries(queries):
    with pytest.raises(ConfError, match="quer"):
        match_poses(make([[0, 0], [1, 0]]), queries, make([[0, 0]]))


def test_ground_axes_select_the_plane():
    # KITTI-like: the ground plane is x-z; y (height) differs wildly and must be ignored.
    pos = np.array([[0.0, 50.0, 0.0], [0.0, -50.0, 3.0]])
    ref = make([[0, 0]], [0]).replace(positions_xyz_m=pos[:1])
    tgt = make([[0, 0]], [0]).replace(positions_xyz_m=pos[1:])
    assert match_poses(ref, np.array([0]), tgt, ground_axes=(0, 2)).delta_m[0] == 3.0


def test_match_traversals_equals_match_poses_per_target_and_reports_progress():
    ref = make([[0, 0], [5, 0], [10, 0]], [90, 90, 90])
    targets = [make([[0, 1], [10, 1]], [90, 90]), make([[5, 2]], [80])]
    seen: list[float] = []
    got = match_traversals(ref, np.array([0, 1, 2]), targets, progress=lambda f, _: seen.append(f))
    for m, t in zip(got, targets, strict=True):
        np.testing.assert_array_equal(m.matches, match_poses(ref, np.array([0, 1, 2]), t).matches)
    assert got[0].matches.tolist() == [0, -1, 1] and got[1].matches.tolist() == [-1, 0, -1]
    assert seen and seen[-1] == 1.0 and seen == sorted(seen)


def test_matches_are_read_only():
    m = match_poses(make([[0, 0]], [0]), np.array([0]), make([[0, 1]], [0]))
    assert m.matched.tolist() == [True]
    with pytest.raises(ValueError):
        m.matches[0] = 5


# -- parameters -------------------------------------------------------------------------------
def test_params_defaults_and_round_trip():
    p = MatchParams.from_dict(None)
    assert p == MatchParams() and p.to_dict() == {"alpha": 1.0, "beta": 12.0, "tau_loss": 10.0, "tau_beta_d_m": 10.0,
                                                  "tau_beta_theta_deg": 15.0, "radius_m": 30.0}
    q = MatchParams.from_dict({"beta": 6, "tau_loss": math.inf})
    assert q.beta == 6.0 and isinstance(q.beta, float) and MatchParams.from_dict(q.to_dict()) == q


@pytest.mark.parametrize(("values", "message"), [
    ({"gamma": 1.0}, "unknown parameter"), ({"alpha": -1.0}, "alpha must be a number >= 0"),
    ({"beta": math.nan}, "beta"), ({"tau_loss": "10"}, "tau_loss must be a number"),
    ({"radius_m": True}, "radius_m must be a number"), ({"radius_m": 0.0}, "radius_m must be a number > 0"),
    ({"radius_m": math.inf}, "finite"), ({"tau_beta_theta_deg": 0.0}, "> 0"), ({"alpha": math.inf}, "finite"),
    ({"tau_beta_d_m": -0.5}, "tau_beta_d_m"), ({"tau_loss": None}, "tau_loss"),
])
def test_bad_params(values, message):
    with pytest.raises(ConfError, match=message):
        MatchParams.from_dict(values)


def test_params_must_be_a_mapping():
    with pytest.raises(ConfError, match="mapping"):
        MatchParams.from_dict([("alpha", 1.0)])


def test_params_must_be_match_params():
    with pytest.raises(ConfError, match="MatchParams"):
        match_poses(make([[0, 0]]), np.array([0]), make([[0, 0]]), params={"alpha": 1.0})


# -- real data: two RobotCar traversals of one route -------------------------------------------
@pytest.fixture(scope="module")
def robotcar_runs(shared_data: Path) -> tuple[Trajectory, Trajectory]:
    """2014-12-10 (19,144 poses, 9.3 km) and the first 5,000 poses of 2014-12-02 (2.9 km) in one ENU frame."""
    from odoviz_server.registry import build_registry

    registry: Registry = build_registry(use_entry_points=False)
    parser = registry.parser("robotcar_ins")()
    a = parser.load(shared_data / RUN_1210, parser.resolve_conf({}))
    b = parser.load(shared_data / RUN_1202, parser.resolve_conf({"origin_lla": a.meta.origin_lla}))
    return a, b


def test_real_robotcar_runs_match(robotcar_runs):
    a, b = robotcar_runs
    queries = adaptive_sample(a, 12.0, 15.0)
    m = match_poses(a, queries, b)
    d = m.delta_m[m.matched]
    # Measured: 870 queries, 303 matched (12-02 covers only the first 2.9 km of the route; 381
    # queries lie within 30 m of it), Δd median 1.22 m, p90 3.55 m, max 8.45 m.
    assert len(queries) == 870 and 280 <= m.matched.sum() <= 330
    assert np.median(d) < 2.0 and np.percentile(d, 90) < 5.0 and d.max() <= 10.0
    assert len(np.unique(m.matches[m.matched])) == m.matched.sum()
    # The other way round every sampled pose of the shorter run finds its match.
    qb = adaptive_sample(b, 12.0, 15.0)
    mb = match_poses(b, qb, a)
    assert mb.matched.mean() > 0.95 and np.median(mb.delta_m[mb.matched]) < 2.0


def test_real_robotcar_runs_match_alike_in_enu_and_gps(robotcar_runs):
    a, b = robotcar_runs
    queries = adaptive_sample(a, 12.0, 15.0)
    by_gps = match_poses(a, queries, b)
    by_enu = match_poses(a.replace(gps_lla=None), queries, b.replace(gps_lla=None))
    # Positions come from the UTM columns (micrometres), GPS from the 6-decimal latitude/longitude
    # (a 0.11 x 0.07 m grid): the two agree to that grid, so a near-tie between neighbouring 50 Hz poses
    # (0.2 m apart) may go either way. Measured: 96 % identical, 99.7 % within one pose.
    assert (by_enu.matched == by_gps.matched).mean() > 0.99
    both = by_enu.matched & by_gps.matched
    assert (np.abs(by_enu.matches[both] - by_gps.matches[both]) <= 2).mean() > 0.99
    same = both & (by_enu.matches == by_gps.matches)
    assert same.sum() > 0.9 * both.sum()
    assert np.abs(by_enu.delta_m[same] - by_gps.delta_m[same]).max() < 0.15
