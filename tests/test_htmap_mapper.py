"""The mapper (docs/htmap_reference.md §1.4) on a small synthetic route that revisits its first part.

Global descriptors are a smooth function of the position plus noise; each place has landmarks with
their own binary descriptors, seen (with a few flipped bits) from 2 places either side; the stand-in
verifier counts close descriptor pairs, so revisits verify and distinct places never do.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.htmap.binary_index import knn2_hamming
from odoviz_server.htmap.htmap_params import HTMapParams
from odoviz_server.htmap.mapper import HTMapper, MappingCancelled, run_mapping, run_sweep
from odoviz_server.htmap.records import ImageRecord
from odoviz_server.htmap.results import load_result, read_times, result_path
from odoviz_server.htmap.trace import read_trace, trace_path

N_FIRST, N_AGAIN, OFFSET = 150, 120, 10  # images 150..269 revisit places 10..129
PARAMS = HTMapParams(disc_recent=30, loc_max_images=15, t_nn=1.2, t_inliers=25, t_llc=0.6)


def route(seed: int = 0, per_landmark: int = 12, view: int = 2) -> tuple[list[ImageRecord], np.ndarray]:
    rng = np.random.default_rng(seed)
    xs = np.concatenate([np.arange(N_FIRST), np.arange(N_AGAIN) + OFFSET]).astype(float)
    landmarks = rng.integers(0, 256, (N_FIRST + 2 * view, per_landmark, 32), dtype=np.uint8)
    w = rng.normal(size=(6, 32))
    recs = []
    for i, x in enumerate(xs):
        f = np.array([np.sin(x / 9), np.cos(x / 9), np.sin(x / 23), np.cos(x / 23), np.sin(x / 5), np.cos(x / 5)])
        g = np.tanh(f @ w) + 0.02 * rng.normal(size=32)
        seen = np.arange(int(x), int(x) + 2 * view + 1)
        desc = landmarks[seen].reshape(-1, 32).copy()
        noise = rng.integers(0, 256, desc.shape, dtype=np.uint8)
        for _ in range(3):
            noise &= rng.integers(0, 256, desc.shape, dtype=np.uint8)  # ~1/16 of the bits flip
        desc ^= noise
        xy = (rng.random((len(desc), 2)) * 100).astype(np.float32)
        recs.append(ImageRecord(i, f"{i:06d}.png", g, xy, np.ones(len(desc), np.float32), desc, (0.001, 0.002, 0.003)))
    return recs, xs


def shared_rows(query: ImageRecord, cand: ImageRecord, ratio: float = 0.8) -> int:
    """Stand-in verifier: query descriptors within 40 bits of one of the candidate's."""
    if len(cand.desc) < 2 or len(query.desc) == 0:
        return 0
    _, d = knn2_hamming(query.desc, cand.desc)
    return int(np.count_nonzero(d[:, 0] <= 40))


def l2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sqrt(((a - b) ** 2).sum(axis=1))


@pytest.fixture(scope="module")
def data() -> tuple[list[ImageRecord], np.ndarray]:
    return route()


@pytest.fixture(scope="module")
def mapped(data: tuple[list[ImageRecord], np.ndarray]):  # type: ignore[no-untyped-def]
    return run_mapping(data[0], PARAMS, distance=l2, verifier=shared_rows)


def test_finds_the_revisits_and_no_false_loops(mapped, data) -> None:  # type: ignore[no-untyped-def]
    xs = data[1]
    q, m = mapped.loops.query, mapped.loops.match
    assert len(q) >= 0.7 * N_AGAIN
    assert (q >= N_FIRST).all()  # the first pass never closes a loop
    assert np.abs(xs[q] - xs[m]).max() <= 2  # every loop is at the same place
    assert np.diff(mapped.loops.indptr).max() == 1
    # a loop joins the matched image's location
    np.testing.assert_array_equal(mapped.img2loc[q], mapped.img2loc[m])
    assert 5 < mapped.n_locations < 100


def test_disc_recent_and_lc_field_counts(mapped) -> None:  # type: ignore[no-untyped-def]
    p = PARAMS
    assert (mapped.loops.query - mapped.loops.match >= p.disc_recent).all()
    counts = [len(r) for r in mapped.lc_times]
    assert counts[:p.disc_recent] == [0] * p.disc_recent
    assert counts[p.disc_recent:p.disc_recent + p.min_hyp] == [4] * p.min_hyp  # filter of 1..20 elements
    assert set(counts[p.disc_recent + p.min_hyp:]) == {5}
    assert [t["filter_size"] for t in mapped.traces[:p.disc_recent + 2]] == [0] * p.disc_recent + [1, 2]
    assert all(t["candidate"] is None or t["candidate"] <= t["image"] - p.disc_recent for t in mapped.traces)
    assert mapped.dtimes == [(0.001, 0.002, 0.003)] * len(mapped.img2loc)


def test_trace_holds_the_decisions(mapped) -> None:  # type: ignore[no-untyped-def]
    for t in mapped.traces:
        assert t["active"] in t["llc_ids"] or t["filter_size"] == 0
        assert all(0.0 <= s <= 1.0 for s in t["llc_sim"])
        assert t["loop"] == (t["inliers"] is not None and t["inliers"] > PARAMS.t_inliers)
        assert not (t["loop"] and t["new_location"])
    loops = {t["image"]: t["candidate"] for t in mapped.traces if t["loop"]}
    assert loops == dict(zip(mapped.loops.query.tolist(), mapped.loops.match.tolist(), strict=True))
    news = [t["image"] for t in mapped.traces if t["new_location"]]
    assert len(news) == mapped.n_locations - 1


def test_location_size_cap_without_loops(data) -> None:  # type: ignore[no-untyped-def]
    p = PARAMS.replace(t_nn=1e9, loc_max_images=10)
    r = run_mapping(data[0], p, distance=l2, verifier=lambda q, c, ratio: 0)
    sizes = np.bincount(r.img2loc)
    # a new location starts once the active one holds *more than* loc_max_images images
    assert sizes[:-1].tolist() == [11] * (len(sizes) - 1) and sizes[-1] <= 11
    assert r.loops.count == 0


def test_deterministic_and_fixed_mode(data, mapped) -> None:  # type: ignore[no-untyped-def]
    again = run_mapping(data[0], PARAMS, distance=l2, verifier=shared_rows)
    np.testing.assert_array_equal(again.img2loc, mapped.img2loc)
    assert again.loops == mapped.loops and again.edges == mapped.edges
    strip = [{k: v for k, v in t.items()} for t in again.traces]
    assert strip == mapped.traces
    fixed = run_mapping(data[0], PARAMS.replace(filter_mode="fixed"), distance=l2, verifier=shared_rows)
    assert fixed.loops.count >= 0.7 * N_AGAIN
    assert np.abs(data[1][fixed.loops.query] - data[1][fixed.loops.match]).max() <= 2


def test_write_and_read_back(mapped, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    files = mapped.write(tmp_path)
    assert {"img2loc", "loops", "loops_processed", "lc", "dtimes", "trace"} <= set(files)
    back = load_result(tmp_path, expected_images=len(mapped.img2loc))
    np.testing.assert_array_equal(back.img2loc, mapped.img2loc)
    assert back.loops == mapped.loops and back.inliers == PARAMS.t_inliers
    lc = read_times(result_path(tmp_path, "lc", PARAMS.t_inliers), "lc", len(mapped.img2loc))
    assert [len(r) for r in lc] == [len(r) for r in mapped.lc_times]
    assert read_trace(trace_path(tmp_path, PARAMS.t_inliers))[-1]["location"] == mapped.img2loc[-1]
    mapped.write(tmp_path / "dense", loops_format="dense")
    assert load_result(tmp_path / "dense").loops == mapped.loops


def test_sweep_shares_verifications_and_monotone_loops(data) -> None:  # type: ignore[no-untyped-def]
    calls = []

    def counting(q: ImageRecord, c: ImageRecord, ratio: float) -> int:
        calls.append((q.image_id, c.image_id))
        return shared_rows(q, c, ratio)

    seen = []
    runs = run_sweep(data[0], [25, 40, 1000], PARAMS, distance=l2, verifier=counting,
                     progress=lambda done, total: seen.append((done, total)))
    counts = [runs[v].loops.count for v in (25, 40, 1000)]
    assert counts[0] >= counts[1] and counts[2] == 0 and counts[0] > 0
    assert runs[40].params.t_inliers == 40
    assert len(calls) == len(set(calls))  # each pair verified once over the sweep
    assert seen[-1] == (3 * len(data[0]), 3 * len(data[0]))
    with pytest.raises(ConfError):
        run_sweep(data[0], [], PARAMS, distance=l2, verifier=counting)


def test_load_record_progress_cancel_and_errors(data) -> None:  # type: ignore[no-untyped-def]
    recs = data[0]
    loaded = []

    def load(i: int) -> ImageRecord:
        loaded.append(i)
        return recs[i]

    class Dist:
        def distances(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
            return l2(a, b)

    mapper = HTMapper(PARAMS, Dist(), shared_rows, load_record=load)
    for r in recs[:200]:
        mapper.process(r)
    assert loaded and not mapper.records
    seen: list[tuple[int, int | None]] = []
    run_mapping(iter(recs[:50]), PARAMS, distance=l2, verifier=shared_rows, progress=lambda k, n: seen.append((k, n)))
    assert seen[-1] == (50, None)
    with pytest.raises(MappingCancelled, match="after 3 images"):
        ticks = iter(range(100))
        run_mapping(recs, PARAMS, distance=l2, verifier=shared_rows, cancel=lambda: next(ticks) >= 3)
    with pytest.raises(ConfError, match="sequence order"):
        run_mapping([recs[1]], PARAMS, distance=l2, verifier=shared_rows)
    with pytest.raises(ConfError, match="no verifier"):
        run_mapping(recs, PARAMS, distance=l2)
    bad = ImageRecord(1, "x", np.zeros(5))
    with pytest.raises(ConfError, match="5 values"):
        run_mapping([recs[0], bad], PARAMS, distance=l2, verifier=shared_rows)


def test_global_likelihood_without_verification(data) -> None:  # type: ignore[no-untyped-def]
    recs = [ImageRecord(r.image_id, r.name, r.gdesc) for r in data[0]]  # no local features
    p = PARAMS.replace(verification=False, image_likelihood="global", t_loop=0.05)
    r = run_mapping(recs, p, distance=l2)
    assert r.loops.count > 0 and (r.loops.query - r.loops.match >= p.disc_recent).all()
    assert all(t["inliers"] is None for t in r.traces)
    assert all(t["loop"] == (t["posterior"] is not None and t["posterior"] > 0.05) for t in r.traces)


def test_equal_location_distances_select_everything() -> None:
    """The max == min guard: every location gets similarity 1 (the C++ would divide 0 by 0)."""
    g = np.ones(4)
    recs = [ImageRecord(i, str(i), g) for i in range(40)]
    p = PARAMS.replace(loc_max_images=3, disc_recent=2, verification=False, image_likelihood="global")
    r = run_mapping(recs, p, distance=l2)
    last = r.traces[-1]
    assert last["llc_sim"] == [1.0] * r.n_locations and len(last["llc_ids"]) == r.n_locations
