"""HTMap result files: the real OdoViz example set, byte-exact rewrites, forms, and broken copies."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap import results
from odoviz_server.htmap.results import (
    Loops,
    find_result_sets,
    load_result,
    read_img2loc,
    read_loops,
    read_times,
    write_loops,
    write_results,
)

N_REAL = 870


@pytest.fixture(scope="module")
def real(shared_data: Path) -> Path:
    return shared_data / "htmap" / "odoviz_htmap_results"


def hand_pairs_dense(path: Path) -> list[tuple[int, int]]:
    """Independent parse: split lines and tabs, int() every token."""
    lines = path.read_text().split("\n")
    assert lines[-1] == ""
    pairs = []
    for i, line in enumerate(lines[:-1]):
        fields = line.split("\t")
        assert fields[-1] == ""
        pairs += [(i, j) for j, v in enumerate(fields[:-1]) if int(v) == 1]
    return pairs


def hand_pairs_processed(path: Path) -> list[tuple[int, int]]:
    lines = path.read_text().split("\n")[:-1]
    return [(i, int(t)) for i, line in enumerate(lines) if line for t in line.split("\t")]


def pairs_of(loops: Loops) -> list[tuple[int, int]]:
    return list(zip(loops.query.tolist(), loops.match.tolist(), strict=True))


def test_real_set_is_found_with_every_kind(real: Path) -> None:
    sets = find_result_sets(real)
    assert list(sets) == [45]
    assert sorted(sets[45].files) == sorted(results.KINDS)
    assert sets[45].loadable and sets[45].loops_file == real / "htmap_loops_processed_45.txt"


def test_real_set_loads_like_a_hand_parse(real: Path) -> None:
    r = load_result(real, expected_images=N_REAL)
    hand_locs = [int(line.split("\t")[1]) for line in (real / "htmap_img2loc_45.txt").read_text().splitlines()]
    assert r.img2loc.dtype == np.int32 and r.img2loc.tolist() == hand_locs
    assert r.loops_form == "processed" and r.inliers == 45 and r.n_images == N_REAL
    assert pairs_of(r.loops) == hand_pairs_processed(real / "htmap_loops_processed_45.txt")
    assert r.loops.count == 21 and len(set(hand_locs)) == 84
    assert not r.img2loc.flags.writeable


def test_real_dense_file_equals_processed_and_points_back(real: Path) -> None:
    dense, form = read_loops(real / "htmap_loops_45.txt", expected_images=N_REAL)
    hand = hand_pairs_dense(real / "htmap_loops_45.txt")
    assert form == "dense" and pairs_of(dense) == hand
    assert hand == hand_pairs_processed(real / "htmap_loops_processed_45.txt")
    assert all(j < i for i, j in hand)  # the real data has no loop pointing forward
    assert all(i - j >= 300 for i, j in hand)  # disc_recent = 300 in that run


def test_rewrites_are_byte_exact(real: Path, tmp_path: Path) -> None:
    img2loc = read_img2loc(real / "htmap_img2loc_45.txt")
    loops, _ = read_loops(real / "htmap_loops_45.txt")
    lc = read_times(real / "htmap_lc_45.txt", "lc", N_REAL)
    dtimes = read_times(real / "htmap_dtimes_45.txt", "dtimes", N_REAL)
    assert [len(r) for r in lc].count(0) == 300 and len(dtimes[0]) == 3
    out = write_results(tmp_path, 45, img2loc, loops, loops_format="dense", lc_times=lc, dtimes=dtimes)
    assert sorted(out) == sorted(results.KINDS)
    for kind, path in out.items():
        assert path.read_bytes() == (real / path.name).read_bytes(), kind
    for kind in results.EMPTY_KINDS:
        assert out[kind].stat().st_size == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in real.iterdir())  # no temp left


def test_sparse_form_bytes_and_round_trip(tmp_path: Path) -> None:
    loops = Loops.from_rows([[], [], [0], [], [1, 0]])
    path = tmp_path / "htmap_loops_7.txt"
    write_loops(path, loops, "sparse")
    assert path.read_bytes() == b"\n\n0\t\n\n1\t0\t\n"
    back, form = read_loops(path, expected_images=5)
    assert form == "sparse" and back.rows() == [[], [], [0], [], [1, 0]]
    write_loops(path, loops, "processed")
    assert path.read_bytes() == b"\n\n0\n\n1\t0\n"
    assert read_loops(path)[1] == "processed"


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 25).flatmap(lambda n: st.tuples(
    st.just(n), st.lists(st.tuples(st.integers(1, max(n - 1, 1)), st.integers(0, 1000)),
                         max_size=30 if n > 1 else 0))), st.sampled_from(["dense", "sparse", "processed"]))
def test_round_trip_every_form(tmp_path_factory: pytest.TempPathFactory, case: tuple[int, list], form: str) -> None:
    n, raw = case
    rows: list[list[int]] = [[] for _ in range(n)]
    for i, r in raw:
        j = r % i
        if form != "dense" or j not in rows[i]:  # dense holds each pair once, in column order
            rows[i].append(j)
    if form == "dense":
        rows = [sorted(r) for r in rows]
    loops = Loops.from_rows(rows)
    name = "htmap_loops_processed_1.txt" if form == "processed" else "htmap_loops_1.txt"
    path = tmp_path_factory.mktemp("rt") / name
    write_loops(path, loops, form)
    back, got = read_loops(path, expected_images=n)
    assert got == form and back.rows() == rows


def test_dense_chunks_cross_line_boundaries(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    rows = [[] for _ in range(40)]
    rows[25], rows[39] = [3], [38]
    path = tmp_path / "htmap_loops_1.txt"
    write_loops(path, Loops.from_rows(rows), "dense")
    monkeypatch.setattr(results, "_CHUNK_BYTES", 200)  # 2 rows of 81 bytes per chunk
    assert read_loops(path)[0].rows() == rows
    lines = path.read_bytes().split(b"\n")
    lines[30] = lines[30][:-2]  # one field short, in a later chunk
    path.write_bytes(b"\n".join(lines))
    with pytest.raises(ParseError, match="has 39 fields, expected 40") as e:
        read_loops(path)
    assert e.value.line == 31


def test_one_image_and_blank_files(tmp_path: Path) -> None:
    one = tmp_path / "htmap_loops_1.txt"
    one.write_bytes(b"0\t\n")
    assert read_loops(one)[1] == "dense" and read_loops(one)[0].n_images == 1
    one.write_bytes(b"\n")
    assert read_loops(one)[1] == "sparse"
    blank = tmp_path / "htmap_loops_processed_1.txt"
    blank.write_bytes(b"\n\n\n")
    loops, form = read_loops(blank, expected_images=3)
    assert form == "processed" and loops.count == 0 and loops.n_images == 3


def test_missing_final_newline_and_crlf_are_accepted(tmp_path: Path) -> None:
    p = tmp_path / "htmap_img2loc_1.txt"
    p.write_bytes(b"0\t0\n1\t0\n2\t1")
    assert read_img2loc(p, expected_images=3).tolist() == [0, 0, 1]
    p.write_bytes(b"0\t0\r\n1\t1\r\n")
    assert read_img2loc(p).tolist() == [0, 1]
    d = tmp_path / "htmap_loops_1.txt"
    d.write_bytes(b"0\t0\t0\t\n0\t0\t0\t\n1\t0\t0\t")
    assert read_loops(d)[0].rows() == [[], [], [0]]
    d.write_bytes(b"0\t0\t\r\n1\t0\t\r\n")
    assert read_loops(d)[0].rows() == [[], [0]]


@pytest.mark.parametrize(("name", "body", "reason", "line"), [
    ("htmap_img2loc_1.txt", b"", "file is empty", None),
    ("htmap_img2loc_1.txt", b"0\t0\n1\tx\n", "not an integer", 2),
    ("htmap_img2loc_1.txt", b"0\t0\n2\t0\n", "expected image 1, found 2", 2),
    ("htmap_img2loc_1.txt", b"0\t0\n1 0\n", "found 1 fields", 2),
    ("htmap_img2loc_1.txt", b"0\t-1\n", "negative location", 1),
    ("htmap_loops_1.txt", b"", "file is empty", None),
    ("htmap_loops_1.txt", b"0\t0\t0\t\n0\t0\t\n0\t0\t0\t\n", "has 2 fields, expected 3", 2),
    ("htmap_loops_1.txt", b"0\t0\t\n2\t0\t\n", "must be 0 or 1", 2),
    ("htmap_loops_1.txt", b"0\t0\t\nx\t0\t\n", "not an integer", 2),
    ("htmap_loops_1.txt", b"0\t0\t\n0\t1\t\n", "loops must point back", 2),
    ("htmap_loops_1.txt", b"0\t0\t0\t\n0\t0\t0\t\n", "rows have 3 fields but the file has 2 lines", None),
    ("htmap_loops_1.txt", b"0\t0\t\n\n", "empty line in a dense", 2),
    ("htmap_loops_1.txt", b"5\t\n\n", "must be 0 or 1", 1),
    ("htmap_loops_1.txt", b"\n\n2\t\n", "loops must point back", 3),
    ("htmap_loops_1.txt", b"\n\n-1\t\n", "loops must point back", 3),
    ("htmap_loops_1.txt", b"\n\n0\t\n1\n", "mixes sparse lines", 4),
    ("htmap_loops_1.txt", b"\n\n0.5\t\n", "not an integer", 3),
    ("htmap_loops_processed_1.txt", b"\n\n0\t\t1\n", "not an integer", 3),
    ("htmap_loops_processed_1.txt", b"\n\n 1\n", "not an integer", 3),
    ("htmap_loops_processed_1.txt", b"\n\n+1\n", "not an integer", 3),
    ("htmap_img2loc_1.txt", b"0\t1_0\n", "not an integer", 1),
    ("htmap_lc_1.txt", b"1\t2\t3\t\n", "expected 0 or 4 or 5 fields, found 3", 1),
    ("htmap_lc_1.txt", b"\n1\t2\t3\t4\n", "followed by a tab", 2),
    ("htmap_dtimes_1.txt", b"1\t2\tx\t\n", "not a number", 1),
])
def test_broken_files_name_file_line_and_reason(tmp_path: Path, name: str, body: bytes, reason: str,
                                                 line: int | None) -> None:
    p = tmp_path / name
    p.write_bytes(body)
    kind = name.split("_")[1]
    read = {"img2loc": read_img2loc, "loops": lambda q: read_loops(q),
            "lc": lambda q: read_times(q, "lc"), "dtimes": lambda q: read_times(q, "dtimes")}[kind]
    with pytest.raises(ParseError, match=reason) as e:
        read(p)
    assert e.value.file == str(p) and e.value.line == line


def test_line_count_must_match_the_trajectory(real: Path) -> None:
    with pytest.raises(ParseError, match="870 lines .* trajectory has 869 sampled poses"):
        load_result(real, expected_images=869)
    with pytest.raises(ParseError, match="870 lines"):
        read_loops(real / "htmap_loops_45.txt", expected_images=871)
    with pytest.raises(ParseError, match="870 lines, but the trajectory has 435"):
        read_times(real / "htmap_dtimes_45.txt", "dtimes", 435)
    assert len(read_times(real / "htmap_lc_45.txt", "lc", 435)) == 870  # a batch sweep holds k·N rows


def test_load_result_choices_and_mismatch(real: Path, tmp_path: Path) -> None:
    for name in ("htmap_img2loc_45.txt", "htmap_loops_45.txt"):
        shutil.copy(real / name, tmp_path / name)
    assert load_result(tmp_path).loops_form == "dense"  # no processed file: the dense one
    (tmp_path / "htmap_img2loc_50.txt").write_bytes(b"0\t0\n1\t0\n")
    (tmp_path / "htmap_loops_50.txt").write_bytes(b"\n\n\n")
    with pytest.raises(ConfError, match=r"several runs \(inliers \[45, 50\]\)"):
        load_result(tmp_path)
    with pytest.raises(ParseError, match="3 images, but htmap_img2loc_50.txt has 2"):
        load_result(tmp_path, inliers=50)
    with pytest.raises(NotFoundError):
        load_result(tmp_path, inliers=60)
    with pytest.raises(NotFoundError):
        load_result(tmp_path / "nowhere")


def test_loops_type_checks_and_views() -> None:
    loops = Loops.from_pairs(np.array([4, 2, 4]), np.array([1, 0, 0]), 5)
    assert loops.rows() == [[], [], [0], [], [1, 0]] and loops.first().tolist() == [-1, -1, 0, -1, 1]
    assert loops.query.tolist() == [2, 4, 4] and loops.row(4).tolist() == [1, 0]
    assert loops == Loops.from_rows([[], [], [0], [], [1, 0]]) and loops != Loops.from_rows([[]] * 5)
    with pytest.raises(ConfError, match="must point back"):
        Loops.from_rows([[], [1]])
    with pytest.raises(ConfError):
        write_results(Path("unused"), 1, np.zeros(3, np.int32), loops)
    with pytest.raises(ConfError):
        write_results(Path("unused"), 1, np.zeros(5, np.int32), loops, loops_format="csv")
