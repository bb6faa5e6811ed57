"""HTMap end to end (pipeline.run_htmap): the demo's rendered RobotCar images with PHOG and verification,
descriptors simulated from the real KITTI 00 trajectory against its real ground truth, cancel and progress.

The demo run 2014-11-14-12-05-31 drives its first block edge twice: sampled at the RobotCar defaults
(12 m / 15°) it gives 288 images, and images ~126-154 revisit images ~20-50, about 105 images later. The
ground truth is derived from the trajectory: j is a loop of i when they are within 15 m and
j <= i - disc_recent. disc_recent is 20 (not the launch 300, longer than this run's revisit gap). The
PHOG distance between consecutive demo images (12 m apart, 160×120 px) is about 0.6, so t_nn is 0.7
(at the launch 0.2 every image opens a location and nothing is found).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.pipelines import sample
from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.groundtruth import read_gt_csv
from odoviz_server.htmap.htmap_params import LAUNCH_DEFAULTS
from odoviz_server.htmap.mapper import MappingCancelled
from odoviz_server.htmap.pipeline import SpilledRecords, run_htmap
from odoviz_server.htmap.records import ImageRecord
from odoviz_server.htmap.results import find_result_sets, load_result, read_times
from odoviz_server.htmap.simulate import kitti_descriptors as simulated_kitti
from odoviz_server.htmap.trace import read_trace
from odoviz_server.model.pose_images import pose_image_ref
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry

DEMO_RUN = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"
DISC_RECENT = 20
REVISIT_M = 15.0
DEMO_PARAMS = LAUNCH_DEFAULTS.replace(disc_recent=DISC_RECENT, t_nn=0.7)
#: the simulated KITTI 00 run: the best setting of docs/htmap_mapper.md's sweep
KITTI_PARAMS = LAUNCH_DEFAULTS.replace(verification=False, image_likelihood="global", t_nn=0.4, t_llc=0.8)


def write_gt_csv(path: Path, rows: list[list[int]]) -> Path:
    """A loops_*.csv (htmap_gt_loops format) with one row per image; each j written as a one-image range."""
    lines = ["# derived from the trajectory", "img,index,loops"]
    lines += [f"{i:06d}.png,{i},{';'.join(map(str, r))}" for i, r in enumerate(rows)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def demo_frames(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    store = TrajectoryStore(build_registry(use_entry_points=False), tmp_path_factory.mktemp("cache"),
                            data_root=demo_root)
    loaded = store.open(demo_root / DEMO_RUN)
    kept = sample(Traversal.of(loaded))  # the parser's default sampling
    refs = [pose_image_ref(loaded, int(i), None, demo_root) for i in kept.indices]
    xy = loaded.trajectory.positions_xyz_m[kept.indices][:, list(loaded.parser.ground_axes)]
    n = len(refs)
    rows = []
    for i in range(n):
        near = np.linalg.norm(xy[:max(i - DISC_RECENT + 1, 0)] - xy[i], axis=1) < REVISIT_M
        rows.append(np.flatnonzero(near).tolist())
    gt = write_gt_csv(tmp_path_factory.mktemp("gt") / "loops_demo.csv", rows)
    return {"paths": [r.path for r in refs], "bayer": [r.bayer for r in refs], "names": [r.name for r in refs],
            "gt": gt, "rows": rows}


@pytest.fixture(scope="module")
def demo_run(demo_frames: dict[str, Any], tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    workdir = tmp_path_factory.mktemp("htmap-demo") / "work"
    calls: list[tuple[float, str]] = []
    lines: list[str] = []
    summary = run_htmap(demo_frames["paths"], names=demo_frames["names"], bayer=demo_frames["bayer"],
                        descriptor={"name": "phog"}, params=DEMO_PARAMS, sweep=[20, 30], verification=True,
                        workdir=workdir, ground_truth=demo_frames["gt"], workers=2,
                        progress=lambda f, m: calls.append((f, m)), log=lines.append)
    return {"summary": summary, "workdir": workdir, "progress": calls, "log": lines}


def test_demo_route_has_a_revisit(demo_frames: dict[str, Any]) -> None:
    queries = [i for i, r in enumerate(demo_frames["rows"]) if r]
    assert len(demo_frames["paths"]) == 288 and demo_frames["bayer"][0] == "GBRG"
    assert 20 <= len(queries) <= 40 and min(queries) > 100  # the second pass over the first edge


def test_demo_loops_are_found_where_the_route_revisits(demo_run: dict[str, Any], demo_frames: dict[str, Any]) -> None:
    s = demo_run["summary"]
    assert s["n_images"] == 288 and s["verification"] and s["local_features"] and s["records"] == "disk"
    by_run = {r["run"]: r for r in s["runs"]}
    ev = by_run[20]["evaluation"]
    # observed: 23 TP, 0 FP, 6 FN at t_inliers 20 (recall 0.79); a loop may be off its GT by the margin
    assert ev["precision"] == 1.0 and ev["recall"] > 0.6
    assert s["recall_at_100_precision"] == max(r["evaluation"]["recall"] for r in s["runs"]
                                               if r["evaluation"]["precision"] == 1.0) > 0.6
    assert by_run[30]["loop_count"] <= by_run[20]["loop_count"]  # a stricter threshold accepts no more
    loops = load_result(demo_run["workdir"], 20, expected_images=288).loops
    assert all(demo_frames["rows"][i] for i in loops.query.tolist())  # every loop is on the revisit
    f = by_run[20]["fplc"]
    assert f["fplc_queries"] == 288 - DISC_RECENT and f["fplc_total"] >= 0 and f["margin"] == 10


def test_demo_files_read_back(demo_run: dict[str, Any], demo_frames: dict[str, Any]) -> None:
    work, s = demo_run["workdir"], demo_run["summary"]
    assert json.loads((work / "summary.json").read_text()) == json.loads(json.dumps(s))
    assert sorted(find_result_sets(work)) == [20, 30]
    assert [r["inliers"] for r in s["result_sets"]] == [20, 30]
    for entry in s["runs"]:
        res = load_result(work, entry["t_inliers"], expected_images=288)
        assert res.loops.count == entry["loop_count"] and len(set(res.img2loc.tolist())) == entry["n_locations"]
        assert entry["stats"]["n_locations"] == entry["n_locations"]
        trace = read_trace(work / entry["files"]["trace"])
        assert [t["location"] for t in trace] == res.img2loc.tolist()
        assert [t["image"] for t in trace if t["loop"]] == res.loops.query.tolist()
        assert len(read_times(work / entry["files"]["lc"], "lc", 288)) == 288
        assert all((work / name).is_file() for name in entry["files"].values())
    assert (work / "htmap_images.txt").read_text().splitlines() == demo_frames["names"]
    assert not [p for p in work.iterdir() if p.name.startswith(".htmap-records")]  # the spill is gone


def test_demo_progress_log_and_runtime(demo_run: dict[str, Any]) -> None:
    fractions = [f for f, _ in demo_run["progress"]]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0 and fractions[0] < 0.01
    assert any("described 288/288" in m for _, m in demo_run["progress"])
    assert any(m.startswith("mapping (t_inliers = 30)") for _, m in demo_run["progress"])
    assert demo_run["log"][0].startswith("described 288 images") and len(demo_run["log"]) == 3
    rt = demo_run["summary"]["runtime_s"]
    for key in ("describe_wall", "global_desc", "detect", "local_desc", "predict", "update", "llc", "ilc",
                "geomverif", "mapping_wall", "evaluate_and_write", "total"):
        assert rt[key] >= 0, key
    assert rt["global_desc"] > 0 and rt["geomverif"] > 0
    assert rt["ilc"] == pytest.approx(sum(r["stage_seconds"]["ilc"] for r in demo_run["summary"]["runs"]))


# -- KITTI 00: simulated descriptors, real trajectory and ground truth -------------------------------
def kitti_descriptors(shared_data: Path, dim: int = 128, seed: int = 3) -> tuple[np.ndarray, list[str]]:
    """(4541, dim) descriptors simulated from the real KITTI 00 poses (htmap/simulate.py), and names."""
    g = simulated_kitti(shared_data / "kitti_odometry" / "KITTI_00_gt.txt", dim, seed)
    return g, [f"{i:06d}.png" for i in range(len(g))]


@pytest.fixture(scope="module")
def kitti(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    g, names = kitti_descriptors(shared_data)
    folder = tmp_path_factory.mktemp("kitti")
    np.savez(folder / "k00.npz", descriptors=g, paths=np.array(names))
    # no image exists: a precomputed descriptor without local features never opens one
    return {"npz": folder / "k00.npz", "images": [folder / "image_2" / s for s in names],
            "gt": shared_data / "htmap" / "htmap_gt_loops" / "loops_k00.csv"}


def test_kitti00_simulated_descriptors_against_the_real_ground_truth(kitti: dict[str, Any], tmp_path: Path) -> None:
    s = run_htmap(kitti["images"], descriptor={"name": "precomputed", "path": str(kitti["npz"])},
                  params=KITTI_PARAMS, sweep=[0.2, 0.3], sweep_param="t_loop", workdir=tmp_path,
                  ground_truth=kitti["gt"], margin=10)
    assert s["n_images"] == 4541 and not s["local_features"] and s["records"] == "memory"
    # observed: recall 0.405 at precision 1 (334 TP, 0 FP) at t_loop 0.2; 0.08 at t_loop 0.3
    assert s["recall_at_100_precision"] > 0.3 and s["sweep_evaluation"]["run"] == 0.2
    assert all(r["evaluation"]["precision"] == 1.0 for r in s["runs"])
    assert [r["folder"] for r in s["runs"]] == ["t_loop_0.2", "t_loop_0.3"]
    back = load_result(tmp_path / "t_loop_0.2", 45, expected_images=4541)
    assert back.loops.count == s["runs"][0]["loop_count"]
    assert read_gt_csv(kitti["gt"]).n_images == 4541
    assert s["runs"][0]["fplc"]["fplc_queries"] == 4541 - KITTI_PARAMS.disc_recent
    assert s["descriptor"] == {"name": "precomputed", "dim": 128, "metric": "l2", "path": str(kitti["npz"]),
                               "key": None, "paths_key": "paths", "nan_compat": False}


# -- cancel, errors, the spill --------------------------------------------------------------------
def cancel_after(calls: list[tuple[float, str]], fraction: float) -> Any:
    return lambda: bool(calls) and calls[-1][0] >= fraction


def test_cancel_while_describing_leaves_no_summary(demo_frames: dict[str, Any], tmp_path: Path) -> None:
    calls: list[tuple[float, str]] = []
    with pytest.raises(MappingCancelled, match="describing"):
        run_htmap(demo_frames["paths"], bayer="GBRG", descriptor={"name": "phog"}, params=DEMO_PARAMS,
                  workdir=tmp_path, progress=lambda f, m: calls.append((f, m)), cancelled=cancel_after(calls, 0.1))
    assert not (tmp_path / "summary.json").exists() and not list(tmp_path.glob("htmap_*"))
    assert calls[-1][0] < 0.2  # it stopped soon after asked


def test_cancel_while_mapping_leaves_no_summary(kitti: dict[str, Any], tmp_path: Path) -> None:
    calls: list[tuple[float, str]] = []
    with pytest.raises(MappingCancelled, match="mapping cancelled"):
        run_htmap(kitti["images"], descriptor={"name": "precomputed", "path": str(kitti["npz"])},
                  params=KITTI_PARAMS, sweep=[0.2, 0.3], sweep_param="t_loop", workdir=tmp_path,
                  progress=lambda f, m: calls.append((f, m)), cancelled=cancel_after(calls, 0.6))
    assert not (tmp_path / "summary.json").exists()
    fractions = [f for f, _ in calls]
    assert fractions == sorted(fractions) and 0.6 <= fractions[-1] < 0.65


def test_bad_inputs(kitti: dict[str, Any], tmp_path: Path) -> None:
    args: dict[str, Any] = {"descriptor": {"name": "precomputed", "path": str(kitti["npz"])}, "workdir": tmp_path}
    images = kitti["images"]
    with pytest.raises(ConfError, match="t_loop is used only with verification off"):
        run_htmap(images, params=LAUNCH_DEFAULTS, sweep=[0.2], sweep_param="t_loop", **args)
    with pytest.raises(ConfError, match="sweep t_loop instead"):
        run_htmap(images, params=KITTI_PARAMS, sweep=[20, 30], **args)
    with pytest.raises(ConfError, match="distinct"):
        run_htmap(images, params=LAUNCH_DEFAULTS, sweep=[20, 20], **args)
    with pytest.raises(ConfError, match="names"):
        run_htmap(images, names=["a"], params=KITTI_PARAMS, **args)
    with pytest.raises(ConfError, match="unknown global descriptor"):
        run_htmap(images, params=KITTI_PARAMS, descriptor={"name": "sift"}, workdir=tmp_path)
    with pytest.raises(ParseError, match="covers 4541 images but HTMap runs on 100"):
        run_htmap(images[:100], params=KITTI_PARAMS, ground_truth=kitti["gt"], **args)
    with pytest.raises(ConfError, match="at least one image"):
        run_htmap([], params=KITTI_PARAMS, **args)
    assert not (tmp_path / "summary.json").exists()


def test_spilled_records_read_back_equal(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    recs = []
    for i, k in enumerate([5, 0, 3]):
        recs.append(ImageRecord(i, f"img{i}", rng.random(7), rng.random((k, 2)).astype(np.float32),
                                rng.random(k).astype(np.float32), rng.integers(0, 256, (k, 32), dtype=np.uint8),
                                (0.1 * i, 0.2, 0.3)))
    store = SpilledRecords(tmp_path)
    with store.writing():
        for r in recs:
            store.add(r)
    assert len(store) == 3 and store.describe_seconds() == pytest.approx({"global_desc": 0.3, "detect": 0.6,
                                                                         "local_desc": 0.9})
    for r in recs:
        got = store[r.image_id]
        assert (got.image_id, got.name, got.times_s) == (r.image_id, r.name, r.times_s)
        for field in ("gdesc", "kp_xy", "kp_response", "desc"):
            a, b = getattr(got, field), getattr(r, field)
            assert a.dtype == b.dtype and np.array_equal(a, b), field
    bad = SpilledRecords(tmp_path / "x")
    (tmp_path / "x").mkdir()
    with pytest.raises(ConfError, match="global descriptor of 3 values"), bad.writing():
        bad.add(recs[0])
        bad.add(ImageRecord(1, "short", np.zeros(3)))
