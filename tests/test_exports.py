"""Export records (odoviz_server/curation/exports.py): provenance, image paths, write -> read round trips."""

from __future__ import annotations

import math
from datetime import datetime
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import orjson
import pytest

from odoviz_server import __version__
from odoviz_server.curation.exports import (
    FORMAT_VERSION,
    Traversal,
    classes_from_record,
    correspondences_record,
    export_path,
    image_paths,
    location_classes_record,
    read_export,
    sampled_poses_record,
    write_export,
)
from odoviz_server.curation.locations import BatchSampler, build_location_classes, discretise
from odoviz_server.curation.sampling import adaptive_sample
from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.registry import Registry

RUN_1210 = "oxford_robotcar/2014-12-10-18-10-50"


def _load(registry: Registry, name: str, path: Path, conf: dict | None = None) -> Traversal:
    cls = registry.parser(name)
    conf = cls.resolve_conf(conf)
    return Traversal(cls().load(path, conf), cls, conf, path)


@pytest.fixture()
def robotcar_run(tmp_path: Path, shared_data: Path) -> Path:
    """A run in tmp_path: the real ins.csv (linked) and a stereo.timestamps of the real image table's
    500 image timestamps, so poses are at images."""
    ins = tmp_path / "run" / "gps" / "ins.csv"
    ins.parent.mkdir(parents=True)
    ins.symlink_to(shared_data / RUN_1210 / "gps" / "ins.csv")
    rows = (shared_data / RUN_1210 / "2014-12-10-18-10-50.csv").read_text().splitlines()[1:]
    (tmp_path / "run" / "stereo.timestamps").write_text("".join(f"{r.split(',')[0]} 1\n" for r in rows))
    return ins


@pytest.fixture()
def robotcar(registry: Registry, robotcar_run: Path) -> Traversal:
    return _load(registry, "robotcar_ins", robotcar_run)


@pytest.fixture()
def kitti(registry: Registry, shared_data: Path) -> Traversal:
    return _load(registry, "kitti", shared_data / "kitti_odometry" / "KITTI_00_gt.txt")


def _fake_matches(queries: np.ndarray, matched: np.ndarray) -> SimpleNamespace:
    ok = matched >= 0
    nan = np.where(ok, 0.0, math.nan)
    return SimpleNamespace(queries=queries, matches=matched, delta_m=nan + 1.5, delta_deg=nan + 2.0,
                           beta_star=nan + 12.0, loss=nan + 1.5 + 12 * 2.0 / 180, matched=ok)


def _roundtrip(tmp_path: Path, record: dict) -> dict:
    out = tmp_path / "out" / "export.json"
    write_export(out, record)
    assert not list(out.parent.glob(".export.json.*")), "no temp file left behind"
    back = read_export(out)
    assert back == record
    return back


def _check_provenance(record: dict, kind: str, n_traversals: int) -> None:
    assert record["kind"] == kind and record["format_version"] == FORMAT_VERSION
    prov = record["provenance"]
    assert prov["odoviz_server_version"] == __version__
    created = datetime.fromisoformat(prov["created_utc"].replace("Z", "+00:00"))
    assert created.utcoffset() is not None and created.utcoffset().total_seconds() == 0
    assert len(prov["traversals"]) == n_traversals
    for t in prov["traversals"]:
        assert {"source", "source_files", "parser", "parser_version", "conf", "dataset", "camera"} <= set(t)
    assert isinstance(prov["parameters"], dict)


# -- sampled poses ------------------------------------------------------------------------------------
def test_sampled_poses_robotcar_images_and_provenance(robotcar: Traversal, tmp_path: Path) -> None:
    traj = robotcar.trajectory
    kept = adaptive_sample(traj, 12.0, 15.0)
    record = sampled_poses_record(robotcar, kept, {"every_m": 12.0, "every_deg": math.inf}, base=tmp_path)
    _check_provenance(_roundtrip(tmp_path, record), "sampled_poses", 1)
    prov = record["provenance"]["traversals"][0]
    assert prov["source"] == "run/gps/ins.csv" and prov["source_files"] == ["run/gps/ins.csv"]
    assert prov["parser"] == "robotcar_ins" and prov["parser_version"] == robotcar.parser.version
    assert prov["conf"]["camera"] == "stereo_centre" and prov["camera"] == "stereo_centre"
    assert record["provenance"]["parameters"] == {"every_m": 12.0, "every_deg": None}  # JSON has no infinity
    assert record["count"] == len(kept) and record["total_poses"] == len(traj) == 500
    first = record["poses"][0]
    us = int(traj.timestamps_us[kept[0]])
    assert first["index"] == kept[0] and first["timestamp_us"] == us and first["timestamp_s"] == us / 1e6
    assert first["images"] == {cam: f"run/stereo/{cam.split('_')[1]}/{us}.png"
                               for cam in ("stereo_centre", "stereo_left", "stereo_right")}
    assert set(first["gps"]) == {"lat", "lon", "alt"} and abs(first["gps"]["lat"] - 51.7606) < 1e-3
    assert 0 <= first["heading_deg"] < 360 and len(first["position_m"]) == 3


def test_sampled_poses_kitti(kitti: Traversal, shared_data: Path, tmp_path: Path) -> None:
    kept = adaptive_sample(kitti.trajectory, 10.0, math.inf, ground_axes=(0, 2))
    record = sampled_poses_record(kitti, kept, {"every_m": 10.0, "every_deg": None}, base=shared_data)
    _roundtrip(tmp_path, record)
    assert record["provenance"]["traversals"][0]["source_files"] == [
        "kitti_odometry/KITTI_00_gt.txt", "kitti_odometry/KITTI_00_gt_times.txt"]
    pose = record["poses"][3]
    assert pose["gps"] is None and pose["timestamp_us"] is None
    assert pose["images"]["cam_2"] == f"kitti_odometry/sequences/00/image_2/{kept[3]:06d}.png"
    assert record["provenance"]["traversals"][0]["camera"] == "cam_0"


def test_absolute_paths_without_base_and_outside_base(kitti: Traversal, shared_data: Path, tmp_path: Path) -> None:
    record = sampled_poses_record(kitti, np.array([0]), {}, base=None)
    assert record["poses"][0]["images"]["cam_0"] == (shared_data / "kitti_odometry/sequences/00/image_0/000000.png"
                                                      ).resolve().as_posix()
    assert export_path(Path("/elsewhere/x.png"), tmp_path) == "/elsewhere/x.png"
    assert export_path(None, tmp_path) is None


def test_poses_without_images_get_none(registry: Registry, shared_data: Path) -> None:
    # The shared run has no stereo.timestamps: poses are the INS records, without images.
    t = _load(registry, "robotcar_ins", shared_data / RUN_1210 / "gps" / "ins.csv")
    record = sampled_poses_record(t, np.array([0, 5]), {}, base=shared_data)
    assert record["cameras"] == [] and record["poses"][1]["images"] == {}
    assert image_paths([t], [None], shared_data)(0, 0) is None


def test_bad_indices_raise_conf_error(kitti: Traversal) -> None:
    with pytest.raises(ConfError, match="indices"):
        sampled_poses_record(kitti, np.array([len(kitti.trajectory)]), {})
    with pytest.raises(ConfError, match="indices"):
        sampled_poses_record(kitti, np.array([0.5]), {})


# -- correspondences ------------------------------------------------------------------------------
def test_correspondences_both_forms(robotcar: Traversal, kitti: Traversal, tmp_path: Path) -> None:
    queries = np.array([1, 4, 7])
    to_kitti = _fake_matches(queries, np.array([10, -1, 30]))
    to_self = _fake_matches(queries, np.array([-1, -1, 7]))
    record = correspondences_record(robotcar, [kitti, robotcar], [to_kitti, to_self],
                                    {"alpha": 1.0, "every_m": 12.0}, base=tmp_path, camera=None)
    _check_provenance(_roundtrip(tmp_path, record), "correspondences", 3)
    us = robotcar.trajectory.timestamps_us
    q1, q7 = (f"run/stereo/centre/{us[i]}.png" for i in (1, 7))
    kitti_root = export_path(kitti.path.parent / "sequences/00/image_0", tmp_path)
    assert record["classes_and_imagePaths"] == {
        "1": [q1, f"{kitti_root}/000010.png"],
        "7": [q7, f"{kitti_root}/000030.png", q7],
    }
    assert record["matched_per_target"] == [2, 1] and record["query_count"] == 3
    entry = record["queries"][2]
    assert entry["query"] == 7 and entry["image"] == q7 and len(entry["matches"]) == 2
    m = entry["matches"][0]
    assert (m["target"], m["match"], m["delta_m"], m["delta_deg"], m["beta_star"]) == (0, 30, 1.5, 2.0, 12.0)
    assert record["queries"][1]["matches"] == []
    assert [t["camera"] for t in record["provenance"]["traversals"]] == ["stereo_centre", "cam_0", "stereo_centre"]


def test_correspondences_camera_and_bad_inputs(robotcar: Traversal, tmp_path: Path) -> None:
    queries = np.array([2])
    record = correspondences_record(robotcar, [robotcar], [_fake_matches(queries, np.array([3]))], {},
                                    base=tmp_path, camera="stereo_left")
    us = robotcar.trajectory.timestamps_us
    assert record["classes_and_imagePaths"]["2"] == [f"run/stereo/left/{us[2]}.png", f"run/stereo/left/{us[3]}.png"]
    with pytest.raises(ConfError, match="same queries"):
        correspondences_record(robotcar, [robotcar, robotcar], [_fake_matches(queries, np.array([3])),
                                                                 _fake_matches(np.array([1]), np.array([3]))], {})
    with pytest.raises(ConfError, match="2 Matches for 1"):
        correspondences_record(robotcar, [robotcar], [_fake_matches(queries, queries)] * 2, {})


# -- location classes ------------------------------------------------------------------------------
def test_location_classes_record_feeds_a_batch_sampler(kitti: Traversal, shared_data: Path, tmp_path: Path) -> None:
    traj = kitti.trajectory
    ids = discretise(traj, 1.0, 15.0, ground_axes=(0, 2))
    queries = np.flatnonzero(traj.valid)
    matches = _fake_matches(queries, queries)  # the sequence matched with itself
    cams = ["cam_2", "cam_2"]
    classes = build_location_classes(ids, [matches], image_paths([kitti, kitti], cams, shared_data), g_plus=10)
    record = location_classes_record(kitti, [kitti], ids, classes,
                                     {"d_loc_m": 1.0, "theta_loc_deg": 15.0, "g_plus": 10}, base=shared_data,
                                     cameras=cams)
    _check_provenance(_roundtrip(tmp_path, record), "location_classes", 2)
    assert record["n_classes"] == len(classes) > 100 and record["location_ids"] == ids.tolist()
    assert [t["camera"] for t in record["provenance"]["traversals"]] == cams
    first = record["classes"][0]
    assert first["locations"] == list(range(10))
    assert first["items"][0] == {"traversal": 0, "pose": 0, "location": 0,
                                 "image": "kitti_odometry/sequences/00/image_2/000000.png"}
    assert classes_from_record(record) == classes
    sampler = BatchSampler(classes_from_record(record), L=10, n_s=3, g_minus=5)
    assert all(len(b) == 30 for b in sampler)


# -- files ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("content, reason", [
    (b"{not json", "not JSON"), (b"[1, 2]", "JSON object"), (b'{"kind": "x", "format_version": 1}', "unknown kind"),
    (b'{"kind": "sampled_poses", "format_version": 99, "provenance": {}}', "format_version"),
    (b'{"kind": "sampled_poses", "format_version": 1}', "provenance"),
])
def test_read_export_validates(tmp_path: Path, content: bytes, reason: str) -> None:
    path = tmp_path / "bad.json"
    path.write_bytes(content)
    with pytest.raises(ParseError, match=reason):
        read_export(path)
    with pytest.raises(NotFoundError):
        read_export(tmp_path / "missing.json")


def test_nan_becomes_null(kitti: Traversal, tmp_path: Path) -> None:
    record = sampled_poses_record(kitti, np.array([0]), {"x": math.nan, "y": np.float64(2.0), "z": (1, 2)})
    assert record["provenance"]["parameters"] == {"x": None, "y": 2.0, "z": [1, 2]}
    write_export(tmp_path / "e.json", record)
    assert b"NaN" not in (tmp_path / "e.json").read_bytes()
    assert orjson.loads((tmp_path / "e.json").read_bytes()) == record
