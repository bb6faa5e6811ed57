"""POST/GET /api/trajectories and /poses: load, summary, columns, errors mapped once, parse once."""

from __future__ import annotations

import threading
import time
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.parsers.tum import TumParser
from odoviz_server.registry import Registry, build_registry
from odoviz_server.settings import Settings


class CountingTum(TumParser):
    """TUM under another name, only chosen by name, counting loads and slow enough to race."""

    name = "counting_tum"
    calls = 0
    delay_s = 0.0

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        return 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        type(self).calls += 1
        time.sleep(self.delay_s)
        return super().load(path, conf, progress)


class BuggyParser(TumParser):
    """A parser with a bug: an exception that is not an OdovizError."""

    name = "buggy"

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        return 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        raise IndexError(f"list index out of range in {path}")


def tum_text(n: int, start_s: float = 1305031102.0) -> str:
    t = start_s + np.arange(n) * 0.1
    rows = np.c_[t, np.arange(n) * 0.5, np.sin(np.arange(n)), np.zeros(n), np.zeros((n, 3)), np.ones(n)]
    return "# timestamp tx ty tz qx qy qz qw\n" + "".join(" ".join(f"{v:.6f}" for v in r) + "\n" for r in rows)


@pytest.fixture()
def registry() -> Registry:
    reg = build_registry(use_entry_points=False)
    counting = type("CountingTum", (CountingTum,), {"calls": 0, "delay_s": 0.0})
    module = types.ModuleType("test_parsers")
    module.register = lambda r: (r.add_parser(counting), r.add_parser(BuggyParser))  # type: ignore[attr-defined]
    reg.load_module(module, "test_parsers", "test")
    return reg


@pytest.fixture()
def data(tmp_path: Path) -> Path:
    root = tmp_path / "data"
    (root / "tum").mkdir(parents=True)
    (root / "tum" / "fr1.txt").write_text(tum_text(30))
    lines = tum_text(10).splitlines(keepends=True)
    lines[6] = "1305031102.5 0.1 0.2 0.3 0 0 0\n"  # line 7: 7 fields instead of 8
    (root / "tum" / "broken.txt").write_text("".join(lines))
    return root


@pytest.fixture()
def client(data: Path, tmp_path: Path, registry: Registry) -> TestClient:
    return TestClient(create_app(Settings(data_root=data, state_dir=tmp_path / "state"), registry),
                      raise_server_exceptions=False)


def cache_entries(tmp_path: Path) -> list[Path]:
    return sorted((tmp_path / "state" / "cache").glob("*.npz"))


def test_load_answers_summary_with_id(client: TestClient) -> None:
    r = client.post("/api/trajectories", json={"path": "tum/fr1.txt"})
    assert r.status_code == 200
    s = r.json()
    assert s["parser"] == "tum" and s["poses"] == 30 and s["path"] == "tum/fr1.txt"
    assert len(s["id"]) == 16 and s["from_cache"] is False
    assert client.post("/api/trajectories", json={"path": "tum/fr1.txt"}).json()["from_cache"] is True


def test_summary_and_listing(client: TestClient) -> None:
    traj_id = client.post("/api/trajectories", json={"path": "tum/fr1.txt"}).json()["id"]
    summary = client.get(f"/api/trajectories/{traj_id}").json()
    assert summary["id"] == traj_id and summary["duration_s"] == pytest.approx(2.9)
    assert [s["id"] for s in client.get("/api/trajectories").json()] == [traj_id]


def test_poses_with_field_selection(client: TestClient) -> None:
    traj_id = client.post("/api/trajectories", json={"path": "tum/fr1.txt"}).json()["id"]
    r = client.get(f"/api/trajectories/{traj_id}/poses", params={"fields": "timestamp_s,position"})
    assert r.status_code == 200 and r.headers["content-type"] == "application/json"
    body = r.json()
    assert body["n"] == 30 and list(body["fields"]) == ["timestamp_s", "position"]
    assert body["fields"]["position"][2] == pytest.approx([1.0, np.sin(2), 0.0], abs=1e-6)
    everything = client.get(f"/api/trajectories/{traj_id}/poses").json()["fields"]
    assert {"index", "heading_deg", "orientation_wxyz", "valid"} <= set(everything)
    assert everything["gps_lla"] is None


def test_unknown_pose_field_is_422_listing_valid_ones(client: TestClient) -> None:
    traj_id = client.post("/api/trajectories", json={"path": "tum/fr1.txt"}).json()["id"]
    r = client.get(f"/api/trajectories/{traj_id}/poses", params={"fields": "position,speed"})
    assert r.status_code == 422 and "speed" in r.json()["message"] and "heading_deg" in r.json()["message"]


def test_unknown_id_is_404(client: TestClient) -> None:
    assert client.get("/api/trajectories/0123456789abcdef").status_code == 404
    assert client.get("/api/trajectories/0123456789abcdef/poses").status_code == 404


def test_bad_file_is_422_naming_file_and_line_then_server_still_answers(client: TestClient, data: Path,
                                                                        tmp_path: Path) -> None:
    r = client.post("/api/trajectories", json={"path": "tum/broken.txt", "parser": "tum"})
    assert r.status_code == 422
    err = r.json()
    assert err["error"] == "ParseError" and err["file"] == "tum/broken.txt" and err["line"] == 7
    assert "8" in err["reason"]
    assert str(data) not in r.text and str(tmp_path) not in r.text  # no server paths
    assert cache_entries(tmp_path) == []  # nothing cached from a failed parse
    assert client.post("/api/trajectories", json={"path": "tum/fr1.txt"}).status_code == 200


def test_unexpected_parser_bug_is_500_and_server_keeps_serving(client: TestClient, tmp_path: Path) -> None:
    r = client.post("/api/trajectories", json={"path": "tum/fr1.txt", "parser": "buggy"})
    assert r.status_code == 500 and r.json()["error"] == "InternalError"
    assert "Traceback" not in r.text and str(tmp_path) not in r.text
    assert cache_entries(tmp_path) == []
    assert client.get("/api/parsers").status_code == 200


@pytest.mark.parametrize("body, status, error", [
    ({"path": "tum/fr1.txt", "parser": "nope"}, 422, "UnknownParserError"),
    ({"path": "tum/fr1.txt", "conf": {"bogus": 1}}, 422, "ConfError"),
    ({"path": "tum"}, 422, "ConfError"),
    ({"path": "tum/missing.txt"}, 404, "NotFoundError"),
    ({"path": "../secret.txt"}, 403, "PathError"),
    ({"path": "%2e%2e/secret.txt"}, 403, "PathError"),
    ({"path": "%252e%252e%252fsecret.txt"}, 403, "PathError"),
    ({"path": "/etc/passwd"}, 403, "PathError"),
    ({"path": "tum\\fr1.txt"}, 403, "PathError"),
    ({"path": "tum/fr1.txt\u0000"}, 403, "PathError"),
    ({"path": "C:/x.txt"}, 403, "PathError"),
    ({"parser": "tum"}, 422, "ValidationError"),
    ({"path": "tum/fr1.txt", "extra": 1}, 422, "ValidationError"),
    ({"path": 5}, 422, "ValidationError"),
])
def test_load_errors(client: TestClient, body: dict[str, Any], status: int, error: str) -> None:
    r = client.post("/api/trajectories", json=body)
    assert r.status_code == status and r.json()["error"] == error, r.text


def test_load_through_symlink_out_is_refused(client: TestClient, data: Path, tmp_path: Path) -> None:
    (tmp_path / "outside.txt").write_text(tum_text(5))
    (data / "tum" / "link.txt").symlink_to(tmp_path / "outside.txt")
    r = client.post("/api/trajectories", json={"path": "tum/link.txt"})
    assert r.status_code == 403 and r.json()["error"] == "PathError"


def test_invalid_json_is_422(client: TestClient) -> None:
    r = client.post("/api/trajectories", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and r.json()["error"] == "ValidationError"


def test_concurrent_loads_parse_once(client: TestClient, registry: Registry) -> None:
    counting = registry.parser("counting_tum")
    counting.delay_s = 0.2  # type: ignore[attr-defined]
    start = threading.Barrier(4)
    answers: list[dict[str, Any]] = []

    def post() -> None:
        start.wait()
        answers.append(client.post("/api/trajectories", json={"path": "tum/fr1.txt", "parser": "counting_tum"}).json())

    threads = [threading.Thread(target=post) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counting.calls == 1  # type: ignore[attr-defined]
    assert len({a["id"] for a in answers}) == 1 and sorted(a["from_cache"] for a in answers) == [False, True, True, True]


def test_cache_survives_a_new_app(data: Path, tmp_path: Path, registry: Registry) -> None:
    settings = Settings(data_root=data, state_dir=tmp_path / "state")
    first = TestClient(create_app(settings, registry)).post(
        "/api/trajectories", json={"path": "tum/fr1.txt", "parser": "counting_tum"}).json()
    second = TestClient(create_app(settings, registry)).post(
        "/api/trajectories", json={"path": "tum/fr1.txt", "parser": "counting_tum"}).json()
    assert first["id"] == second["id"] and second["from_cache"] is True
    assert registry.parser("counting_tum").calls == 1  # type: ignore[attr-defined]


def test_corrupt_cache_entry_is_rebuilt_through_the_api(data: Path, tmp_path: Path, registry: Registry) -> None:
    settings = Settings(data_root=data, state_dir=tmp_path / "state")
    body = {"path": "tum/fr1.txt", "parser": "counting_tum"}
    TestClient(create_app(settings, registry)).post("/api/trajectories", json=body)
    (entry,) = cache_entries(tmp_path)
    entry.write_bytes(entry.read_bytes()[:100])
    client = TestClient(create_app(settings, registry))
    r = client.post("/api/trajectories", json=body)
    assert r.status_code == 200 and r.json()["from_cache"] is False and r.json()["poses"] == 30
    assert client.get(f"/api/trajectories/{r.json()['id']}/poses?fields=index").json()["n"] == 30


@pytest.mark.parametrize("relative, parser, poses", [
    ("kitti_odometry/KITTI_00_gt.txt", "kitti", 4541),
    ("oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv", "robotcar_ins", None),
])
def test_real_files(shared_data: Path, tmp_path: Path, relative: str, parser: str, poses: int | None) -> None:
    registry = build_registry(use_entry_points=False)
    if parser not in registry.parsers:
        pytest.skip(f"parser {parser!r} is not registered yet")
    client = TestClient(create_app(Settings(data_root=shared_data, state_dir=tmp_path / "state"), registry),
                        raise_server_exceptions=False)
    r = client.post("/api/trajectories", json={"path": relative})
    assert r.status_code == 200, r.text
    s = r.json()
    assert s["parser"] == parser and s["path"] == relative
    assert str(shared_data) not in r.text and not any(f.startswith("/") for f in s["source_files"])
    if poses is not None:
        assert s["poses"] == poses
    columns = client.get(f"/api/trajectories/{s['id']}/poses", params={"fields": "position,valid"}).json()
    assert columns["n"] == s["poses"] and len(columns["fields"]["position"]) == s["poses"]
