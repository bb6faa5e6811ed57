"""/api/jobs with TestClient: the built-in sample kind on the demo trajectory end to end, errors,
cancel, result confinement, and a job kind registered by a plugin file."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from test_jobs_runner import StepsKind

from odoviz_server.app import create_app
from odoviz_server.curation.exports import read_export
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

DEADLINE_S = 60.0
TRAJECTORY = "kitti/poses/00.txt"


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from odoviz_server.demo import generate

    return generate(tmp_path_factory.mktemp("demo") / "demo", images=False)


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory, demo: Path) -> Iterator[TestClient]:
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    settings = Settings(data_root=demo, state_dir=tmp_path_factory.mktemp("state"))
    with TestClient(create_app(settings, registry)) as c:
        yield c


def wait_final(client: TestClient, job_id: str) -> dict[str, Any]:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        record = client.get(f"/api/jobs/{job_id}").json()
        if record["status"] not in ("queued", "running"):
            return record
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} did not finish")


def test_kinds_list_names_schemas_and_inputs(client):
    kinds = {k["name"]: k for k in client.get("/api/jobs/kinds").json()}
    assert {"sample", "steps"} <= set(kinds)
    assert {"every_m", "every_deg", "parser", "conf"} <= set(kinds["sample"]["params_schema"]["properties"])
    assert kinds["sample"]["inputs"][0]["name"] == "trajectory"


def test_sample_job_end_to_end(client, tmp_path):
    answer = client.post("/api/jobs", json={"kind": "sample", "params": {"every_m": 5},
                                            "inputs": {"trajectory": TRAJECTORY}})
    assert answer.status_code == 202, answer.text
    submitted = answer.json()
    assert submitted["status"] in ("queued", "running") and submitted["inputs"] == {"trajectory": TRAJECTORY}
    record = wait_final(client, submitted["id"])
    assert record["status"] == "succeeded", record
    assert record["progress"] == 1.0 and record["log_tail"] and record["created_at"].endswith("+00:00")
    result = client.get(f"/api/jobs/{submitted['id']}/result").json()
    assert result["files"] == ["sampled_poses.json"] and result["summary"]["every_m"] == 5.0
    assert result["summary"]["trajectory"] == TRAJECTORY and 0 < result["summary"]["count"] < result["summary"]["total_poses"]
    file = client.get(f"/api/jobs/{submitted['id']}/files/sampled_poses.json")
    assert file.status_code == 200
    record_json = file.json()
    assert record_json["kind"] == "sampled_poses" and record_json["count"] == result["summary"]["count"]
    saved = tmp_path / "sampled_poses.json"
    saved.write_bytes(file.content)
    assert read_export(saved)["count"] == record_json["count"]  # a valid export record (docs/exports.md)
    listed = client.get("/api/jobs", params={"status": "succeeded", "kind": "sample"}).json()
    assert listed[0]["id"] == submitted["id"]


def test_result_files_are_confined_to_the_result_folder(client):
    job_id = client.post("/api/jobs", json={"kind": "steps", "params": {"n": 1}}).json()["id"]
    assert wait_final(client, job_id)["status"] == "succeeded"
    assert client.get(f"/api/jobs/{job_id}/files/count.txt").text == "1"
    assert client.get(f"/api/jobs/{job_id}/files/%2e%2e/log.txt").status_code == 403
    assert client.get(f"/api/jobs/{job_id}/files/..%2f..%2fjobs.sqlite3").status_code == 403
    assert client.get(f"/api/jobs/{job_id}/files/nope.txt").status_code == 404


def test_errors(client):
    bad_kind = client.post("/api/jobs", json={"kind": "nope"})
    assert bad_kind.status_code == 422 and bad_kind.json()["error"] == "ConfError" and "nope" in bad_kind.json()["message"]
    bad_param = client.post("/api/jobs", json={"kind": "sample", "params": {"every_m": -1},
                                               "inputs": {"trajectory": TRAJECTORY}})
    assert bad_param.status_code == 422 and "params.every_m" in bad_param.json()["message"]
    assert client.post("/api/jobs", json={"kind": "sample"}).status_code == 422  # missing input
    hostile = client.post("/api/jobs", json={"kind": "sample", "inputs": {"trajectory": "../../etc/passwd"}})
    assert hostile.status_code == 403 and hostile.json()["error"] == "PathError"
    assert client.post("/api/jobs", json={"kind": "sample", "inputs": ["kitti/none.txt"]}).status_code == 404
    assert client.get("/api/jobs/" + "0" * 32).status_code == 404
    assert client.post("/api/jobs/" + "0" * 32 + "/cancel").status_code == 404
    assert client.get("/api/jobs", params={"status": "bogus"}).status_code == 422


def test_cancel_and_no_result_for_an_unfinished_job(client):
    job_id = client.post("/api/jobs", json={"kind": "steps", "params": {"n": 3, "block": True}}).json()["id"]
    end = time.monotonic() + DEADLINE_S
    while client.get(f"/api/jobs/{job_id}").json()["status"] != "running" and time.monotonic() < end:
        time.sleep(0.02)
    unfinished = client.get(f"/api/jobs/{job_id}/result")
    assert unfinished.status_code == 409 and unfinished.json()["error"] == "JobStateError"
    assert client.get(f"/api/jobs/{job_id}/files/count.txt").status_code == 409
    assert client.post(f"/api/jobs/{job_id}/cancel").status_code == 200
    assert wait_final(client, job_id)["status"] == "cancelled"
    assert client.get(f"/api/jobs/{job_id}/result").status_code == 409


def test_delete_forgets_a_finished_job_and_its_files(client):
    running = client.post("/api/jobs", json={"kind": "steps", "params": {"n": 3, "block": True}}).json()["id"]
    end = time.monotonic() + DEADLINE_S
    while client.get(f"/api/jobs/{running}").json()["status"] != "running" and time.monotonic() < end:
        time.sleep(0.02)
    refused = client.delete(f"/api/jobs/{running}")
    assert refused.status_code == 409 and "cancel it" in refused.json()["message"]
    client.post(f"/api/jobs/{running}/cancel")
    assert wait_final(client, running)["status"] == "cancelled"
    done = client.post("/api/jobs", json={"kind": "steps", "params": {"n": 1}}).json()["id"]
    assert wait_final(client, done)["status"] == "succeeded"
    folder = client.app.state.jobs.job_dir(done)
    assert (folder / "result").is_dir()
    assert client.delete(f"/api/jobs/{done}").status_code == 204
    assert client.get(f"/api/jobs/{done}").status_code == 404 and not folder.exists()
    assert client.delete(f"/api/jobs/{done}").status_code == 404
    assert client.delete(f"/api/jobs/{running}").status_code == 204  # cancelled is final too


PLUGIN = '''
from odoviz_server.jobs import JobKind

class Echo(JobKind):
    name = "echo"
    description = "echo the inputs"

    def run(self, params, inputs, workdir, reporter):
        (workdir / "echo.txt").write_text("hi")
        return {"ok": True}

def register(registry):
    registry.add_job_kind(Echo)
'''


def test_a_plugin_file_registers_a_kind_that_runs_in_a_worker(tmp_path, demo):
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    (plugins / "echo_jobs.py").write_text(PLUGIN)
    settings = Settings(data_root=demo, state_dir=tmp_path / "state", plugin_dirs=[plugins])
    with TestClient(create_app(settings, build_registry([plugins], use_entry_points=False))) as c:
        assert "echo" in {k["name"] for k in c.get("/api/jobs/kinds").json()}
        job_id = c.post("/api/jobs", json={"kind": "echo"}).json()["id"]
        assert wait_final(c, job_id)["status"] == "succeeded"
        assert c.get(f"/api/jobs/{job_id}/files/echo.txt").text == "hi"
        provided = {p["name"]: p["provides"] for p in c.get("/api/plugins").json()}
        assert "job kind:echo" in provided["echo_jobs"]
