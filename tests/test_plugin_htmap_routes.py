"""The htmap plugin's API (plugins/htmap/htmap_routes.py) on the real result set and the real RobotCar run
it belongs to (checked against a hand parse of the files), the evaluation on a generated run with a
generated ground truth, and typed 4xx errors that leave the server serving."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.htmap.evaluate import location_stats
from odoviz_server.htmap.loops import Loops
from odoviz_server.htmap.overlay import LOOP_RGB
from odoviz_server.htmap.results import write_results
from odoviz_server.settings import Settings

API = "/api/plugins/htmap"
REAL = "htmap/odoviz_htmap_results"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"  # sampled at 12 m / 15° gives the 870 images
N_GEN = 400  # generated route: two laps of 200 poses, 2 m apart


# -- fixtures ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def client(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    settings = Settings(data_root=shared_data, state_dir=tmp_path_factory.mktemp("state"))
    return TestClient(create_app(settings), raise_server_exceptions=False)


@pytest.fixture(scope="module")
def night(client: TestClient) -> str:
    answer = client.post("/api/trajectories", json={"path": NIGHT})
    assert answer.status_code == 200, answer.text
    return str(answer.json()["id"])


@pytest.fixture(scope="module")
def gen_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A data root with a TUM route, two runs of a t_inliers sweep (N = 20, 30), a CSV and a MAT
    ground truth, one of the wrong length, and broken result folders."""
    root = tmp_path_factory.mktemp("gen")
    angle = np.arange(N_GEN) * 2 * np.pi / 200
    radius = 1.0 / np.sin(np.pi / 200)  # chord 2 m
    lines = [f"{k:.1f} {radius * np.cos(a):.6f} {radius * np.sin(a):.6f} 0 0 0 0 1" for k, a in enumerate(angle)]
    (root / "tum").mkdir()
    (root / "tum" / "route.txt").write_text("\n".join(lines) + "\n")
    img2loc = np.concatenate([np.arange(200) // 10, np.arange(200) // 10])
    strict = Loops.from_pairs(np.arange(250, 300), np.arange(50, 100), N_GEN)  # all true: P = 1
    loose_q = np.concatenate([np.arange(100, 110), np.arange(220, 400)])  # 10 false, 180 true
    loose = Loops.from_pairs(loose_q, np.concatenate([np.arange(10), np.arange(20, 200)]), N_GEN)
    write_results(root / "runs", 30, img2loc, strict, loops_format="sparse")
    write_results(root / "runs", 20, img2loc, loose, loops_format="dense", also_processed=False)
    truth = np.zeros((N_GEN, N_GEN), np.uint8)
    rows = ["# generated", "img,index,loops"]
    for i in range(N_GEN):
        spec = f"{max(i - 202, 0)}:{i - 198}" if i >= 200 else ""
        rows.append(f"img_{i:04d}.png,{i},{spec}")
        if spec:
            truth[i, max(i - 202, 0):i - 197] = 1
    (root / "gt").mkdir()
    (root / "gt" / "loops_gen.csv").write_text("\n".join(rows) + "\n")
    (root / "gt" / "loops_short.csv").write_text("\n".join(rows[:-1]) + "\n")
    scipy.io.savemat(root / "gt" / "groundtruth_gen.mat", {"truth": truth}, do_compression=True)
    for name, img2loc_text in (("bad", "0\t0\n1\tx\n"), ("empty", "")):
        (root / name).mkdir()
        (root / name / "htmap_img2loc_1.txt").write_text(img2loc_text)
        (root / name / "htmap_loops_processed_1.txt").write_text("\n\n")
    return root


@pytest.fixture(scope="module")
def gen(gen_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[TestClient, str]:
    settings = Settings(data_root=gen_root, state_dir=tmp_path_factory.mktemp("gen-state"))
    client = TestClient(create_app(settings), raise_server_exceptions=False)
    answer = client.post("/api/trajectories", json={"path": "tum/route.txt", "parser": "tum"})
    assert answer.status_code == 200, answer.text
    return client, str(answer.json()["id"])


def overlay(client: TestClient, **body: object) -> dict:
    answer = client.post(f"{API}/overlay", json=body)
    assert answer.status_code == 200, answer.text
    return dict(answer.json())


# -- hand parse of the real files (independent of odoviz_server.htmap) -------------------------------
def hand_img2loc(path: Path) -> list[int]:
    rows = [line.split("\t") for line in path.read_text().splitlines()]
    assert [int(r[0]) for r in rows] == list(range(len(rows)))
    return [int(r[1]) for r in rows]


def hand_pairs(path: Path, dense: bool) -> list[list[int]]:
    pairs = []
    for i, line in enumerate(path.read_text().splitlines()):
        if dense:
            pairs += [[i, j] for j, token in enumerate(line.split("\t")[:-1]) if token == "1"]
        elif line:
            pairs += [[i, int(token)] for token in line.split("\t")]
    return pairs


# -- API on the real files ---------------------------------------------------------------------------
def test_real_result_sets_are_listed_and_found(client: TestClient) -> None:
    sets = client.get(f"{API}/results", params={"folder": REAL}).json()["sets"]
    assert [(s["inliers"], s["n_images"], s["loadable"]) for s in sets] == [(45, 870, True)]
    assert {"img2loc", "loops", "loops_processed", "lc", "dtimes"} <= set(sets[0]["kinds"])
    found = client.get(f"{API}/folders").json()
    assert found["folders"] == [REAL] and found["truncated"] is False
    assert client.get(f"{API}/folders", params={"under": "htmap", "max_depth": 0}).json()["folders"] == []


def test_real_overlay_equals_the_hand_parse(client: TestClient, night: str, shared_data: Path) -> None:
    got = overlay(client, folder=REAL, trajectory=night)
    locs = hand_img2loc(shared_data / REAL / "htmap_img2loc_45.txt")
    pairs = hand_pairs(shared_data / REAL / "htmap_loops_processed_45.txt", dense=False)
    assert pairs == hand_pairs(shared_data / REAL / "htmap_loops_45.txt", dense=True)
    sampled = client.get(f"/api/trajectories/{night}/sample").json()
    assert got["n_poses"] == sampled["count"] == len(locs) == 870
    assert got["sample_index"] == sampled["indices"] and got["sampling"] == {"every_m": 12.0, "every_deg": 15.0}
    assert got["locations"] == locs and got["loop_images"] == pairs and len(pairs) == 21
    index = np.array(got["sample_index"])
    assert got["loop_pairs"] == index[np.array(pairs)].tolist() and got["loop_rgb"] == list(LOOP_RGB)
    colours = np.array(got["colours_rgb"])
    moved = np.diff(locs) != 0
    assert colours.shape == (870, 3) and (colours[1:][moved] != colours[:-1][moved]).any(axis=1).all()
    same = np.array(locs)[:, None] == np.array(locs)[None, :]
    assert (colours[:, None] == colours[None, :]).all(axis=2)[same].all()  # one colour per location
    stats = got["stats"]
    assert stats == location_stats(np.array(locs), Loops.from_rows(_rows(pairs, 870)), 5)
    assert stats["n_locations"] == len(set(locs)) == 84 and stats["loop_count"] == 21
    assert got["evaluation"] is None and got["files"][1].endswith("htmap_loops_processed_45.txt")


def test_t_ci_reaches_the_continuity(client: TestClient, night: str, shared_data: Path) -> None:
    sizes = np.bincount(hand_img2loc(shared_data / REAL / "htmap_img2loc_45.txt"))
    sizes = sizes[sizes > 0]
    stats = overlay(client, folder=REAL, trajectory=night, t_ci=9)["stats"]
    assert stats["t_ci"] == 9 and stats["continuity"] == pytest.approx(np.mean(sizes < 9))


def _rows(pairs: list[list[int]], n: int) -> list[list[int]]:
    rows: list[list[int]] = [[] for _ in range(n)]
    for i, j in pairs:
        rows[i].append(j)
    return rows


# -- evaluation on a generated run -------------------------------------------------------------------
@pytest.mark.parametrize("gt", ["gt/loops_gen.csv", "gt/groundtruth_gen.mat"])
def test_evaluation_of_a_generated_sweep(gen: tuple[TestClient, str], gt: str) -> None:
    client, route = gen
    got = overlay(client, folder="runs", inliers=20, trajectory=route, ground_truth=gt, margin=2)
    assert got["n_poses"] == N_GEN and got["loops_form"] == "dense"
    ev = got["evaluation"]
    # By construction: run 20 has 180 true loops (rows 220-399) and 10 false ones (rows 100-109);
    # run 30 has 50 true ones (rows 250-299); GT rows 200-399 are non-empty.
    assert (ev["tp"], ev["fp"], ev["tn"], ev["fn"]) == (180, 10, 190, 20) and ev["margin"] == 2
    assert ev["precision"] == pytest.approx(180 / 190) and ev["recall"] == pytest.approx(0.9)
    assert ev["recall_at_100_precision"] == pytest.approx(0.25) and ev["sweep"]["run"] == 30
    runs = {r["run"]: (r["tp"], r["fp"], r["tn"], r["fn"]) for r in ev["sweep"]["runs"]}
    assert runs == {20: (180, 10, 190, 20), 30: (50, 0, 200, 150)} and ev["sweep_skipped"] == []


def test_the_margin_reaches_the_protocol(gen: tuple[TestClient, str], gen_root: Path) -> None:
    client, route = gen
    # Loops of rows 300-309 to c = i - 205; GT j lies in [i - 202, i - 198]. The window [c - m, c + m + 1]
    # reaches i - 202 from m = 2 on (docs/htmap_reference.md §4.2), not at m = 1.
    img2loc = np.concatenate([np.arange(200) // 10, np.arange(200) // 10])
    write_results(gen_root / "offset", 5, img2loc, Loops.from_pairs(np.arange(300, 310), np.arange(95, 105), N_GEN))
    tp = {m: overlay(client, folder="offset", trajectory=route, ground_truth="gt/loops_gen.csv",
                     margin=m)["evaluation"]["tp"] for m in (1, 2)}
    assert tp == {1: 0, 2: 10}


def test_ground_truth_of_the_wrong_length_is_422(gen: tuple[TestClient, str]) -> None:
    client, route = gen
    answer = client.post(f"{API}/overlay", json={"folder": "runs", "inliers": 30, "trajectory": route,
                                                "ground_truth": "gt/loops_short.csv"})
    body = answer.json()
    assert answer.status_code == 422 and body["error"] == "ParseError" and body["file"] == "gt/loops_short.csv"
    assert "399" in body["message"] and "400" in body["message"]


def test_results_are_cached_by_file_stamps(gen: tuple[TestClient, str], gen_root: Path) -> None:
    client, route = gen
    folder = gen_root / "restamped"
    write_results(folder, 7, np.zeros(N_GEN, np.int64), Loops.from_rows([[]] * N_GEN))
    assert set(overlay(client, folder="restamped", trajectory=route)["locations"]) == {0}
    write_results(folder, 7, np.arange(N_GEN) // 40, Loops.from_rows([[]] * N_GEN))
    stat = os.stat(folder / "htmap_img2loc_7.txt")
    os.utime(folder / "htmap_img2loc_7.txt", ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert overlay(client, folder="restamped", trajectory=route)["stats"]["n_locations"] == 10


# -- errors ------------------------------------------------------------------------------------------
def test_wrong_image_count_names_both_numbers(client: TestClient, night: str) -> None:
    answer = client.post(f"{API}/overlay", json={"folder": REAL, "trajectory": night, "sampling": {"every_m": 11}})
    body = answer.json()
    assert answer.status_code == 422 and body["error"] == "ParseError"
    assert body["file"] == f"{REAL}/htmap_img2loc_45.txt" and "870 images" in body["message"]
    count = client.get(f"/api/trajectories/{night}/sample", params={"every_m": 11}).json()["count"]
    assert f"{count} sampled poses" in body["message"] and count != 870


@pytest.mark.parametrize(("folder", "line", "reason"), [("bad", 2, "not an integer"), ("empty", None, "empty")])
def test_broken_files_are_parse_errors(gen: tuple[TestClient, str], folder: str, line: int | None,
                                       reason: str) -> None:
    client, route = gen
    answer = client.post(f"{API}/overlay", json={"folder": folder, "trajectory": route})
    body = answer.json()
    assert answer.status_code == 422 and body["error"] == "ParseError", body
    assert body["file"] == f"{folder}/htmap_img2loc_1.txt" and body["line"] == line and reason in body["reason"]


@pytest.mark.parametrize("path", ["../etc", "/etc", "%2e%2e/etc", "htmap/../../x", "a\\..\\b"])
def test_hostile_paths_are_403_and_the_server_goes_on(client: TestClient, night: str, path: str) -> None:
    assert client.get(f"{API}/results", params={"folder": path}).status_code == 403
    assert client.get(f"{API}/folders", params={"under": path}).status_code == 403
    assert client.post(f"{API}/overlay", json={"folder": path, "trajectory": night}).status_code == 403
    gt = client.post(f"{API}/overlay", json={"folder": REAL, "trajectory": night, "ground_truth": path})
    assert gt.status_code == 403
    assert client.get(f"{API}/results", params={"folder": REAL}).status_code == 200


def test_missing_things_are_404_and_bad_requests_422(client: TestClient, night: str) -> None:
    assert client.post(f"{API}/overlay", json={"folder": REAL, "trajectory": "0123456789abcdef"}).status_code == 404
    assert client.post(f"{API}/overlay", json={"folder": "htmap", "trajectory": night}).status_code == 404
    assert client.post(f"{API}/overlay", json={"folder": REAL, "inliers": 99, "trajectory": night}).status_code == 404
    assert client.post(f"{API}/overlay", json={"folder": REAL, "trajectory": night, "t_ci": 0}).status_code == 422
    assert client.post(f"{API}/overlay", json={"folder": REAL, "trajectory": night, "typo": 1}).status_code == 422
