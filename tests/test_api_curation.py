"""Curation endpoints on real files: sampling for a slider, matching two real traversals, errors as 422."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.curation.matching import MatchParams, match_poses
from odoviz_server.curation.sampling import adaptive_sample
from odoviz_server.settings import Settings

KITTI = "kitti_odometry/KITTI_00_gt.txt"
DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"


@pytest.fixture(scope="module")
def client(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    settings = Settings(data_root=shared_data, state_dir=tmp_path_factory.mktemp("state"))
    return TestClient(create_app(settings), raise_server_exceptions=False)


def load(client: TestClient, path: str) -> dict:
    answer = client.post("/api/trajectories", json={"path": path})
    assert answer.status_code == 200, answer.text
    return answer.json()


def test_sampling_with_parser_defaults_and_overrides(client: TestClient) -> None:
    kitti = load(client, KITTI)
    store = client.app.state.store  # type: ignore[attr-defined]
    trajectory = store.get(kitti["id"]).trajectory
    default = client.get(f"/api/trajectories/{kitti['id']}/sample").json()
    assert default["every_m"] == 10.0 and default["every_deg"] is None  # KITTI: 10 m, ∞
    assert default["indices"] == adaptive_sample(trajectory, 10.0, math.inf, (0, 2)).tolist()
    assert 330 <= default["count"] <= 380  # 3.7 km at 10 m
    denser = client.get(f"/api/trajectories/{kitti['id']}/sample", params={"every_m": 5, "every_deg": 15}).json()
    assert denser["count"] > default["count"] and denser["every_deg"] == 15
    uniform = client.get(f"/api/trajectories/{kitti['id']}/sample", params={"every_m": 5, "every_deg": "inf"}).json()
    assert uniform["count"] < denser["count"] and uniform["every_deg"] is None


@pytest.mark.parametrize("params", [{"every_m": -1}, {"every_m": "nan"}, {"every_deg": -5}, {"every_m": "ten"}])
def test_invalid_sampling_parameters_are_422(client: TestClient, params: dict) -> None:
    kitti = load(client, KITTI)
    answer = client.get(f"/api/trajectories/{kitti['id']}/sample", params=params)
    assert answer.status_code == 422, answer.text
    assert "every_" in answer.json()["message"]


def test_unknown_trajectory_is_404(client: TestClient) -> None:
    assert client.get("/api/trajectories/0123456789abcdef/sample").status_code == 404


def test_matching_two_real_robotcar_runs(client: TestClient) -> None:
    day, night = load(client, DAY), load(client, NIGHT)
    answer = client.post("/api/curation/match", json={"reference": day["id"], "targets": [night["id"]]})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    (target,) = body["targets"]
    assert target["target"] == night["id"] and target["matched"] > 0.5 * len(body["queries"])
    # The same as calling the pure functions directly.
    store = client.app.state.store  # type: ignore[attr-defined]
    reference, other = store.get(day["id"]).trajectory, store.get(night["id"]).trajectory
    queries = adaptive_sample(reference, 12.0, 15.0)
    assert body["queries"] == queries.tolist()
    direct = match_poses(reference, queries, other, MatchParams())
    assert target["matches"] == direct.matches.tolist()
    matched_dm = [d for d in target["delta_m"] if d is not None]
    assert max(matched_dm) <= 10.0  # α·Δd alone must stay within τ_loss = 10


def test_match_with_explicit_queries_and_params(client: TestClient) -> None:
    day, night = load(client, DAY), load(client, NIGHT)
    body = {"reference": day["id"], "targets": [night["id"]], "queries": [0, 10, 20], "params": {"tau_loss": 5}}
    answer = client.post("/api/curation/match", json=body).json()
    assert answer["queries"] == [0, 10, 20] and answer["params"]["tau_loss"] == 5
    losses = [v for v in answer["targets"][0]["loss"] if v is not None]
    assert all(v <= 5 for v in losses)


@pytest.mark.parametrize("change, word", [
    ({"targets": []}, "targets"),
    ({"params": {"tau_loss": -1}}, "tau_loss"),
    ({"params": {"bogus": 1}}, "bogus"),
    ({"queries": [10**9]}, "queries"),
])
def test_bad_match_requests_are_422(client: TestClient, change: dict, word: str) -> None:
    day, night = load(client, DAY), load(client, NIGHT)
    body = {"reference": day["id"], "targets": [night["id"]], **change}
    answer = client.post("/api/curation/match", json=body)
    assert answer.status_code == 422, answer.text
    assert word in answer.text


def test_gps_against_local_frame_is_a_clear_422(client: TestClient) -> None:
    day, kitti = load(client, DAY), load(client, KITTI)
    answer = client.post("/api/curation/match", json={"reference": day["id"], "targets": [kitti["id"]]})
    assert answer.status_code == 422 and "GPS" in answer.json()["message"]
    assert client.get("/api/parsers").status_code == 200  # still serving


def test_sampling_steps_are_memoised(client: TestClient) -> None:
    kitti = load(client, KITTI)
    memo = client.app.state.memo  # type: ignore[attr-defined]
    client.get(f"/api/trajectories/{kitti['id']}/sample")
    size = len(memo)
    for every_m in np.linspace(1, 30, 5):
        assert client.get(f"/api/trajectories/{kitti['id']}/sample", params={"every_m": every_m}).status_code == 200
    assert len(memo) == size


def test_location_classes_of_two_real_runs(client: TestClient) -> None:
    from odoviz_server.curation.locations import discretise

    day, night = load(client, DAY), load(client, NIGHT)
    answer = client.post("/api/curation/locations", json={"reference": day["id"], "targets": [night["id"]]})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    store = client.app.state.store  # type: ignore[attr-defined]
    ids = discretise(store.get(day["id"]).trajectory, 1.0, 15.0)
    assert body["location_ids"] == ids.tolist() and body["n_locations"] == int(ids.max()) + 1
    assert body["n_classes"] == -(-body["n_locations"] // 10)  # g+ = 10 consecutive locations per class
    assert sum(body["class_sizes"]) == body["items"] and body["matched"][0] > 0


@pytest.mark.parametrize("kind", ["sampled_poses", "correspondences", "location_classes"])
def test_exports_download_with_provenance_and_load_back(client: TestClient, kind: str, tmp_path: Path,
                                                        shared_data: Path) -> None:
    from odoviz_server.curation.exports import read_export

    day, night = load(client, DAY), load(client, NIGHT)
    answer = client.post("/api/curation/export", json={"kind": kind, "reference": day["id"], "targets": [night["id"]]})
    assert answer.status_code == 200, answer.text
    assert answer.headers["content-disposition"].startswith("attachment;")
    assert str(shared_data) not in answer.text  # paths relative to the data root, never the server's
    saved = tmp_path / "export.json"
    saved.write_bytes(answer.content)
    record = read_export(saved)
    assert record == answer.json() and record["kind"] == kind
    sources = [t["source"] for t in record["provenance"]["traversals"]]
    assert sources[0] == DAY and (kind == "sampled_poses" or sources[1] == NIGHT)
    if kind == "correspondences":
        assert record["classes_and_imagePaths"] and record["matched_per_target"][0] > 0


def test_export_of_an_unknown_kind_is_422(client: TestClient) -> None:
    day = load(client, DAY)
    answer = client.post("/api/curation/export", json={"kind": "bogus", "reference": day["id"]})
    assert answer.status_code == 422
