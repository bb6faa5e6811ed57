"""kill -9 of `odoviz serve` while jobs run, then a restart on the same state folder (docs/deploy.md):
the jobs that were running or queued end `interrupted`, their partial files are never served, the
orphaned worker processes exit, and a job that had succeeded before keeps its result."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

SLOW_KIND = '''
import time
from pydantic import BaseModel, ConfigDict, Field
from odoviz_server.jobs.kinds import JobKind

class Params(BaseModel):
    model_config = ConfigDict(extra="forbid")
    steps: int = Field(ge=1)

class SlowWrite(JobKind):
    """Writes a line, reports progress, sleeps: a job that is half-written for as long as it runs."""
    name = "slow_write"
    description = "test: writes part.txt line by line"
    params_model = Params

    def run(self, params, inputs, workdir, reporter):
        with (workdir / "part.txt").open("w") as out:
            for i in range(params.steps):
                out.write(f"line {i}\\n")
                out.flush()
                reporter.progress(i / params.steps, f"line {i}")
                reporter.check_cancelled()
                time.sleep(0.05)
        return {"lines": params.steps}

def register(registry):
    registry.add_job_kind(SlowWrite)
'''


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(check: Callable[[], Any], what: str, timeout_s: float = 60) -> Any:
    """``check()``'s first truthy value, polled (bounded: a hang fails with ``what``, no timing is measured)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.1)
    pytest.fail(f"timed out waiting for {what}")


def children(pid: int) -> set[int]:
    """Process ids whose parent is ``pid`` (Linux /proc)."""
    found = set()
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                found.add(int(entry.name))
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@contextmanager
def server(root: Path, state: Path, plugins: Path) -> Iterator[tuple[subprocess.Popen[bytes], httpx.Client]]:
    port = free_port()
    env = {**os.environ, "ODOVIZ_TILES": "off", "ODOVIZ_JOB_WORKERS": "2"}
    proc = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(root), "--port",
                             str(port), "--state-dir", str(state), "--plugins-dir", str(plugins)],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30)

    def up() -> bool:
        assert proc.poll() is None, f"odoviz serve exited with {proc.returncode}"
        try:
            return client.get("/api/jobs/kinds").status_code == 200
        except httpx.TransportError:
            return False

    try:
        wait_until(up, "odoviz serve to answer")
        yield proc, client
    finally:
        client.close()
        if proc.poll() is None:
            proc.terminate()
            proc.wait(15)


@pytest.mark.skipif(not Path("/proc/self/stat").is_file(), reason="reads worker processes from Linux /proc")
def test_kill_9_during_jobs_then_restart(tmp_path):
    root, state, plugins = tmp_path / "data", tmp_path / "state", tmp_path / "plugins"
    root.mkdir()
    plugins.mkdir()
    (plugins / "slow_kind.py").write_text(SLOW_KIND)

    with server(root, state, plugins) as (proc, c):
        def submit(steps: int) -> str:
            r = c.post("/api/jobs", json={"kind": "slow_write", "params": {"steps": steps}})
            assert r.status_code == 202, r.text
            return str(r.json()["id"])

        done = submit(3)
        wait_until(lambda: c.get(f"/api/jobs/{done}").json()["status"] == "succeeded", "the short job")
        slow = [submit(100_000) for _ in range(3)]  # two workers: two run, one waits
        wait_until(lambda: [c.get(f"/api/jobs/{j}").json()["status"] for j in slow].count("running") == 2
                   and all((state / "jobs" / j / "work" / "part.txt").is_file() for j in slow[:2]),
                   "two jobs writing")
        workers = children(proc.pid)
        assert workers, "the job workers are child processes of the server"
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(15) == -signal.SIGKILL
        # A worker notices its parent is gone (its pipe breaks on the next progress) and exits.
        wait_until(lambda: not any(alive(pid) for pid in workers), "the orphaned workers to exit")

    with server(root, state, plugins) as (_, c):
        records = {r["id"]: r for r in c.get("/api/jobs").json()}
        assert [records[j]["status"] for j in slow] == ["interrupted"] * 3
        assert all(records[j]["finished_at"] for j in slow)
        for job in slow:
            assert c.get(f"/api/jobs/{job}/result").status_code == 409
            assert c.get(f"/api/jobs/{job}/files/part.txt").status_code == 409
            assert not (state / "jobs" / job / "result").exists()  # never published
        assert (state / "jobs" / slow[0] / "work" / "part.txt").is_file()  # kept for a look, not served
        assert records[done]["status"] == "succeeded"
        assert c.get(f"/api/jobs/{done}/result").json()["summary"] == {"lines": 3}
        # The server works on: a new job runs to the end.
        again = c.post("/api/jobs", json={"kind": "slow_write", "params": {"steps": 2}}).json()["id"]
        wait_until(lambda: c.get(f"/api/jobs/{again}").json()["status"] == "succeeded", "a job after the restart")
