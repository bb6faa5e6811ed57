"""Readers of the original top-k format (real files, broken copies) and of descriptor files."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import NotFoundError, ParseError
from odoviz_server.review.descriptors import load_descriptors
from odoviz_server.review.readers import (
    anchor_top_k,
    check_epoch_images,
    epoch_number,
    find_epochs,
    image_path,
    load_epoch,
    load_image_index,
    ranked,
)

EMBEDDINGS = "oxford_robotcar/odoviz_robotcar_embeddings"
EPOCHS = [50, 1490, 2560, 3650, 4000, 5440, 6520]


@pytest.fixture(scope="module")
def folder(shared_data: Path) -> Path:
    return shared_data / EMBEDDINGS


@pytest.fixture()
def arrays(folder: Path) -> dict[str, np.ndarray]:
    with np.load(folder / "distances_0050.npz") as z:
        return {k: z[k] for k in z.files}


def write(tmp_path: Path, arrays: dict[str, np.ndarray], name: str = "distances_0007.npz") -> Path:
    path = tmp_path / name
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


# -- real files -----------------------------------------------------------------------------------
def test_real_epochs(folder: Path) -> None:
    paths = find_epochs(folder)
    assert [epoch_number(p) for p in paths] == EPOCHS
    index = load_image_index(folder / "data.json")
    assert len(index) == 276 and sorted(index) == list(range(276))
    assert sum(len(v) for v in index.values()) == 8186
    assert {p.split("/")[1] for v in index.values() for p in v} == {
        "2014-12-09-13-21-02", "2014-12-10-18-10-50", "2015-05-19-14-06-38"}
    for p in paths:
        e = load_epoch(p)
        assert e.size == 100 and e.labels.dtype == np.int64 and e.distances.dtype == np.float32
        assert e.top_k.shape == (100, 100, 2) and not e.labels.flags.writeable
        # 5 location labels × 20 slots; some images drawn twice (65 distinct per batch)
        assert np.unique(e.labels[:, 0], return_counts=True)[1].tolist() == [20] * 5
        assert len({tuple(r) for r in e.labels.tolist()}) == 65
        # symmetric to float32 rounding (≤ 2 ulp), exactly 0 on the diagonal
        assert np.abs(e.distances - e.distances.T).max() <= 2.4e-7 and not np.diag(e.distances).any()
        # top_k row i = labels ordered by distances[i] (stable): the anchor itself first
        order = np.argsort(e.distances, axis=1, kind="stable")
        assert np.array_equal(e.top_k, e.labels[order])
        check_epoch_images(e, index)  # every (label, index) names an image in data.json


def test_ranked_excludes_only_the_anchor_slot(folder: Path) -> None:
    e = load_epoch(folder / "distances_6520.npz")
    pairs, dist = ranked(e)
    assert pairs.shape == (100, 99, 2) and dist.shape == (100, 99)
    for i in range(e.size):
        others = [j for j in np.argsort(e.distances[i], kind="stable") if j != i]
        assert np.array_equal(pairs[i], e.labels[others])
        assert np.array_equal(dist[i], e.distances[i, others])
    # a twin slot showing the anchor's image is a separate sample: it stays, at distance > 0
    twins = (e.labels[:, None, :] == e.labels[None, :, :]).all(axis=2).sum(axis=1) > 1
    assert twins.any()
    i = int(np.flatnonzero(twins)[0])
    assert ((pairs[i] == e.labels[i]).all(axis=1)).sum() == 1


def test_ranked_without_twins(folder: Path) -> None:
    e = load_epoch(folder / "distances_2560.npz")
    pairs, dist = ranked(e, keep_twins=False)
    for i in range(e.size):
        same = (e.labels == e.labels[i]).all(axis=1)
        others = [j for j in np.argsort(e.distances[i], kind="stable") if not same[j]]
        n = len(others)
        assert np.array_equal(pairs[i, :n], e.labels[others]) and (pairs[i, n:] == -1).all()
        assert np.array_equal(dist[i, :n], e.distances[i, others]) and np.isinf(dist[i, n:]).all()
    index = load_image_index(folder / "data.json")
    twin = int(np.flatnonzero((pairs == -1).any(axis=(1, 2)))[0])
    assert len(anchor_top_k(e, index, twin, 1000, keep_twins=False)) == 98


def test_anchor_top_k_items(folder: Path) -> None:
    e = load_epoch(folder / "distances_0050.npz")
    index = load_image_index(folder / "data.json")
    items = anchor_top_k(e, index, 0, 5)
    assert [i.rank for i in items] == [1, 2, 3, 4, 5]
    assert (items[0].label, items[0].image) == (256, 27) and items[0].is_match
    assert items[0].path == index[256][27]
    assert items[2].label == 273 and not items[2].is_match
    assert [i.distance for i in items] == sorted(i.distance for i in items)
    assert len(anchor_top_k(e, index, 0, 1000)) == 99
    with pytest.raises(NotFoundError):
        anchor_top_k(e, index, 100, 5)


def test_image_path(folder: Path) -> None:
    index = load_image_index(folder / "data.json")
    assert image_path(index, 0, 0) == "oxford_robotcar/2014-12-10-18-10-50/stereo/centre/1418235094251394.jpg"
    for label, image in [(999, 0), (0, len(index[0])), (0, -1)]:
        with pytest.raises(NotFoundError):
            image_path(index, label, image)


def test_check_epoch_images_names_the_missing_image(folder: Path) -> None:
    e = load_epoch(folder / "distances_0050.npz")
    with pytest.raises(ParseError, match="label 256 image 14") as info:
        check_epoch_images(e, {256: ("a.jpg",)})
    assert info.value.field == "labels" and info.value.file.endswith("distances_0050.npz")


# -- broken copies --------------------------------------------------------------------------------
def test_a_copy_loads(tmp_path: Path, arrays: dict[str, np.ndarray]) -> None:
    assert load_epoch(write(tmp_path, arrays)).epoch == 7


@pytest.mark.parametrize("key, change, field", [
    ("labels", lambda a: a[:, :1], "labels"),
    ("labels", lambda a: a.astype(np.float32), "labels"),
    ("labels", lambda a: a[:99], "distances"),  # inconsistent B: found where it shows first
    ("labels", lambda a: a - 300, "labels"),
    ("distances", lambda a: a[:99, :99], "distances"),
    ("distances", lambda a: a.astype(np.int32), "distances"),
    ("distances", lambda a: np.where(np.eye(100, dtype=bool), np.nan, a), "distances"),
    ("distances", lambda a: np.where(np.eye(100, dtype=bool), -1.0, a), "distances"),
    ("top_k", lambda a: a[:, :50], "top_k"),
    ("top_k", lambda a: a[..., ::-1], "top_k"),  # (index, label): not a reordering of labels
    ("top_k", lambda a: a.astype(np.float64), "top_k"),
])
def test_broken_arrays_name_the_file_and_key(tmp_path: Path, arrays: dict[str, np.ndarray], key: str,
                                             change, field: str) -> None:  # type: ignore[no-untyped-def]
    arrays[key] = change(arrays[key])
    path = write(tmp_path, arrays)
    with pytest.raises(ParseError) as info:
        load_epoch(path)
    assert info.value.file == str(path) and info.value.field == field


@pytest.mark.parametrize("key", ["labels", "distances", "top_k"])
def test_missing_key(tmp_path: Path, arrays: dict[str, np.ndarray], key: str) -> None:
    del arrays[key]
    with pytest.raises(ParseError, match="missing array") as info:
        load_epoch(write(tmp_path, arrays))
    assert info.value.field == key


def test_truncated_and_foreign_files(tmp_path: Path, folder: Path) -> None:
    raw = (folder / "distances_0050.npz").read_bytes()
    cases = {"distances_1.npz": raw[: len(raw) // 2], "distances_2.npz": b"not a zip",
             "distances_3.npz": b""}
    buf = io.BytesIO()
    np.save(buf, np.zeros(3))
    cases["distances_4.npz"] = buf.getvalue()  # a .npy under an .npz name
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(ParseError):
            load_epoch(tmp_path / name)
    # a zip whose member is cut short: the archive opens, the array does not
    bad = tmp_path / "distances_5.npz"
    with zipfile.ZipFile(bad, "w") as z, np.load(folder / "distances_0050.npz") as src:
        for k in src.files:
            b = io.BytesIO()
            np.save(b, src[k])
            z.writestr(f"{k}.npy", b.getvalue()[:-100] if k == "distances" else b.getvalue())
    with pytest.raises(ParseError) as info:
        load_epoch(bad)
    assert info.value.field == "distances"


def test_pickled_objects_are_refused(tmp_path: Path, arrays: dict[str, np.ndarray]) -> None:
    arrays["labels"] = np.array([object()] * 3, dtype=object)
    path = tmp_path / "distances_8.npz"
    np.savez(path, **arrays)  # type: ignore[arg-type]
    with pytest.raises(ParseError):
        load_epoch(path)


def test_file_names(tmp_path: Path) -> None:
    with pytest.raises(ParseError):
        epoch_number(Path("distances.npz"))
    for name in ["distances_1000.npz", "distances_900.npz", "distances_0050.npz", "other.npz", "distances_x.npz"]:
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in find_epochs(tmp_path)] == [
        "distances_0050.npz", "distances_900.npz", "distances_1000.npz"]  # by number, not by name
    (tmp_path / "distances_50.npz").write_bytes(b"")
    with pytest.raises(ParseError, match="epoch 50"):
        find_epochs(tmp_path)
    with pytest.raises(NotFoundError):
        find_epochs(tmp_path / "nope")
    with pytest.raises(NotFoundError):
        load_epoch(tmp_path / "distances_77.npz")


# -- data.json ------------------------------------------------------------------------------------
@pytest.mark.parametrize("text, match", [
    ('{"0": ["a.jpg"],\n "1": [}', "invalid JSON"),
    ('["a.jpg"]', "JSON object"),
    ('{"zero": ["a.jpg"]}', "location label"),
    ('{"0": "a.jpg"}', "list of image path"),
    ('{"0": ["a.jpg", 3]}', "list of image path"),
    ('{"info": {}}', "no location labels"),
])
def test_bad_data_json(tmp_path: Path, text: str, match: str) -> None:
    path = tmp_path / "data.json"
    path.write_text(text)
    with pytest.raises(ParseError, match=match) as info:
        load_image_index(path)
    assert info.value.file == str(path)
    if match == "invalid JSON":
        assert info.value.line == 2


def test_data_json_not_utf8_or_missing(tmp_path: Path) -> None:
    (tmp_path / "data.json").write_bytes(b'{"0": ["\xff"]}')
    with pytest.raises(ParseError, match="UTF-8"):
        load_image_index(tmp_path / "data.json")
    with pytest.raises(NotFoundError):
        load_image_index(tmp_path / "missing.json")


# -- (b) descriptors ------------------------------------------------------------------------------
def test_descriptors_npy_and_npz(tmp_path: Path) -> None:
    x = np.arange(12, dtype=np.float32).reshape(4, 3)
    np.save(tmp_path / "a.npy", x)
    d = load_descriptors(tmp_path / "a.npy")
    assert np.array_equal(d.descriptors, x) and d.paths is None and d.positions is None
    np.savez(tmp_path / "b.npz", descriptors=x.astype(np.float16), paths=np.array(["p0", "p1", "p2", "p3"]),
             positions=np.zeros((4, 2), np.int32))
    d = load_descriptors(tmp_path / "b.npz")
    assert d.descriptors.dtype == np.float32 and d.paths == ("p0", "p1", "p2", "p3")
    assert d.positions is not None and d.positions.dtype == np.float64 and d.positions.shape == (4, 2)
    np.savez(tmp_path / "c.npz", feats=x)  # a single array may have any name
    assert load_descriptors(tmp_path / "c.npz").descriptors.shape == (4, 3)
    np.savez(tmp_path / "d.npz", q=x, db=x * 2, names=np.array([b"a", b"b", b"c", b"d"]))
    d = load_descriptors(tmp_path / "d.npz", key="db", paths_key="names")
    assert d.descriptors[1, 0] == 6 and d.paths == ("a", "b", "c", "d")


@pytest.mark.parametrize("arrays, kw, field", [
    ({"x": np.zeros((2, 2)), "y": np.zeros((2, 2))}, {}, "descriptors"),  # which one?
    ({"descriptors": np.zeros((2, 2), np.int32)}, {}, "descriptors"),
    ({"descriptors": np.zeros(4)}, {}, "descriptors"),
    ({"descriptors": np.zeros((0, 4))}, {}, "descriptors"),
    ({"descriptors": np.array([[0.0, np.inf]])}, {}, "descriptors"),
    ({"descriptors": np.zeros((2, 2)), "paths": np.array(["a"])}, {}, "paths"),
    ({"descriptors": np.zeros((2, 2)), "paths": np.zeros(2)}, {}, "paths"),
    ({"descriptors": np.zeros((2, 2)), "positions": np.zeros((2, 4))}, {}, "positions"),
    ({"descriptors": np.zeros((2, 2)), "positions": np.array([[0, 1], [np.nan, 2]])}, {}, "positions"),
    ({"descriptors": np.zeros((2, 2))}, {"key": "db"}, "db"),
])
def test_bad_descriptor_files(tmp_path: Path, arrays: dict, kw: dict, field: str) -> None:
    np.savez(tmp_path / "x.npz", **arrays)
    with pytest.raises(ParseError) as info:
        load_descriptors(tmp_path / "x.npz", **kw)
    assert info.value.field == field and info.value.file == str(tmp_path / "x.npz")


def test_truncated_descriptor_file(tmp_path: Path) -> None:
    np.save(tmp_path / "a.npy", np.zeros((100, 8)))
    raw = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "a.npy").write_bytes(raw[:-50])
    with pytest.raises(ParseError):
        load_descriptors(tmp_path / "a.npy")
    with pytest.raises(NotFoundError):
        load_descriptors(tmp_path / "none.npy")
