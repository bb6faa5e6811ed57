"""``odoviz jobs``: in-process mode on a state folder, and --server mode against a real server."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest

from odoviz_server.cli.job_commands import follow, parse_inputs, parse_params
from odoviz_server.cli.main import main
from odoviz_server.errors import ConfError

TRAJECTORY = "kitti/poses/00.txt"


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from odoviz_server.demo import generate

    return generate(tmp_path_factory.mktemp("demo") / "demo", images=False)


def run(capsys: Any, *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def test_kinds(capsys, tmp_path, demo):
    code, out, _ = run(capsys, "jobs", "kinds", "--state-dir", str(tmp_path), "--data", str(demo))
    assert code == 0 and "sample" in out and "inputs: trajectory" in out
    code, out, _ = run(capsys, "jobs", "kinds", "--state-dir", str(tmp_path), "--data", str(demo), "--json")
    assert "every_m" in {k["name"]: k for k in orjson.loads(out)}["sample"]["params_schema"]["properties"]


def test_submit_runs_the_job_in_process_then_list_show_and_cancel_see_it(capsys, tmp_path, demo):
    state = str(tmp_path / "state")
    common = ("--state-dir", state, "--data", str(demo))
    code, out, err = run(capsys, "jobs", "submit", "sample", *common, "--param", "every_m=5",
                         "--input", str(demo / TRAJECTORY))  # an absolute path inside the root is accepted
    assert code == 0, err
    summary = orjson.loads(out)
    assert summary["trajectory"] == TRAJECTORY and summary["every_m"] == 5.0 and summary["count"] > 0
    job_id = err.split()[1]
    assert (tmp_path / "state" / "jobs" / job_id / "result" / "sampled_poses.json").is_file()
    code, out, _ = run(capsys, "jobs", "list", *common, "--json")
    assert [(r["id"], r["status"]) for r in orjson.loads(out)] == [(job_id, "succeeded")]
    code, out, _ = run(capsys, "jobs", "list", *common, "--status", "failed")
    assert code == 0 and out == ""
    code, out, _ = run(capsys, "jobs", "show", job_id, *common)
    assert code == 0 and "succeeded" in out and f"jobs/{job_id}/result" in out and "kept" in out
    code, out, _ = run(capsys, "jobs", "cancel", job_id, *common)
    assert code == 0 and "succeeded" in out  # finished: unchanged
    code, out, _ = run(capsys, "jobs", "delete", job_id, *common)
    assert code == 0 and "deleted" in out and not (tmp_path / "state" / "jobs" / job_id).exists()
    code, _, err = run(capsys, "jobs", "show", job_id, *common)
    assert code == 2 and "no job" in err


def test_bad_submissions_exit_2_with_the_reason(capsys, tmp_path, demo):
    common = ("--state-dir", str(tmp_path), "--data", str(demo))
    code, _, err = run(capsys, "jobs", "submit", "sample", *common, "--param", "every_m=-3", "--input", TRAJECTORY)
    assert code == 2 and "params.every_m" in err
    code, _, err = run(capsys, "jobs", "submit", "nope", *common)
    assert code == 2 and "unknown job kind 'nope'" in err
    code, _, err = run(capsys, "jobs", "submit", "sample", *common, "--input", "../outside.txt")
    assert code == 2 and "'..' is not allowed" in err
    code, _, err = run(capsys, "jobs", "show", "f" * 32, *common)
    assert code == 2 and "no job" in err


def test_a_failed_job_exits_1_with_its_error(capsys, tmp_path, demo):
    code, _, err = run(capsys, "jobs", "submit", "sample", "--state-dir", str(tmp_path), "--data", str(demo),
                       "--input", "README.txt")  # not a trajectory: the parser refuses it in the worker
    assert code == 1 and "failed" in err


def test_param_and_input_parsing():
    assert parse_params(["n=3", "x=1.5", "name=kitti", "conf={\"a\": 1}", "every_deg=inf", "empty="]) == \
        {"n": 3, "x": 1.5, "name": "kitti", "conf": {"a": 1}, "every_deg": "inf", "empty": ""}
    with pytest.raises(ConfError, match="KEY=VALUE"):
        parse_params(["novalue"])
    assert parse_inputs(["trajectory=a/b.txt"], None) == {"trajectory": "a/b.txt"}
    assert parse_inputs(["runs/a=b/x.csv"], None) == ["runs/a=b/x.csv"]  # '=' inside a path is not a name
    assert parse_inputs(["/root/x/y.txt"], Path("/root/x")) == ["y.txt"]
    with pytest.raises(ConfError, match="not both"):
        parse_inputs(["a=x", "y"], None)


def test_ctrl_c_while_waiting_cancels_the_job():
    class FakeJobs:
        remote = True

        def __init__(self) -> None:
            self.calls: list[str] = []

        def get(self, job_id: str) -> dict[str, Any]:
            self.calls.append("get")
            if self.calls.count("get") == 1:
                raise KeyboardInterrupt
            return record | {"status": "cancelled"}

        def cancel(self, job_id: str) -> dict[str, Any]:
            self.calls.append("cancel")
            return record | {"cancel_requested": True}

    record = {"id": "a" * 32, "kind": "steps", "status": "running", "progress": 0.5, "message": ""}
    jobs = FakeJobs()
    assert follow(jobs, record, poll_s=0.0)["status"] == "cancelled"
    assert jobs.calls == ["get", "cancel", "get"]


@pytest.fixture()
def server(tmp_path: Path, demo: Path) -> Iterator[str]:
    import uvicorn

    from odoviz_server.app import create_app
    from odoviz_server.settings import Settings

    app = create_app(Settings(data_root=demo, state_dir=tmp_path / "server-state"))
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=0, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    end = time.monotonic() + 30
    while not srv.started and time.monotonic() < end:
        time.sleep(0.02)
    port = srv.servers[0].sockets[0].getsockname()[1]
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(timeout=30)


def test_server_mode_goes_through_the_http_api(capsys, server):
    code, out, err = run(capsys, "jobs", "submit", "sample", "--server", server, "--param", "every_m=5",
                         "--input", f"trajectory={TRAJECTORY}", "--wait")
    assert code == 0, err
    assert orjson.loads(out)["count"] > 0
    job_id = err.split()[1]
    code, out, _ = run(capsys, "jobs", "list", "--server", server, "--json")
    assert orjson.loads(out)[0]["id"] == job_id
    code, out, _ = run(capsys, "jobs", "delete", job_id, "--server", server)
    assert code == 0 and "deleted" in out
    code, _, err = run(capsys, "jobs", "delete", job_id, "--server", server)
    assert code == 2 and "server answered 404" in err
    code, out, _ = run(capsys, "jobs", "submit", "sample", "--server", server, "--input", TRAJECTORY)
    assert code == 0 and len(out.strip()) == 32  # without --wait: just the id
    code, _, err = run(capsys, "jobs", "submit", "sample", "--server", server, "--input", "../x")
    assert code == 2 and "server answered 403" in err
    code, _, err = run(capsys, "jobs", "kinds", "--server", "http://127.0.0.1:9")
    assert code == 2 and "cannot reach the server" in err
