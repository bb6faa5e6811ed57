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


# -- the disk cache entry ------------------------------------------------------------------------
def full_trajectory(n: int = 40) -> Trajectory:
    from odoviz_server.model.trajectory import PointCloud

    rng = np.random.default_rng(3)
    us = 1418235050000000 + np.arange(n, dtype=np.int64) * 62500
    q = rng.normal(size=(n, 4))
    return Trajectory(timestamps_s=us / 1e6, timestamps_us=us, positions_xyz_m=rng.normal(size=(n, 3)),
                      orientations_wxyz=q / np.linalg.norm(q, axis=1, keepdims=True),
                      headings_deg=rng.uniform(0, 360, n), gps_lla=rng.normal(size=(n, 3)),
                      valid=rng.random(n) < 0.9, indices=np.arange(n) * 2,
                      images={"stereo_centre": np.array([f"stereo/centre/{u}.png" for u in us]),
                              "cam é/ü": np.array([f"é{i}.jpg" if i % 3 else "" for i in range(n)])},
                      point_cloud=PointCloud(rng.normal(size=(7, 3)), rng.integers(0, 255, (7, 3))),
                      meta=TrajectoryMeta(dataset="d", parser="p", parser_version="1", notes=("ü",)))


def assert_same_trajectory(a: Trajectory, b: Trajectory) -> None:
    for name in ("timestamps_s", "timestamps_us", "positions_xyz_m", "orientations_wxyz", "headings_deg", "gps_lla",
                 "valid", "indices"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and np.array_equal(x, y), name
    assert list(a.images) == list(b.images)
    for cam in a.images:
        assert a.images[cam].dtype == b.images[cam].dtype and np.array_equal(a.images[cam], b.images[cam])
    assert a.point_cloud is not None and b.point_cloud is not None
    np.testing.assert_array_equal(a.point_cloud.xyz_m, b.point_cloud.xyz_m)
    np.testing.assert_array_equal(a.point_cloud.rgb, b.point_cloud.rgb)
    assert a.meta == b.meta


def test_cache_entry_round_trips_as_aligned_read_only_views(tmp_path) -> None:
    from odoviz_server.model.cache_entry import read_entry, write_entry

    t = full_trajectory()
    write_entry(tmp_path / "k.npz", "k", t, {"answer": [42]})
    back, summary = read_entry(tmp_path / "k.npz", "k")
    assert summary == {"answer": [42]}
    assert_same_trajectory(t, back)
    for a in (back.timestamps_s, back.positions_xyz_m, back.images["stereo_centre"], back.orientations_wxyz):
        assert not a.flags.writeable and a.ctypes.data % 64 == 0  # views into the mapped file, aligned
    with np.load(tmp_path / "k.npz") as plain:  # still an ordinary .npz
        np.testing.assert_array_equal(plain["positions_xyz_m"], t.positions_xyz_m)
        np.testing.assert_array_equal(plain["image_0"], t.images["stereo_centre"])


def test_every_flipped_bit_of_arrays_and_meta_is_caught(tmp_path) -> None:
    """Arrays, their headers and padding are summed, the meta (JSON) is CRC-checked: a flip in any
    of them makes read_entry raise (the store then rebuilds the entry). Only the meta's own local
    header and the zip directory after it are left to zipfile's structural checks."""
    from odoviz_server.model.cache_entry import read_entry, write_entry

    entry = tmp_path / "k.npz"
    write_entry(entry, "k", full_trajectory(), {})
    blob = entry.read_bytes()
    meta_header = blob.index(b"__meta__.npy") - 30
    meta_data = meta_header + 30 + len("__meta__.npy")
    directory = blob.index(b"PK\x01\x02")
    positions = [*range(0, meta_header, max(1, meta_header // 301)), *range(meta_data, directory, 7)]
    missed = []
    for at in positions:
        for bit in (0, 7):
            damaged = bytearray(blob)
            damaged[at] ^= 1 << bit
            entry.write_bytes(bytes(damaged))
            try:
                read_entry(entry, "k")
                missed.append((at, bit))
            except Exception:  # noqa: BLE001 - any failure is a refusal; the store catches them all
                pass
    assert missed == []


def test_an_entry_of_another_format_or_key_is_refused(tmp_path) -> None:
    from odoviz_server.errors import OdovizError
    from odoviz_server.model.cache_entry import read_entry, write_entry

    write_entry(tmp_path / "k.npz", "k", full_trajectory(), {})
    with pytest.raises(OdovizError, match="key"):
        read_entry(tmp_path / "k.npz", "other")
    np.savez(tmp_path / "old.npz", timestamps_s=np.zeros(2))  # format 2 entries were plain np.savez
    with pytest.raises(OdovizError):
        read_entry(tmp_path / "old.npz", "k")


# -- the fast CSV path ---------------------------------------------------------------------------
def test_fast_columns_equal_numpys_on_the_real_ins_file(shared_data) -> None:
    import io

    from odoviz_server.io.textio import fast_numeric_columns

    pytest.importorskip("polars")
    raw = (shared_data / "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv").read_bytes()
    used = (2, 3, 4, 5, 6, 7, 12, 13, 14)
    fast = fast_numeric_columns(raw, 15, (0,), used, skip_lines=1)
    assert fast is not None
    dtype = np.dtype([(f"c{i}", "i8" if i == 0 else "f8" if i in used else "S1") for i in range(15)])
    slow = np.loadtxt(io.BytesIO(raw), delimiter=",", dtype=dtype, comments=None, skiprows=1)
    for i in (0, *used):
        assert fast[i].dtype == slow[f"c{i}"].dtype and np.array_equal(fast[i], slow[f"c{i}"])


@pytest.mark.parametrize("text", [b"h\n1,2,3,4\n", b"h\n1,2,3\n2,3,4,5\n", b"h\n1,2.5\n", b"h\n1,2.5,x\n",
                                  b"h\n1,nan,3\n", b"h\n2,1,1\n1,1,1\n", b"h\n1,1,1\n1,1,1\n", b'h\n1,"2",3\n',
                                  b"h\n1.5,2,3\n", b"h\n", b"h\n1,,3\n"])
def test_fast_columns_leave_anything_unclean_to_numpy(text: bytes) -> None:
    from odoviz_server.io.textio import fast_numeric_columns

    pytest.importorskip("polars")
    assert fast_numeric_columns(text, 3, (0,), (1, 2), skip_lines=1) is None
    assert fast_numeric_columns(b"h\n1,2.5,3\n2,2.5,4\n", 3, (0,), (1, 2), skip_lines=1) is not None


def test_the_parser_without_polars_gives_the_same_trajectory(shared_data, monkeypatch) -> None:
    import sys

    from odoviz_server.registry import build_registry

    parser = build_registry(use_entry_points=False).parser("robotcar_ins")()
    path = shared_data / "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
    conf = parser.resolve_conf({})
    fast = parser.load(path, conf)
    monkeypatch.setitem(sys.modules, "polars", None)  # import polars now raises ImportError
    slow = parser.load(path, conf)
    for name in ("timestamps_us", "positions_xyz_m", "orientations_wxyz", "headings_deg", "gps_lla", "valid"):
        assert np.array_equal(getattr(fast, name), getattr(slow, name)), name
    assert fast.meta == slow.meta


@pytest.mark.parametrize("values", [[1, 2, 3], [10**15, 10**16 - 1], [99_999_999, 12_345_678], [7]])
def test_decimal_names_equal_string_concatenation(values: list[int]) -> None:
    from odoviz_server.io.textio import decimal_names

    v = np.array(values, np.int64)
    built = decimal_names(v, ["stereo/left/", "é/"], ".png")
    assert built is not None
    for prefix, names in zip(["stereo/left/", "é/"], built, strict=True):
        np.testing.assert_array_equal(names, np.strings.add(prefix, np.strings.add(v.astype(np.str_), ".png")))
        assert names.dtype == np.dtype(f"<U{len(prefix) + len(str(values[0])) + 4}") and not names.flags.writeable
    assert decimal_names(np.array([5, 17]), ["x"], "") is None  # mixed widths: the caller's own path
