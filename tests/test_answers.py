"""Answers kept encoded (api/answers.py, model/bytes_lru.py) and the store's cheap lookups: a repeated
sampling, match or poses request is answered without computing again, an error is never kept, an
unknown id stays 404; a cached thumbnail is answered on the event loop with its ETag; a reopen of an
unchanged file does not sniff it again, a changed one does."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_api_images import load as load_robotcar
from test_api_images import write_robotcar_run

from odoviz_server.api import curation_routes, image_routes, trajectory_routes
from odoviz_server.app import create_app
from odoviz_server.errors import NotFoundError
from odoviz_server.model.bytes_lru import BytesLRU
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

KITTI = "kitti_odometry/KITTI_00_gt.txt"


def test_the_lru_is_bounded_in_bytes_and_drops_the_least_recent() -> None:
    lru = BytesLRU(10)
    lru.put("a", b"1234")
    lru.put("b", b"1234")
    assert lru.get("a") == b"1234"  # a is now the most recent
    lru.put("c", b"1234")  # 12 bytes: b goes
    assert lru.get("b") is None and lru.get("a") == b"1234" and lru.get("c") == b"1234"
    assert lru.nbytes == 8 and len(lru) == 2
    lru.put("a", b"123456")  # replacing a value counts only the new one
    assert lru.nbytes == 10 and len(lru) == 2
    lru.put("big", b"x" * 11)  # longer than the bound: not kept, nothing dropped for it
    assert lru.get("big") is None and lru.nbytes == 10


@pytest.fixture()
def client(shared_data: Path, tmp_path: Path) -> TestClient:
    settings = Settings(data_root=shared_data, state_dir=tmp_path / "state")
    return TestClient(create_app(settings), raise_server_exceptions=False)


def counting(monkeypatch: pytest.MonkeyPatch, owner: Any, name: str) -> list[int]:
    """Replace ``owner.name`` with a wrapper counting its calls; the list's length is the count."""
    calls: list[int] = []
    real = getattr(owner, name)

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(owner, name, wrapper)
    return calls


def load_id(client: TestClient, path: str) -> str:
    answer = client.post("/api/trajectories", json={"path": path})
    assert answer.status_code == 200, answer.text
    return str(answer.json()["id"])


def test_a_repeated_sampling_and_poses_request_is_answered_from_memory(
        client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    kitti = load_id(client, KITTI)
    samplings = counting(monkeypatch, curation_routes, "sampled")
    columns = counting(monkeypatch, trajectory_routes, "pose_columns")
    url = f"/api/trajectories/{kitti}/sample"
    first = client.get(url, params={"every_m": 5})
    assert first.status_code == 200 and client.get(url, params={"every_m": 5}).content == first.content
    assert len(samplings) == 1
    assert client.get(url, params={"every_m": 6}).json()["count"] < first.json()["count"]  # another key
    assert len(samplings) == 2
    poses = client.get(f"/api/trajectories/{kitti}/poses", params={"fields": "position"})
    n = len(client.app.state.store.get(kitti).trajectory)  # type: ignore[attr-defined]
    assert poses.status_code == 200 and poses.json()["n"] == n and list(poses.json()["fields"]) == ["position"]
    assert client.get(f"/api/trajectories/{kitti}/poses", params={"fields": "position"}).content == poses.content
    assert len(columns) == 1
    bad = client.get(f"/api/trajectories/{kitti}/poses", params={"fields": "no_such"})
    assert bad.status_code == 422 and client.get(f"/api/trajectories/{kitti}/poses",
                                                  params={"fields": "no_such"}).status_code == 422
    assert len(columns) == 3  # an error is computed again each time: never kept
    assert client.get("/api/trajectories/0123456789abcdef/poses").status_code == 404


def test_a_repeated_match_is_answered_from_memory(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    day = load_id(client, "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv")
    night = load_id(client, "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv")
    matches = counting(monkeypatch, curation_routes.curation, "match")
    body = {"reference": day, "targets": [night], "sampling": {"every_m": 10}}
    first = client.post("/api/curation/match", json=body)
    assert first.status_code == 200, first.text
    assert client.post("/api/curation/match", json=body).content == first.content and len(matches) == 1
    assert client.post("/api/curation/match", json={**body, "params": {"tau_loss": 8}}).status_code == 200
    assert len(matches) == 2  # other parameters, another answer
    explicit = {**body, "queries": [0, 5, 10]}
    assert client.post("/api/curation/match", json=explicit).status_code == 200
    assert client.post("/api/curation/match", json=explicit).status_code == 200
    assert len(matches) == 4  # explicit positions are not kept
    bad = {**body, "params": {"no_such": 1.0}}
    assert client.post("/api/curation/match", json=bad).status_code == 422
    assert client.post("/api/curation/match", json=bad).status_code == 422
    assert client.post("/api/curation/match", json={**body, "targets": ["0123456789abcdef"]}).status_code == 404


def test_a_cached_thumbnail_is_answered_without_a_thread(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    root = tmp_path / "data"
    write_robotcar_run(root / "oxford_robotcar" / "run")
    app = create_app(Settings(data_root=root, state_dir=tmp_path / "state"), build_registry(use_entry_points=False))
    with TestClient(app, raise_server_exceptions=False) as client:
        traj = load_robotcar(client)
        hops = counting(monkeypatch, image_routes, "run_in_threadpool")
        url = f"/api/trajectories/{traj}/image/0"
        first = client.get(url, params={"max_size": 32})
        assert first.status_code == 200 and len(hops) == 1  # decoded in the pool
        again = client.get(url, params={"max_size": 32})
        assert again.content == first.content and again.headers["etag"] == first.headers["etag"]
        revalidated = client.get(url, params={"max_size": 32}, headers={"If-None-Match": first.headers["etag"]})
        assert revalidated.status_code == 304 and len(hops) == 1  # both from the cache, on the loop
        image = next((root / "oxford_robotcar" / "run" / "stereo" / "centre").glob("*.png"))
        stat = image.stat()
        os.utime(image, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))  # a changed file: another key
        changed = client.get(url, params={"max_size": 32})
        assert changed.status_code == 200 and changed.headers["etag"] != first.headers["etag"] and len(hops) == 2
        assert client.get(f"/api/trajectories/{traj}/image/999").status_code == 422  # checked on the loop too


def test_a_reopen_sniffs_an_unchanged_file_once(shared_data: Path, tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    registry = build_registry(use_entry_points=False)
    source = tmp_path / "kitti" / "poses" / "00.txt"
    source.parent.mkdir(parents=True)
    source.write_bytes((shared_data / KITTI).read_bytes())
    store = TrajectoryStore(registry, tmp_path / "cache", data_root=tmp_path)
    sniffs = counting(monkeypatch, registry, "detect")
    first = store.open(source)
    assert store.open(source).id == first.id and len(sniffs) == 1
    assert store.in_memory(first.id) is not None and store.in_memory("0123456789abcdef") is None
    store.check_known(first.id)
    with pytest.raises(NotFoundError, match="no loaded trajectory"):
        store.check_known("0123456789abcdef")
    assert store.loaded_now(source) is not None and store.loaded_now(source).id == first.id  # type: ignore[union-attr]
    stat = source.stat()
    os.utime(source, ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    assert store.loaded_now(source) is None and len(sniffs) == 1  # changed: not in memory, and not sniffed here
    assert store.open(source).parser.name == "kitti" and len(sniffs) == 2  # changed stamp: sniffed again


def test_loading_a_trajectory_in_memory_takes_no_thread(client: TestClient, monkeypatch: pytest.MonkeyPatch) -> None:
    hops = counting(monkeypatch, trajectory_routes, "run_in_threadpool")
    first = client.post("/api/trajectories", json={"path": KITTI})
    assert first.status_code == 200 and first.json()["from_cache"] is False and len(hops) == 1
    again = client.post("/api/trajectories", json={"path": KITTI})
    assert again.json() == {**first.json(), "from_cache": True} and len(hops) == 1
    assert client.post("/api/trajectories", json={"path": KITTI, "conf": {"no_such": 1}}).status_code == 422
