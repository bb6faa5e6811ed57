"""The job runner with real worker processes: progress and log, cancel (cooperative and hard),
crashes, the concurrency bound, atomic results. The test kinds below are imported by the worker
processes (spawn passes this test session's sys.path on)."""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Literal

import pytest
from pydantic import BaseModel, ConfigDict

from odoviz_server.errors import ConfError, NotFoundError, PathError, PluginError
from odoviz_server.jobs import JobKind, JobRecord, JobRunner, JobStateError
from odoviz_server.jobs.kinds import InputSpec
from odoviz_server.settings import Settings

DEADLINE_S = 60.0  # only so that a broken runner fails the test instead of hanging it


class StepsParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    n: int = 3
    step_s: float = 0.0
    ignore_cancel: bool = False
    block: bool = False  # after the first step, wait for cancel (or forever when ignoring it)


class StepsKind(JobKind):
    """Counts to n with progress and a log line per step; writes count.txt."""

    name = "steps"
    description = "test kind: count with progress"
    params_model = StepsParams

    def run(self, params: StepsParams, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        for i in range(params.n):
            reporter.progress(i / params.n, f"step {i}")
            reporter.log(f"step {i}")
            if params.block:
                while params.ignore_cancel or not reporter.cancelled():
                    time.sleep(0.01)
                reporter.log("stopping")
            if not params.ignore_cancel:
                reporter.check_cancelled()
            time.sleep(params.step_s)
        (workdir / "count.txt").write_text(str(params.n))
        reporter.progress(1.0, "counted")
        return {"count": params.n, "pid": os.getpid()}


class CrashParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    mode: Literal["exit", "raise", "segv"]


class CrashKind(JobKind):
    name = "crash"
    params_model = CrashParams

    def run(self, params: CrashParams, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        reporter.log("about to crash")
        if params.mode == "exit":
            os._exit(3)
        if params.mode == "segv":
            os.kill(os.getpid(), signal.SIGSEGV)
        raise RuntimeError("boom")


class PartialKind(JobKind):
    name = "partial"

    def run(self, params: None, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        (workdir / "half.bin").write_bytes(b"\x00" * 1000)
        raise ValueError("failed half way")


class InputKind(JobKind):
    name = "inputs"
    inputs = (InputSpec("table", "a file", type="file"), InputSpec("folder", "a folder", required=False, type="dir"))

    def run(self, params: None, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        return {name: path.read_text() if path.is_file() else sorted(p.name for p in path.iterdir())
                for name, path in inputs.items()}


_BUILT = 0  # registries this process built (each worker process has its own count)


def counting_registry(plugin_dirs: Any) -> dict[str, Any]:
    """A stand-in registry factory (module level: it is pickled into the worker by name)."""
    global _BUILT
    _BUILT += 1
    return {"plugin_dirs": [str(p) for p in plugin_dirs], "builds": _BUILT, "pid": os.getpid()}


class EnvKind(JobKind):
    """Returns what the job sees of the server: its settings and its registry."""

    name = "env"

    def run(self, params: None, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        env = reporter.env
        return {"data_root": str(env.data_root), "workers": env.settings.job_workers, **env.registry()}


TEST_KINDS = (StepsKind, CrashKind, PartialKind, InputKind, EnvKind)


def settings(state_dir: Path, data_root: Path, workers: int = 1) -> Settings:
    return Settings(data_root=data_root, state_dir=state_dir, job_workers=workers)


def finished(runner: JobRunner, job_id: str) -> JobRecord:
    record = runner.wait(job_id, timeout=DEADLINE_S, poll_s=0.02)
    assert record.status not in ("queued", "running"), f"job still {record.status}"
    return record


def wait_for(runner: JobRunner, job_id: str, predicate: Any) -> JobRecord:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        record = runner.get(job_id)
        if predicate(record):
            return record
        time.sleep(0.02)
    raise AssertionError(f"job {job_id} never reached the state: {runner.get(job_id)}")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    (root / "a.txt").write_text("hello")
    (root / "sub").mkdir()
    (root / "sub" / "b.txt").write_text("x")
    return root


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory, data_root: Path) -> Iterator[JobRunner]:
    """One runner with a single worker for the module (its worker process is reused)."""
    r = JobRunner(settings(tmp_path_factory.mktemp("state"), data_root), TEST_KINDS, grace_s=10.0)
    r.start()
    yield r
    r.stop()


def test_progress_log_and_result_reach_the_record(runner):
    record = runner.submit("steps", {"n": 4})
    assert record.status == "queued" and record.params == {"n": 4}
    done = finished(runner, record.id)
    assert done.status == "succeeded", done.error
    assert done.progress == 1.0 and done.message == "counted"
    assert done.log_tail == ["step 0", "step 1", "step 2", "step 3"]
    assert done.summary is not None and done.summary["count"] == 4 and done.summary["pid"] != os.getpid()
    assert done.started_at is not None and done.finished_at is not None and done.started_at <= done.finished_at
    result = runner.result_dir(record.id)
    assert result == runner.state_dir / "jobs" / record.id / "result" and done.result_path == f"jobs/{record.id}/result"
    assert (result / "count.txt").read_text() == "4" and not (result.parent / "work").exists()
    assert runner.result_files(record.id) == ["count.txt"]
    assert (result.parent / "log.txt").read_text().splitlines() == done.log_tail


def test_bad_submissions_are_refused_before_anything_runs(runner):
    with pytest.raises(ConfError, match="unknown job kind 'nope'"):
        runner.submit("nope")
    with pytest.raises(ConfError, match=r"params\.n: "):
        runner.submit("steps", {"n": "many"})
    with pytest.raises(ConfError, match=r"params\.bogus"):
        runner.submit("steps", {"bogus": 1})
    with pytest.raises(ConfError, match=r"inputs\.table: required"):
        runner.submit("inputs")
    with pytest.raises(ConfError, match="unknown"):
        runner.submit("inputs", {}, {"table": "a.txt", "other": "a.txt"})
    with pytest.raises(ConfError, match=r"inputs\.table: 'sub' is not a file"):
        runner.submit("inputs", {}, {"table": "sub"})
    with pytest.raises(PathError):
        runner.submit("inputs", {}, {"table": "../etc/passwd"})
    with pytest.raises(PathError):
        runner.submit("inputs", {}, {"table": "/etc/passwd"})
    with pytest.raises(NotFoundError):
        runner.submit("inputs", {}, ["missing.txt"])
    with pytest.raises(NotFoundError):
        runner.get("0" * 32)


def test_inputs_resolve_in_the_data_root_by_name_or_position(runner):
    by_name = finished(runner, runner.submit("inputs", {}, {"table": "a.txt", "folder": "sub"}).id)
    assert by_name.status == "succeeded" and by_name.summary == {"table": "hello", "folder": ["b.txt"]}
    assert by_name.inputs == {"table": "a.txt", "folder": "sub"}
    by_position = finished(runner, runner.submit("inputs", {}, ["sub/b.txt"]).id)
    assert by_position.summary == {"table": "x"}


def test_a_crashing_job_fails_and_the_next_job_runs(runner):
    for mode, expected in (("exit", "exit code 3"), ("segv", "SIGSEGV"), ("raise", "RuntimeError: boom")):
        record = finished(runner, runner.submit("crash", {"mode": mode}).id)
        assert record.status == "failed" and expected in (record.error or ""), record
        assert "about to crash" in record.log_tail
        with pytest.raises(JobStateError):
            runner.result_dir(record.id)
    segv = runner.list(status=["failed"], kind="crash", limit=3)[1]
    assert any("Fatal Python error" in line for line in segv.log_tail)  # the fault handler's output
    after = finished(runner, runner.submit("steps", {"n": 1}).id)
    assert after.status == "succeeded"


def test_partial_output_then_failure_leaves_no_result(runner):
    record = finished(runner, runner.submit("partial").id)
    assert record.status == "failed" and "ValueError: failed half way" in (record.error or "")
    folder = runner.job_dir(record.id)
    assert not (folder / "result").exists() and record.result_path is None
    assert (folder / "work" / "half.bin").exists()  # kept for inspection, never served
    with pytest.raises(JobStateError):
        runner.result_file(record.id, "half.bin")


def test_concurrency_bound_one_worker_runs_jobs_one_at_a_time(runner):
    ids = [runner.submit("steps", {"n": 3, "step_s": 0.02}).id for _ in range(3)]
    seen_running: list[int] = []
    while True:
        records = [runner.get(i) for i in ids]
        seen_running.append(sum(r.status == "running" for r in records))
        if all(r.status == "succeeded" for r in records):
            break
        assert not any(r.status in ("failed", "cancelled") for r in records)
        time.sleep(0.005)
    assert max(seen_running) <= 1
    spans = sorted((r.started_at, r.finished_at) for r in records)
    for (_, end), (start, _) in zip(spans, spans[1:], strict=False):
        assert start >= end  # each started after the previous one finished
    assert len({r.summary["pid"] for r in records if r.summary}) == 1  # one reused worker process


def test_cooperative_cancel(runner):
    record = runner.submit("steps", {"n": 5, "block": True})
    wait_for(runner, record.id, lambda r: "step 0" in r.log_tail)
    runner.cancel(record.id)
    done = finished(runner, record.id)
    assert done.status == "cancelled" and done.error == "cancelled on request"
    assert "stopping" in done.log_tail
    assert not (runner.job_dir(record.id) / "work").exists() and not (runner.job_dir(record.id) / "result").exists()
    assert runner.cancel(record.id).status == "cancelled"  # cancelling a finished job changes nothing


def test_cancel_a_queued_job(runner):
    first = runner.submit("steps", {"n": 2, "block": True})
    queued = runner.submit("steps", {"n": 1})
    assert runner.cancel(queued.id).status == "cancelled"
    runner.cancel(first.id)
    assert finished(runner, first.id).status == "cancelled"
    assert runner.get(queued.id).started_at is None


def test_hard_cancel_kills_a_job_that_ignores_it(tmp_path, data_root):
    runner = JobRunner(settings(tmp_path, data_root), TEST_KINDS, grace_s=0.2)
    try:
        record = runner.submit("steps", {"n": 2, "block": True, "ignore_cancel": True})
        wait_for(runner, record.id, lambda r: r.status == "running" and "step 0" in r.log_tail)
        runner.cancel(record.id)
        done = finished(runner, record.id)
        assert done.status == "cancelled" and "killed" in (done.error or "")
        assert finished(runner, runner.submit("steps", {"n": 1}).id).status == "succeeded"
    finally:
        runner.stop()


def test_stop_marks_running_jobs_interrupted_and_a_new_runner_sees_them(tmp_path, data_root):
    runner = JobRunner(settings(tmp_path, data_root), TEST_KINDS, grace_s=0.2)
    running = runner.submit("steps", {"n": 2, "block": True, "ignore_cancel": True})
    queued = runner.submit("steps", {"n": 1})
    wait_for(runner, running.id, lambda r: r.status == "running")
    runner.stop()
    again = JobRunner(settings(tmp_path, data_root), TEST_KINDS)
    try:
        for job_id in (running.id, queued.id):
            record = again.get(job_id)
            assert record.status == "interrupted" and record.finished_at is not None
            assert not (again.job_dir(job_id) / "result").exists()
    finally:
        again.stop()


def test_two_kinds_with_one_name_are_refused(tmp_path):
    class Other(JobKind):
        name = "steps"

    with pytest.raises(PluginError, match="'steps' registered twice"):
        JobRunner(settings(tmp_path, tmp_path), [StepsKind, Other])


def test_kinds_describe_their_parameters_and_inputs(runner):
    kinds = {k["name"]: k for k in runner.kinds()}
    # Only the kinds it was given: the built-in ones (e.g. "sample") come from plugins through the registry.
    assert {"steps", "crash", "partial", "inputs"} <= set(kinds) and "sample" not in kinds
    assert "n" in kinds["steps"]["params_schema"]["properties"]
    assert kinds["inputs"]["inputs"][1] == {"name": "folder", "description": "a folder", "required": False,
                                           "type": "dir"}


def test_another_runner_on_the_same_state_dir_cancels_through_the_database(runner, data_root):
    """``odoviz jobs cancel`` beside a server: the request is a flag the owning runner acts on."""
    record = runner.submit("steps", {"n": 2, "block": True})
    wait_for(runner, record.id, lambda r: r.status == "running")
    other = JobRunner(settings(runner.state_dir, data_root, workers=2), TEST_KINDS)
    try:
        assert other.get(record.id).status == "running"  # the first runner is alive: not interrupted
        assert other.cancel(record.id).cancel_requested
        assert finished(runner, record.id).status == "cancelled"
    finally:
        other.stop()


def test_jobs_get_the_settings_and_one_registry_per_worker_process(tmp_path, data_root):
    plugins = tmp_path / "plugins"
    plugins.mkdir()
    given = Settings(data_root=data_root, state_dir=tmp_path / "state", plugin_dirs=[plugins], job_workers=1)
    runner = JobRunner(given, TEST_KINDS, registry_factory=counting_registry)
    try:
        assert runner.env.settings == given
        first, second = (finished(runner, runner.submit("env").id) for _ in range(2))
        assert first.status == second.status == "succeeded", (first.error, second.error)
        assert first.summary == second.summary  # the second job reused the worker's registry
        assert first.summary is not None and first.summary["pid"] != os.getpid()
        assert first.summary == {"data_root": str(data_root), "workers": 1, "plugin_dirs": [str(plugins)],
                                 "builds": 1, "pid": first.summary["pid"]}
    finally:
        runner.stop()


def test_a_runner_without_a_registry_factory_says_so_to_a_job_that_asks(runner):
    record = finished(runner, runner.submit("env").id)
    assert record.status == "failed" and "no plugin registry" in (record.error or "")


def test_the_worker_count_comes_from_the_settings(tmp_path):
    runner = JobRunner(Settings(data_root=tmp_path, state_dir=tmp_path, job_workers=3))
    try:
        runner.start()
        assert getattr(runner.executor, "max_workers", None) == 3
    finally:
        runner.stop()
