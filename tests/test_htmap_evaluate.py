"""HTMap's PR protocol (docs/htmap_reference.md §4.2) against a literal loop implementation, and location
statistics."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError
from odoviz_server.htmap.evaluate import (
    continuity,
    evaluate_loops,
    fplc,
    location_sizes,
    location_stats,
    pr_counts,
    recall_at_100_precision,
    size_histogram,
)
from odoviz_server.htmap.groundtruth import read_gt_csv
from odoviz_server.htmap.loops import Loops
from odoviz_server.htmap.trace import read_trace, write_trace


def oracle(det: list[list[int]], gt: list[list[int]], m: int) -> tuple[int, int, int, int]:
    """The protocol written out row by row, as PR.m walks it."""
    n = len(gt)
    tp = fp = tn = fn = 0
    for i in range(n):
        if det[i]:
            c = det[i][0]
            window = range(max(c - m, 0), min(c + m + 1, n - 1) + 1)
            if any(j in window for j in gt[i]):
                tp += 1
            else:
                fp += 1
        elif gt[i]:
            fn += 1
        else:
            tn += 1
    return tp, fp, tn, fn


@pytest.fixture(scope="module")
def k00(shared_data: Path) -> Loops:
    return read_gt_csv(shared_data / "htmap" / "htmap_gt_loops" / "loops_k00.csv")


def shifted(gt: Loops, by: int, which: str = "first") -> Loops:
    """One detection per GT row: its first (or last) GT match moved by ``by``, clipped to stay < i."""
    rows = []
    for i, r in enumerate(gt.rows()):
        if r:
            c = (r[0] if which == "first" else r[-1]) + by
            rows.append([c] if 0 <= c < i else [])
        else:
            rows.append([])
    return Loops.from_rows(rows)


def test_perfect_detections_on_k00(k00: Loops) -> None:
    got = evaluate_loops(shifted(k00, 0), k00)
    assert got["precision"] == 1.0 and got["recall"] == 1.0 and got["fp"] == 0 and got["fn"] == 0
    assert got["tp"] == int(np.count_nonzero(np.diff(k00.indptr))) and got["margin"] == 10


def test_window_is_minus_m_to_plus_m_plus_one() -> None:
    # one GT match j = 50 for image 100; detections at c find it iff c - m <= 50 <= c + m + 1
    gt = Loops.from_rows([[] for _ in range(100)] + [[50]])
    for c, hit in ((39, True), (38, False), (60, True), (61, False), (50, True)):
        det = Loops.from_rows([[] for _ in range(100)] + [[c]])
        r = pr_counts(det, gt, margin=10)
        assert (r.tp, r.fp) == ((1, 0) if hit else (0, 1)), c


def test_shifts_on_real_gt(k00: Loops) -> None:
    # K00 reduced to one GT match per row, so a shift moves the window off it exactly:
    # c = j - (m + 1) still finds j (c + m + 1 = j), c = j - (m + 2) does not;
    # c = j + m finds it (c - m = j), c = j + m + 1 does not.
    single = Loops.from_rows([r[:1] for r in k00.rows()])
    for by, precision in ((-11, 1.0), (-12, 0.0), (10, 1.0), (11, 0.0)):
        det = shifted(single, by)
        got = pr_counts(det, single)
        assert got.precision == precision and got.tp + got.fp > 700, by
        assert (got.tp, got.fp, got.tn, got.fn) == oracle(det.rows(), single.rows(), 10)


def test_no_detections(k00: Loops) -> None:
    got = evaluate_loops(Loops.from_rows([[] for _ in range(k00.n_images)]), k00)
    assert got["recall"] == 0.0 and got["precision"] is None and got["tp"] == got["fp"] == 0


def test_unsorted_gt_rows() -> None:
    # a GT built by hand with an unsorted row: image 20 matches 19 and 5, 21 matches 0 and 2
    gt = Loops.from_rows([[]] * 20 + [[19, 5], [0, 2]])
    det = Loops.from_rows([[]] * 20 + [[19], [1]])
    got = pr_counts(det, gt, 0)
    assert (got.tp, got.fp) == (2, 0)


def test_nothing_to_find() -> None:
    gt = Loops.from_rows([[], [], []])
    r = pr_counts(Loops.from_rows([[], [], [0]]), gt)
    assert (r.tp, r.fp, r.tn, r.fn) == (0, 1, 2, 0) and math.isnan(r.recall) and r.precision == 0.0
    assert r.to_dict()["recall"] is None


@settings(max_examples=120, deadline=None)
@given(st.integers(1, 40).flatmap(lambda n: st.tuples(
    st.lists(st.lists(st.integers(0, 10**6), max_size=3), min_size=n, max_size=n),
    st.lists(st.lists(st.integers(0, 10**6), max_size=5), min_size=n, max_size=n))), st.integers(0, 6))
def test_against_the_literal_oracle(case: tuple[list[list[int]], list[list[int]]], m: int) -> None:
    raw_det, raw_gt = case
    det = [[x % i for x in r] if i else [] for i, r in enumerate(raw_det)]
    gt = [sorted({x % i for x in r}) if i else [] for i, r in enumerate(raw_gt)]
    got = pr_counts(Loops.from_rows(det), Loops.from_rows(gt), m)
    assert (got.tp, got.fp, got.tn, got.fn) == oracle(det, gt, m)


def test_recall_at_100_precision_over_a_sweep(k00: Loops) -> None:
    perfect = shifted(k00, 0)
    half = Loops.from_rows([r if i % 2 else [] for i, r in enumerate(perfect.rows())])
    wrong = Loops.from_rows([[0] if r else [] for r in k00.rows()])
    none = Loops.from_rows([[] for _ in range(k00.n_images)])
    got = recall_at_100_precision({45: half, 60: wrong, 75: none}, k00)
    assert got["run"] == 45 and 0.4 < got["recall_at_100_precision"] < 0.6 and got["best"]["run"] == 45
    assert [r["run"] for r in got["runs"]] == [45, 60, 75] and got["runs"][2]["precision"] is None
    assert recall_at_100_precision({45: half, 50: perfect}, k00)["recall_at_100_precision"] == 1.0
    nothing = recall_at_100_precision({60: wrong, 75: none}, k00)
    assert nothing["recall_at_100_precision"] == 0.0 and nothing["run"] is None and nothing["best"]["run"] == 60


def test_bad_parameters(k00: Loops) -> None:
    with pytest.raises(ConfError, match="cover 3 images but the ground truth 4541"):
        pr_counts(Loops.from_rows([[], [], []]), k00)
    for bad in (-1, 1.5, True):
        with pytest.raises(ConfError):
            pr_counts(k00, k00, bad)  # type: ignore[arg-type]
    with pytest.raises(ConfError):
        recall_at_100_precision({}, k00)
    with pytest.raises(ConfError):
        continuity(np.zeros(3, np.int64), 0)
    with pytest.raises(ConfError):
        location_sizes(np.array([0.5]))


def test_location_statistics() -> None:
    img2loc = np.array([0, 0, 0, 1, 2, 2, 0, 0, 4, 4, 4, 4, 4, 4, 4, 4, 4, 4, 4, 4], np.int32)
    loops = Loops.from_rows([[] for _ in range(6)] + [[1], [0, 1]] + [[] for _ in range(12)])
    s = location_stats(img2loc, loops, t_ci=3, bins=4)
    assert s["n_locations"] == 4 and s["max_location_id"] == 4  # id 3 never occurs
    assert s["location_ids"] == [0, 1, 2, 4] and s["images_per_location"] == [5, 1, 2, 12]
    assert s["continuity"] == 0.5 and s["continuity_lower_is_better"] and s["t_ci"] == 3
    assert s["loop_count"] == 3 and s["images_with_loops"] == 2
    assert s["histogram"] == {"edges": [1, 4, 7, 10, 13], "counts": [2, 1, 0, 1]}
    assert sum(size_histogram(np.array([1, 1, 40]), 20)["counts"]) == 3
    assert continuity(np.zeros(0, np.int64)) != continuity(np.zeros(0, np.int64))  # NaN without locations


# -- FPLC and distinctiveness (docs/htmap_reference.md §4.3) -------------------------------------
def trace(i: int, filter_size: int, active: int, llc_ids: list[int]) -> dict[str, Any]:
    """A mapper trace line with only what FPLC reads filled in meaningfully."""
    return {"image": i, "filter_size": filter_size, "active": active, "llc_ids": llc_ids,
            "llc_sim": [1.0] * len(llc_ids), "candidate": None, "posterior": None, "matches": None,
            "inliers": None, "loop": False, "new_location": False, "location": 0}


#: images 0-1 in location 0, 2-3 in location 1, 4-5 in location 2
IMG2LOC = np.array([0, 0, 1, 1, 2, 2], np.int32)
TRACES = [trace(0, 0, 0, []), trace(1, 0, 0, []), trace(2, 0, 1, [1]), trace(3, 0, 1, [1]),
          trace(4, 2, 1, [0, 1]), trace(5, 3, 2, [0, 1, 2])]


def test_fplc_by_hand() -> None:
    gt = Loops.from_rows([[], [], [], [], [0], []])
    r = fplc(TRACES, IMG2LOC, gt, margin=0)
    # image 4: location 0 holds its GT match 0, location 1 is active (left out) -> 0;
    # image 5: no GT match, so locations 0 and 1 are false (2 is active) -> 2
    assert r.per_query.tolist() == [0, 0, 0, 0, 0, 2] and r.queries.tolist() == [False] * 4 + [True] * 2
    assert (r.total, r.n_queries, r.mean, r.distinctiveness) == (2, 2, 1.0, 1.0)
    a = fplc(TRACES, IMG2LOC, gt, margin=0, include_active=True)
    # the active locations now count: location 1 (images 2, 3) for image 4, location 2 (image 4) for image 5
    assert a.per_query.tolist() == [0, 0, 0, 0, 1, 3] and a.mean == 2.0 and a.distinctiveness == 0.5
    d = a.to_dict()
    assert d["fplc_total"] == 4 and d["fplc_queries"] == 2 and d["distinctiveness"] == 0.5 and d["include_active"]
    assert d["definition"] == "to confirm against the thesis"


def test_fplc_margin_and_members_before_the_query() -> None:
    gt = Loops.from_rows([[], [], [], [], [], [2]])
    assert fplc(TRACES, IMG2LOC, gt, margin=1).per_query[5] == 0  # 1 (location 0) and 2 (location 1) are near 2
    assert fplc(TRACES, IMG2LOC, gt, margin=0).per_query[5] == 1  # only location 1 holds image 2
    # image 4 with GT match 3 and margin 2: the window reaches images 4-5 of location 2, but they are not
    # older than the query, so location 2 (a candidate here) is still a false one
    traces = [*TRACES[:4], trace(4, 2, 0, [1, 2]), TRACES[5]]
    gt4 = Loops.from_rows([[], [], [], [], [3], []])
    assert fplc(traces, IMG2LOC, gt4, margin=2).per_query[4] == 1


def test_fplc_extremes_and_errors(tmp_path: Path) -> None:
    perfect = fplc(TRACES, IMG2LOC, Loops.from_rows([[], [], [], [], [0], [1, 2]]), margin=0)
    assert perfect.total == 0 and perfect.distinctiveness == math.inf
    assert perfect.to_dict()["distinctiveness"] is None and perfect.to_dict()["distinctiveness_infinite"]
    none = fplc(TRACES[:2], IMG2LOC[:2], Loops.from_rows([[], []]))
    assert none.n_queries == 0 and math.isnan(none.mean) and none.to_dict()["fplc_mean"] is None
    with pytest.raises(ConfError, match="one trace per image"):
        fplc(TRACES[:5], IMG2LOC, Loops.from_rows([[]] * 6))
    with pytest.raises(ConfError):
        fplc(TRACES, IMG2LOC, Loops.from_rows([[]] * 6), margin=-1)
    # the same from a trace file written and read back
    path = tmp_path / "htmap_trace_45.jsonl"
    write_trace(path, TRACES)
    gt = Loops.from_rows([[], [], [], [], [0], []])
    assert fplc(read_trace(path), IMG2LOC, gt, 0).per_query.tolist() == fplc(TRACES, IMG2LOC, gt, 0).per_query.tolist()


def fplc_oracle(traces: list[dict[str, Any]], img2loc: list[int], gt: list[list[int]], m: int,
                include_active: bool) -> list[int]:
    """FPLC written out literally: per query, each candidate's members checked against each GT match."""
    out = []
    for i, t in enumerate(traces):
        cands = set(t["llc_ids"])
        if not include_active:
            cands.discard(t["active"])
        bad = 0
        for loc in cands if t["filter_size"] else ():
            members = [k for k in range(i) if img2loc[k] == loc]
            if not any(abs(k - j) <= m for k in members for j in gt[i]):
                bad += 1
        out.append(bad)
    return out


@settings(max_examples=80, deadline=None)
@given(st.data())
def test_fplc_against_a_literal_oracle(data: st.DataObject) -> None:
    n = data.draw(st.integers(1, 30))
    img2loc = data.draw(st.lists(st.integers(0, 5), min_size=n, max_size=n))
    gt = [sorted(set(data.draw(st.lists(st.integers(0, max(i - 1, 0)), max_size=4)))) if i else [] for i in range(n)]
    traces = [trace(i, data.draw(st.integers(0, 3)), data.draw(st.integers(0, 5)),
                    sorted(set(data.draw(st.lists(st.integers(0, 5), max_size=4))))) for i in range(n)]
    m = data.draw(st.integers(0, 4))
    include = data.draw(st.booleans())
    got = fplc(traces, np.array(img2loc), Loops.from_rows(gt), m, include)
    assert got.per_query.tolist() == fplc_oracle(traces, img2loc, gt, m, include)
