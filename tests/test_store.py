"""The trajectory store: parse once, cache on disk exactly, rebuild what is corrupt, lock per key."""

from __future__ import annotations

import io
import os
import threading
import time
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from odoviz_server.errors import ConfError, NotFoundError, OdovizError, ParseError, UnknownParserError
from odoviz_server.model.parser_base import Parser, Progress, no_progress
from odoviz_server.model.trajectory import PointCloud, Trajectory, TrajectoryMeta
from odoviz_server.model.trajectory_store import LoadedTrajectory, TrajectoryStore, cache_key, read_npz, stamp
from odoviz_server.registry import Registry
from odoviz_server.settings import Settings, settings_from_env


class SpyParser(Parser):
    """Reads ``<n> [bad]`` files into n synthetic poses with every Trajectory field set; counts loads."""

    name = "spy"
    version = "1"
    description = "test parser"
    dataset = "Spy"
    cameras = ("cam é",)
    default_conf = {"scale": 1.0, "with_cloud": True}
    calls = 0
    delay_s = 0.0
    lock = threading.Lock()

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        return 1.0 if path.suffix == ".spy" else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        with SpyParser.lock:
            type(self).calls += 1
        time.sleep(self.delay_s)  # widens the window in which concurrent opens could race
        words = path.read_text().split()
        if "bad" in words:
            raise ParseError(path, "the file says it is bad", line=1)
        return spy_trajectory(int(words[0]), conf["scale"], conf["with_cloud"], source=str(path))


def spy_trajectory(n: int, scale: float = 1.0, with_cloud: bool = True, source: str = "x.spy") -> Trajectory:
    """n poses with timestamps_us near 2014 (16 digits), NaN rows, unicode image names, a cloud."""
    us = 1418235050000000 + np.arange(n, dtype=np.int64) * 62500 + 1
    pos = np.c_[np.arange(n), np.sin(np.arange(n)), np.zeros(n)] * scale
    if n > 3:
        pos[2] = np.nan
    valid = ~np.isnan(pos).any(axis=1)
    names = np.array([f"café/{u}.png" if i % 7 else "" for i, u in enumerate(us)])
    cloud = PointCloud(np.ones((5, 3)), np.full((5, 3), 200, np.uint8)) if with_cloud else None
    return Trajectory(
        timestamps_s=us / 1e6, positions_xyz_m=pos, timestamps_us=us,
        orientations_wxyz=np.tile([1.0, 0, 0, 0], (n, 1)), headings_deg=np.arange(n) % 360.0,
        gps_lla=np.c_[np.full(n, 51.75), np.full(n, -1.25), np.arange(n) * 0.1],
        images={"cam é": names}, valid=valid, indices=np.arange(n) + 10, point_cloud=cloud,
        meta=TrajectoryMeta(dataset="Spy", parser="spy", parser_version="1", source_files=(source,),
                            frame="ENU", origin_lla=(51.75, -1.25, 0.0), pose_source="test", notes=("a", "b")),
    )


@pytest.fixture()
def spy() -> type[SpyParser]:
    """A fresh SpyParser subclass, so call counts never leak between tests."""
    return type("Spy", (SpyParser,), {"calls": 0, "delay_s": 0.0})


@pytest.fixture()
def registry(spy: type[SpyParser]) -> Registry:
    reg = Registry()
    module = types.ModuleType("spy_plugin")
    module.register = lambda r: r.add_parser(spy)  # type: ignore[attr-defined]
    reg.load_module(module, "spy_plugin", "test")
    return reg


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    (root / "runs").mkdir(parents=True)
    (root / "runs" / "small.spy").write_text("20\n")
    (root / "runs" / "big.spy").write_text("100000\n")
    (root / "runs" / "bad.spy").write_text("20 bad\n")
    return root


def new_store(registry: Registry, tmp_path: Path, data: Path, **kw: Any) -> TrajectoryStore:
    return TrajectoryStore(registry, tmp_path / "state" / "cache", data_root=data, **kw)


def assert_same(a: Trajectory, b: Trajectory) -> None:
    for name in ("timestamps_s", "positions_xyz_m", "timestamps_us", "orientations_wxyz", "headings_deg",
                 "gps_lla", "valid", "indices"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=name)
    assert list(a.images) == list(b.images)
    for cam in a.images:
        assert a.images[cam].tolist() == b.images[cam].tolist()
    assert (a.point_cloud is None) == (b.point_cloud is None)
    if a.point_cloud is not None and b.point_cloud is not None:
        np.testing.assert_array_equal(a.point_cloud.xyz_m, b.point_cloud.xyz_m)
        np.testing.assert_array_equal(a.point_cloud.rgb, b.point_cloud.rgb)
    assert a.meta == b.meta


def test_open_parses_and_summarises(registry: Registry, tmp_path: Path, data: Path, spy: type[SpyParser]) -> None:
    loaded = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy")
    assert isinstance(loaded, LoadedTrajectory)
    assert loaded.parser is spy and not loaded.from_cache and spy.calls == 1
    assert loaded.conf == {"scale": 1.0, "with_cloud": True}
    assert loaded.summary["id"] == loaded.id and len(loaded.id) == 16
    assert loaded.summary["path"] == "runs/small.spy"
    assert loaded.summary["poses"] == 20
    assert loaded.summary["source_files"] == ["runs/small.spy"]  # parser gave an absolute path


def test_second_open_in_same_store_comes_from_memory(registry: Registry, tmp_path: Path, data: Path,
                                                     spy: type[SpyParser]) -> None:
    store = new_store(registry, tmp_path, data)
    first = store.open(data / "runs" / "small.spy")
    again = store.open(data / "runs" / "small.spy")
    assert again.from_cache and again.id == first.id and again.trajectory is first.trajectory
    assert spy.calls == 1


def test_disk_cache_round_trips_every_field(registry: Registry, tmp_path: Path, data: Path) -> None:
    first = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy")
    reopened = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy")
    assert reopened.from_cache and reopened.id == first.id
    assert_same(first.trajectory, reopened.trajectory)
    assert reopened.summary == first.summary
    assert not reopened.trajectory.positions_xyz_m.flags.writeable


def test_optional_fields_stay_absent(registry: Registry, tmp_path: Path, data: Path) -> None:
    first = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy", conf={"with_cloud": False})
    reopened = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy", conf={"with_cloud": False})
    assert reopened.from_cache and reopened.trajectory.point_cloud is None
    assert_same(first.trajectory, reopened.trajectory)


def test_reopening_100k_poses_in_a_new_store_does_not_parse(registry: Registry, tmp_path: Path, data: Path,
                                                             spy: type[SpyParser]) -> None:
    first = new_store(registry, tmp_path, data).open(data / "runs" / "big.spy")
    assert spy.calls == 1 and len(first.trajectory) == 100_000
    reopened = new_store(registry, tmp_path, data).open(data / "runs" / "big.spy")
    assert spy.calls == 1 and reopened.from_cache
    assert reopened.trajectory.timestamps_us is not None
    assert reopened.trajectory.timestamps_us[-1] == 1418235050000000 + 99_999 * 62500 + 1


def test_key_follows_file_parser_and_conf(registry: Registry, tmp_path: Path, data: Path,
                                          spy: type[SpyParser]) -> None:
    store = new_store(registry, tmp_path, data)
    path = data / "runs" / "small.spy"
    base = store.open(path).id
    assert store.open(path, conf={"scale": 2.0}).id != base
    assert store.open(path, conf={"scale": 1.0}).id == base  # defaults resolved before keying
    bumped = type("Spy2", (spy,), {"version": "2"})
    assert cache_key(stamp(path), bumped, {"scale": 1.0, "with_cloud": True}) != base
    st = path.stat()
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert store.open(path).id != base
    assert spy.calls == 3


def test_changed_file_is_parsed_again(registry: Registry, tmp_path: Path, data: Path, spy: type[SpyParser]) -> None:
    path = data / "runs" / "small.spy"
    new_store(registry, tmp_path, data).open(path)
    path.write_text("30\n")
    reopened = new_store(registry, tmp_path, data).open(path)
    assert not reopened.from_cache and len(reopened.trajectory) == 30 and spy.calls == 2


@pytest.mark.parametrize("damage", ["truncate", "bitflip", "garbage", "empty", "wrong_key"])
def test_corrupt_entry_is_deleted_and_rebuilt(registry: Registry, tmp_path: Path, data: Path,
                                              spy: type[SpyParser], damage: str) -> None:
    store = new_store(registry, tmp_path, data)
    first = store.open(data / "runs" / "small.spy")
    entry = store.entry_path(first.id)
    blob = entry.read_bytes()
    if damage == "truncate":
        entry.write_bytes(blob[: len(blob) // 2])
    elif damage == "garbage":
        entry.write_bytes(b"\x00garbage" * 100)
    elif damage == "bitflip":  # bit rot inside array data: the zip and .npy structure stay valid
        flipped = bytearray(blob)
        flipped[len(blob) // 3] ^= 0x01
        entry.write_bytes(bytes(flipped))
    elif damage == "empty":
        entry.write_bytes(b"")
    else:  # a valid entry of another key under this key's name
        other = store.open(data / "runs" / "small.spy", conf={"scale": 3.0})
        entry.write_bytes(store.entry_path(other.id).read_bytes())
    calls = spy.calls
    rebuilt = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy")
    assert not rebuilt.from_cache and spy.calls == calls + 1
    assert_same(first.trajectory, rebuilt.trajectory)
    served = new_store(registry, tmp_path, data).open(data / "runs" / "small.spy")
    assert served.from_cache and spy.calls == calls + 1  # the rebuilt entry is good


def test_failed_parse_caches_nothing(registry: Registry, tmp_path: Path, data: Path, spy: type[SpyParser]) -> None:
    store = new_store(registry, tmp_path, data)
    path = data / "runs" / "bad.spy"
    with pytest.raises(ParseError, match="bad"):
        store.open(path)
    assert not list(store.cache_dir.glob("*.npz")) and not list(store.cache_dir.glob("*.tmp"))
    with pytest.raises(ParseError):
        store.open(path)
    assert spy.calls == 2  # a failure is not remembered either
    assert store.summaries() == []


def test_no_temp_files_are_left(registry: Registry, tmp_path: Path, data: Path) -> None:
    store = new_store(registry, tmp_path, data)
    store.open(data / "runs" / "small.spy")
    assert [p.suffix for p in store.cache_dir.iterdir() if not p.name.endswith(".lock")] == [".npz"]


def test_concurrent_opens_parse_once(registry: Registry, tmp_path: Path, data: Path, spy: type[SpyParser]) -> None:
    spy.delay_s = 0.2
    store = new_store(registry, tmp_path, data)
    start = threading.Barrier(8)
    results: list[LoadedTrajectory] = []

    def worker() -> None:
        start.wait()
        results.append(store.open(data / "runs" / "small.spy"))

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert spy.calls == 1 and len(results) == 8
    assert len({r.id for r in results}) == 1 and len({id(r.trajectory) for r in results}) == 1


def test_two_stores_on_one_cache_parse_once(registry: Registry, tmp_path: Path, data: Path,
                                            spy: type[SpyParser]) -> None:
    """Two store instances stand in for two processes: only the file lock keeps them apart."""
    spy.delay_s = 0.2
    stores = [new_store(registry, tmp_path, data) for _ in range(2)]
    start = threading.Barrier(6)
    results: list[LoadedTrajectory] = []

    def worker(store: TrajectoryStore) -> None:
        start.wait()
        results.append(store.open(data / "runs" / "small.spy"))

    threads = [threading.Thread(target=worker, args=(stores[i % 2],)) for i in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert spy.calls == 1 and len({r.id for r in results}) == 1
    assert sum(not r.from_cache for r in results) == 1


def test_different_files_do_not_wait_for_each_other(registry: Registry, tmp_path: Path, data: Path,
                                                    spy: type[SpyParser]) -> None:
    store = new_store(registry, tmp_path, data)
    a = store.open(data / "runs" / "small.spy")
    b = store.open(data / "runs" / "big.spy")
    assert a.id != b.id and spy.calls == 2


def test_get_finds_loaded_and_evicted(registry: Registry, tmp_path: Path, data: Path, spy: type[SpyParser]) -> None:
    store = new_store(registry, tmp_path, data, memory_items=1)
    small = store.open(data / "runs" / "small.spy")
    store.open(data / "runs" / "big.spy")  # evicts small from memory
    again = store.get(small.id)
    assert again.id == small.id and again.from_cache and spy.calls == 2
    assert [s["id"] for s in store.summaries()] == [small.id, store.open(data / "runs" / "big.spy").id]


def test_get_unknown_id_is_not_found(registry: Registry, tmp_path: Path, data: Path) -> None:
    with pytest.raises(NotFoundError):
        new_store(registry, tmp_path, data).get("0123456789abcdef")


def test_get_after_the_file_changed_is_not_found(registry: Registry, tmp_path: Path, data: Path) -> None:
    store = new_store(registry, tmp_path, data, memory_items=1)
    path = data / "runs" / "small.spy"
    small = store.open(path)
    store.open(data / "runs" / "big.spy")
    path.write_text("25\n")
    with pytest.raises(NotFoundError, match="changed"):
        store.get(small.id)


def test_parser_by_name_and_errors(registry: Registry, tmp_path: Path, data: Path) -> None:
    store = new_store(registry, tmp_path, data)
    other = data / "runs" / "poses.txt"
    other.write_text("20\n")
    assert store.open(other, parser="spy").parser.name == "spy"
    with pytest.raises(UnknownParserError):
        store.open(other)  # nothing sniffs a .txt in this registry
    with pytest.raises(UnknownParserError, match="known: spy"):
        store.open(other, parser="nope")
    with pytest.raises(ConfError, match="unknown conf key"):
        store.open(other, parser="spy", conf={"bogus": 1})
    with pytest.raises(NotFoundError):
        store.open(data / "runs" / "missing.spy")
    with pytest.raises(ConfError, match="not a regular file"):
        store.open(data / "runs", parser="spy")


def test_progress_is_reported(registry: Registry, tmp_path: Path, data: Path) -> None:
    seen: list[tuple[float, str]] = []
    store = new_store(registry, tmp_path, data)
    store.open(data / "runs" / "small.spy")
    store.open(data / "runs" / "small.spy", progress=lambda f, m: seen.append((f, m)))
    assert seen and seen[-1][0] == 1.0


def test_settings_put_the_cache_under_the_state_dir(tmp_path: Path) -> None:
    env = {"ODOVIZ_DATA": str(tmp_path), "ODOVIZ_STATE_DIR": str(tmp_path / "st"),
           "ODOVIZ_PLUGINS_DIR": os.pathsep.join(["/p1", "/p2"]), "ODOVIZ_HOST": "::1", "ODOVIZ_PORT": "9001"}
    s = settings_from_env(env)
    assert s.cache_dir == tmp_path / "st" / "cache" and s.plugin_dirs == [Path("/p1"), Path("/p2")]
    assert (s.host, s.port, s.data_root) == ("::1", 9001, tmp_path)
    assert settings_from_env(env, port=1234).port == 1234


def test_settings_defaults_are_safe(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("ODOVIZ_STATE_DIR", raising=False)
    s = settings_from_env({})
    assert s.host == "127.0.0.1" and s.port == 8000
    assert s.state_dir == Path.home() / ".cache" / "odoviz-server"
    assert Settings(data_root=tmp_path).host == "127.0.0.1"


def test_bad_settings_name_the_variable() -> None:
    with pytest.raises(ConfError, match="ODOVIZ_PORT"):
        settings_from_env({"ODOVIZ_PORT": "eighty"})
    with pytest.raises(ConfError, match="ODOVIZ_PORT"):
        settings_from_env({"ODOVIZ_PORT": "70000"})


def npz_bytes(save: Any, **arrays: Any) -> bytes:
    buffer = io.BytesIO()
    save(buffer, **arrays)
    return buffer.getvalue()


def test_read_npz_matches_numpy_and_is_read_only() -> None:
    arrays = {"a": np.arange(12.0).reshape(3, 4), "f": np.asfortranarray(np.ones((2, 3))),
              "u": np.array(["é", "longer name"]), "b": np.array([True, False]), "e": np.zeros((0, 3))}
    out = read_npz(npz_bytes(np.savez, **arrays))
    assert list(out) == list(arrays)
    for name, value in arrays.items():
        assert out[name].dtype == value.dtype and not out[name].flags.writeable
        np.testing.assert_array_equal(out[name], value)


def test_read_npz_refuses_object_arrays_and_compression() -> None:
    with pytest.raises(OdovizError, match="object"):
        read_npz(npz_bytes(lambda f, **a: np.savez(f, allow_pickle=True, **a), o=np.array([{"x": 1}], dtype=object)))
    with pytest.raises(OdovizError, match="unexpected member"):
        read_npz(npz_bytes(np.savez_compressed, a=np.arange(3)))


def test_read_npz_refuses_short_members() -> None:
    blob = bytearray(npz_bytes(np.savez, a=np.arange(1000)))
    # Claim a bigger array in the .npy header than the member holds.
    at = blob.index(b"(1000,)")
    blob[at:at + 7] = b"(9000,)"
    with pytest.raises(OdovizError, match="past the end|CRC mismatch"):
        read_npz(bytes(blob))


def test_a_companion_file_added_later_is_noticed(tmp_path: Path) -> None:
    """KITTI poses opened without a times file, then with one: the second open must not be served
    the first's cached, index-timed trajectory (the key covers the parser's companion files)."""
    from odoviz_server.registry import build_registry

    root = tmp_path / "data" / "kitti"
    (root / "poses").mkdir(parents=True)
    pose = "1 0 0 {x} 0 1 0 0 0 0 1 {z}\n"
    (root / "poses" / "00.txt").write_text("".join(pose.format(x=0, z=i) for i in range(5)))
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache", data_root=tmp_path / "data")
    first = store.open(root / "poses" / "00.txt")
    assert first.trajectory.timestamps_s.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])
    (root / "sequences" / "00").mkdir(parents=True)
    (root / "sequences" / "00" / "times.txt").write_text("".join(f"{t}\n" for t in (0.0, 1.0, 2.0, 3.0, 4.0)))
    second = TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "cache",
                             data_root=tmp_path / "data").open(root / "poses" / "00.txt")
    assert second.id != first.id and not second.from_cache
    assert second.trajectory.timestamps_s.tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
