"""Ground-truth loops: the real CSVs against the real .mat matrices, and broken inputs."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io
import scipy.sparse

from odoviz_server.errors import ParseError
from odoviz_server.htmap import groundtruth
from odoviz_server.htmap.groundtruth import read_ground_truth, read_gt_csv, read_gt_mat
from odoviz_server.htmap.loops import Loops

# csv name, mat name, N, GT pairs in the .mat
SETS = [("k00", "KITTI00", 4541, 3938), ("k05", "KITTI05", 2761, 6738), ("k06", "KITTI06", 1101, 1197),
        ("sl", "StLucia", 21815, 1_204_063), ("cc", "CC", 1237, None)]


def pair_set(loops: Loops) -> set[tuple[int, int]]:
    return set(zip(loops.query.tolist(), loops.match.tolist(), strict=True))


def scipy_pairs(path: Path) -> set[tuple[int, int]]:
    """Independent read: the whole matrix through scipy, np.nonzero."""
    rows, cols = np.nonzero(scipy.io.loadmat(path)["truth"])
    return set(zip(rows.tolist(), cols.tolist(), strict=True))


@pytest.fixture(scope="module")
def gt_dir(shared_data: Path) -> Path:
    return shared_data / "htmap"


@pytest.mark.parametrize(("csv", "mat", "n", "pairs"), SETS)
def test_csv_equals_mat(gt_dir: Path, csv: str, mat: str, n: int, pairs: int | None) -> None:
    c = read_gt_csv(gt_dir / "htmap_gt_loops" / f"loops_{csv}.csv")
    m = read_gt_mat(gt_dir / "emiliofidalgo_gtruths" / f"groundtruth_{mat}.mat")
    assert c.n_images == m.n_images == n
    for loops in (c, m):  # rows sorted, strictly earlier images
        assert np.all(loops.indices < loops.query)
        assert all(np.all(np.diff(loops.row(i)) > 0) for i in range(0, n, 97))
    if pairs is not None:
        assert m.count == pairs
        assert np.array_equal(c.indptr, m.indptr) and np.array_equal(c.indices, m.indices)
    else:  # City Centre: the .mat plus 100 hand-added pairs
        assert pair_set(m) < pair_set(c) and c.count == m.count + 100


@pytest.mark.parametrize("mat", ["CC", "KITTI00", "KITTI06", "NC"])
def test_streaming_mat_reader_equals_scipy(gt_dir: Path, mat: str) -> None:
    path = gt_dir / "emiliofidalgo_gtruths" / f"groundtruth_{mat}.mat"
    assert pair_set(read_gt_mat(path)) == scipy_pairs(path)


def test_new_college_has_1073_images(gt_dir: Path) -> None:
    assert read_ground_truth(gt_dir / "emiliofidalgo_gtruths" / "groundtruth_NC.mat").n_images == 1073


@pytest.mark.parametrize("layout", ["uncompressed", "double", "sparse", "second_variable", "small_pieces"])
def test_other_mat_layouts(tmp_path: Path, layout: str, monkeypatch: pytest.MonkeyPatch) -> None:
    truth = np.zeros((9, 9), np.uint8)
    truth[[3, 5, 8, 8], [0, 1, 2, 7]] = 1
    want = {(3, 0), (5, 1), (8, 2), (8, 7)}
    value: object = truth
    if layout == "double":
        value = truth.astype(np.float64)
    elif layout == "sparse":
        value = scipy.sparse.csc_matrix(truth.astype(np.float64))
    elif layout == "small_pieces":
        monkeypatch.setattr(groundtruth, "_PIECE", 5)  # several pieces, unaligned to 8-byte words
    variables = {"other": np.ones((2, 3)), "truth": value} if layout == "second_variable" else {"truth": value}
    path = tmp_path / "gt.mat"
    scipy.io.savemat(path, variables, do_compression=layout != "uncompressed")
    assert pair_set(read_gt_mat(path)) == want


def test_broken_mat_files(tmp_path: Path) -> None:
    p = tmp_path / "gt.mat"
    scipy.io.savemat(p, {"truth": np.triu(np.ones((4, 4), np.uint8))}, do_compression=True)
    with pytest.raises(ParseError, match="strictly lower-triangular"):
        read_gt_mat(p)
    scipy.io.savemat(p, {"truth": np.zeros((3, 4), np.uint8)}, do_compression=True)
    with pytest.raises(ParseError, match="square matrix"):
        read_gt_mat(p)
    scipy.io.savemat(p, {"other": np.zeros((3, 3), np.uint8)}, do_compression=True)
    with pytest.raises(ParseError, match="no variable 'truth'"):
        read_gt_mat(p)
    scipy.io.savemat(p, {"truth": np.tril(np.ones((300, 300), np.uint8), -1)}, do_compression=True)
    p.write_bytes(p.read_bytes()[:-40])
    with pytest.raises(ParseError, match="corrupt MAT file"):
        read_gt_mat(p)
    p.write_bytes(b"hello")
    with pytest.raises(ParseError, match="not a MAT file"):
        read_gt_mat(p)
    with pytest.raises(ParseError, match="loops_\\*.csv or a groundtruth_\\*.mat"):
        read_ground_truth(tmp_path / "gt.txt")


HEAD = "# comment\n# \nimg,index,loops\n"


def test_csv_spec_ranges_and_comments(tmp_path: Path) -> None:
    p = tmp_path / "loops_x.csv"
    p.write_text(HEAD + "a.jpg,0,\nb.jpg,1,0\r\nc,d.jpg,2,\n\nd.jpg,3,0:1\ne.jpg,4,3;0:1\n")
    g = read_gt_csv(p)
    assert g.rows() == [[], [0], [], [0, 1], [0, 1, 3]]


@pytest.mark.parametrize(("body", "reason", "line"), [
    ("a.jpg,0,\n", "expected the header", 1),
    ("# only comments\n", "no header", None),
    (HEAD, "no data rows", None),
    (HEAD + "a.jpg,0,\nb.jpg,2,\n", "expected index 1, found 2", 5),
    (HEAD + "a.jpg,x,\n", "not an integer", 4),
    (HEAD + "a.jpg\n", "expected 3 fields", 4),
    (HEAD + "a,0,\nb,1,\nc,2,1:0\n", "runs backwards", 6),
    (HEAD + "a,0,\nb,1,\nc,2,0:1:1\n", "must be 'a:b' or 'a'", 6),
    (HEAD + "a,0,\nb,1,\nc,2,x\n", "must be 'a:b' or 'a'", 6),
    (HEAD + "a,0,\nb,1,\nc,2,0:2\n", "must be earlier images", 6),
    (HEAD + "a,0,\nb,1,-1\n", "must be earlier images", 5),
    (HEAD + "a,0,\nb,1,0;;0\n", "must be 'a:b' or 'a'", 5),
])
def test_malformed_csv_names_the_line(tmp_path: Path, body: str, reason: str, line: int | None) -> None:
    p = tmp_path / "loops_x.csv"
    p.write_text(body)
    with pytest.raises(ParseError, match=reason) as e:
        read_gt_csv(p)
    assert e.value.line == line and e.value.file == str(p)
