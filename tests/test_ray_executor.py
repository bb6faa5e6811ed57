"""The Ray executor (odoviz_server/jobs/ray_executor.py) on a REAL two-node Ray cluster on this machine:
``ray start --head`` and ``ray start --address`` as separate process groups on loopback, 1 CPU each,
their own temp folder, stopped by process group at the end (never ``ray stop``, which would stop
every Ray on the machine). htmap and embed results equal the local executor's; a worker node killed
mid-job fails or retries the job by its kind; a server killed mid-job is re-attached by the next one.
Skipped without ray (``odoviz-server[cluster]``), except in CI (CI=true), where that fails the run."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import BaseModel, ConfigDict

from odoviz_server.jobs import JobKind, JobRunner, JobStore
from odoviz_server.jobs.kinds import JobEnv, Resources, map_in_process
from odoviz_server.settings import Settings, settings_from_env

REPO = Path(__file__).resolve().parents[1]
DEADLINE_S = 120


# -- job kinds and the registry the cluster's workers import (this module, by name) ---------------------
class SlowParams(BaseModel):
    model_config = ConfigDict(extra="forbid")
    steps: int = 40
    step_s: float = 0.1


class SlowKind(JobKind):
    """Sleeps ``steps`` × ``step_s`` with a progress step and a log line each; half a CPU, so two fit
    on a 1-CPU node."""

    name = "slow"
    params_model = SlowParams
    resources = Resources(cpus=0.5)

    def run(self, params: SlowParams, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        for i in range(params.steps):
            reporter.check_cancelled()
            reporter.log(f"step {i}")
            reporter.progress((i + 1) / params.steps, f"step {i}")
            time.sleep(params.step_s)
        (workdir / "out.txt").write_text(f"{params.steps} steps on {socket.gethostname()} pid {os.getpid()}\n")
        return {"steps": params.steps}


class SlowIdempotentKind(SlowKind):
    name = "slow_idempotent"
    idempotent = True


def small_registry(plugin_dirs: Sequence[Path]) -> Any:
    """The KITTI parser, the training and the htmap plugins (what these jobs use)."""
    import odoviz_server.parsers.kitti as kitti
    import odoviz_server.plugins.htmap as htmap
    import odoviz_server.plugins.training as training
    from odoviz_server.registry import Registry

    registry = Registry()
    registry.load_module(kitti, "kitti", "builtin")
    registry.load_module(training, "training", "builtin")
    registry.load_module(htmap, "htmap", "builtin")
    return registry


# -- without a cluster ----------------------------------------------------------------------------------
def test_map_chunks_is_a_plain_ordered_map_locally() -> None:
    env = JobEnv(Settings(data_root=REPO))
    assert not env.distributed
    assert list(env.map_chunks(sum, list(range(10)), 3)) == [3, 12, 21, 9]
    stop = iter([False, True])
    assert list(map_in_process(sum, list(range(10)), 3, lambda: next(stop))) == [3]


def test_device_resources_and_settings() -> None:
    assert Resources.for_device("cuda") == Resources(1.0, 1.0)
    assert Resources.for_device("auto") == Resources(1.0, 1.0, gpu_if_available=True)
    assert Resources.for_device("cpu").gpus == 0
    settings = settings_from_env({"ODOVIZ_EXECUTOR": "ray", "ODOVIZ_RAY_ADDRESS": "ray://head:10001"})
    assert (settings.executor, settings.ray_address) == ("ray", "ray://head:10001")
    assert Settings(data_root=REPO).executor == "local"
    with pytest.raises(Exception, match="ODOVIZ_EXECUTOR"):
        settings_from_env({"ODOVIZ_EXECUTOR": "dask"})
    from odoviz_server.plugins.htmap.job_kind import HTMapKind

    htmap = HTMapKind()
    assert htmap.resources_for(htmap.parse_params({})) == Resources(cpus=1) and HTMapKind.idempotent
    assert htmap.describe()["resources"] == {"cpus": 1, "gpus": 0, "memory_mb": None, "gpu_if_available": False}


def test_torch_kinds_ask_for_a_gpu_by_their_device() -> None:
    pytest.importorskip("torch")
    from odoviz_server.plugins.training.descriptor_jobs import EmbedKind, TrainDescriptorKind

    embed = EmbedKind()
    assert embed.resources_for(embed.parse_params({"device": "cuda", "model_job": "0" * 32})).gpus == 1
    assert embed.resources_for(embed.parse_params({"device": "cpu", "model_job": "0" * 32})).gpus == 0
    train = TrainDescriptorKind()
    assert train.resources_for(train.parse_params({})).gpu_if_available  # device auto
    assert EmbedKind.idempotent and not TrainDescriptorKind.idempotent


def test_local_records_say_where_they_ran(tmp_path: Path) -> None:
    runner = JobRunner(Settings(data_root=tmp_path, state_dir=tmp_path / "state", job_workers=1), [SlowKind])
    try:
        record = runner.wait(runner.submit("slow", {"steps": 1, "step_s": 0}).id, timeout=DEADLINE_S)
    finally:
        runner.stop()
    assert record.status == "succeeded" and record.executor == "local" and record.node == socket.gethostname()


# -- the cluster ---------------------------------------------------------------------------------------
def _ray_or_skip() -> Any:
    try:
        import ray
    except ImportError:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("CI=true but ray is not installed (pip install -e '.[cluster]')")
        pytest.skip("ray is not installed (the optional extra odoviz-server[cluster])")
    return ray


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Cluster:
    address: str
    head: subprocess.Popen[bytes]
    worker: subprocess.Popen[bytes]
    temp: Path
    env: dict[str, str]

    def settings(self, root: Path, state: Path) -> Settings:
        return Settings(data_root=root, state_dir=state, executor="ray", ray_address=self.address)


def _start(args: list[str], env: dict[str, str], log: Path) -> subprocess.Popen[bytes]:
    # Its own process group: the node (raylet, workers, agents) is stopped, or killed, as one.
    return subprocess.Popen([sys.executable, "-m", "ray.scripts.scripts", "start", "--block", *args], env=env,
                            stdout=log.open("wb"), stderr=subprocess.STDOUT, start_new_session=True)


def _stop(process: subprocess.Popen[bytes]) -> None:
    for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(wait)


def _wait_for(check: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}")


@pytest.fixture(scope="module")
def cluster() -> Iterator[Cluster]:
    ray = _ray_or_skip()
    temp = Path(tempfile.mkdtemp(prefix="odvray", dir="/tmp"))  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "tests")]),
           "RAY_USAGE_STATS_ENABLED": "0",
           # Node death noticed in ~2 s instead of ~15 s (the head's health checks of its nodes).
           "RAY_health_check_period_ms": "500", "RAY_health_check_timeout_ms": "500",
           "RAY_health_check_failure_threshold": "3"}
    common = ["--num-cpus", "1", "--temp-dir", str(temp), "--disable-usage-stats", "--node-ip-address", "127.0.0.1"]
    head = _start(["--head", "--port", str(port), "--include-dashboard=false",
                   "--ray-client-server-port", str(_free_port()), *common], env, temp / "head.log")
    worker = None
    try:
        _wait_for(lambda: _listening(port), 180, "the Ray head")
        worker = _start(["--address", f"127.0.0.1:{port}", "--resources", '{"worker_node": 1}', *common], env,
                        temp / "worker.log")
        ray.init(address=f"127.0.0.1:{port}", namespace="odoviz", log_to_driver=False)
        _wait_for(lambda: len([n for n in ray.nodes() if n["Alive"]]) == 2, 180, "two live nodes")
        yield Cluster(f"127.0.0.1:{port}", head, worker, temp, env)
    finally:
        with contextlib.suppress(Exception):
            ray.shutdown()
        for process in (worker, head):
            if process is not None:
                _stop(process)
        shutil.rmtree(temp, ignore_errors=True)


def _listening(port: int) -> bool:
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1.0).close()
        return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def route(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[str], Path]:
    """The synthetic route (32×32 images) and an untrained tiny descriptor model (fixed seed)."""
    torch = pytest.importorskip("torch")
    from odoviz_server.training.model import DescriptorNet, ModelParams, save_model
    from odoviz_server.training.synthetic import write_route

    root = tmp_path_factory.mktemp("data")
    paths = write_route(root, traversals=1)
    torch.manual_seed(0)
    model = DescriptorNet(ModelParams(backbone="tiny", tiny_width=4, conv_blocks=1, block_channels=16,
                                      embedding_dim=16))
    save_model(root / "model.pt", model.eval(), (32, 32), {"note": "untrained, for the tests"})
    return root, paths, root / "model.pt"


def _run(runner: JobRunner, kind: str, params: dict[str, Any], inputs: dict[str, str]) -> Any:
    record = runner.wait(runner.submit(kind, params, inputs).id, timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "succeeded", (record.status, record.error, record.log_tail[-8:])
    return record


HTMAP = {"verification": False, "every_m": 2.0}
EMBED = {"device": "cpu", "every_m": 2.0, "batch_size": 4}


@pytest.fixture(scope="module")
def local_results(route: tuple[Path, list[str], Path],
                  tmp_path_factory: pytest.TempPathFactory) -> Iterator[Callable[[], dict[str, Path]]]:
    """The local executor's htmap and embed results; the jobs run while the cluster starts (the
    fixture submits them, the returned function waits)."""
    from odoviz_server.plugins.htmap.job_kind import HTMapKind
    from odoviz_server.plugins.training.descriptor_jobs import EmbedKind

    root, paths, _ = route
    runner = JobRunner(Settings(data_root=root, state_dir=tmp_path_factory.mktemp("local"), job_workers=2),
                       [HTMapKind, EmbedKind], registry_factory=small_registry)
    jobs = {"htmap": runner.submit("htmap", HTMAP, {"trajectory": paths[0]}).id,
            "embed": runner.submit("embed", EMBED, {"trajectory": paths[0], "model": "model.pt"}).id}

    def results() -> dict[str, Path]:
        for job in jobs.values():
            record = runner.wait(job, timeout=DEADLINE_S, poll_s=0.05)
            assert record.status == "succeeded", (record.status, record.error, record.log_tail[-8:])
        return {name: runner.result_dir(job) for name, job in jobs.items()}

    yield results
    runner.stop()


#: Result files holding measured times (the only content that differs between two runs anywhere).
TIMED = {"summary.json", "htmap_dtimes.txt"}


def _same_results(local: Path, ray_dir: Path) -> None:
    names = sorted(p.relative_to(local).as_posix() for p in local.rglob("*") if p.is_file())
    assert names == sorted(p.relative_to(ray_dir).as_posix() for p in ray_dir.rglob("*") if p.is_file())
    for name in names:
        a, b = local / name, ray_dir / name
        if name.endswith(".npz"):  # a zip: its members' time stamps differ, their arrays must not
            with np.load(a) as x, np.load(b) as y:
                assert sorted(x.files) == sorted(y.files)
                for key in x.files:
                    assert x[key].dtype == y[key].dtype and x[key].tobytes() == y[key].tobytes(), (name, key)
        elif Path(name).name in TIMED or "dtimes" in name:
            continue
        elif name.endswith(".json"):  # an export record: its provenance says when it was written
            x, y = json.loads(a.read_bytes()), json.loads(b.read_bytes())
            for record in (x, y):
                record.get("provenance", {}).pop("created_utc", None)
            assert x == y, name
        else:
            assert a.read_bytes() == b.read_bytes(), name


def test_htmap_and_embed_on_the_cluster_equal_the_local_results(local_results: Callable[[], dict[str, Path]],
                                                                  cluster: Cluster, route: Any,
                                                                  tmp_path: Path) -> None:
    from odoviz_server.plugins.htmap.job_kind import HTMapKind
    from odoviz_server.plugins.training.descriptor_jobs import EmbedKind

    root, paths, _ = route
    runner = JobRunner(cluster.settings(root, tmp_path / "state"), [HTMapKind, EmbedKind],
                       registry_factory=small_registry)
    try:
        htmap = _run(runner, "htmap", HTMAP, {"trajectory": paths[0]})
        embed = _run(runner, "embed", EMBED, {"trajectory": paths[0], "model": "model.pt"})
    finally:
        runner.stop()
    for record in (htmap, embed):
        assert record.executor == "ray" and record.node, record
        assert record.progress == 1.0 and record.log_tail
        # The describe step / the batches went through the cluster's chunk map (how many chunks its
        # tasks computed depends on timing: the job's own process works through chunks too).
        assert any(line.startswith("map_chunks: ") for line in record.log_tail), record.log_tail
    local = local_results()
    _same_results(local["htmap"], runner.result_dir(htmap.id))
    _same_results(local["embed"], runner.result_dir(embed.id))
    assert json.loads((runner.result_dir(htmap.id) / "summary.json").read_text())["n_images"] >= 25


def test_chunks_on_cluster_tasks_come_back_in_order(cluster: Cluster, route: Any) -> None:
    """HTMap's describe step with every chunk on a cluster task: the same records, in order."""
    from odoviz_server.htmap.describe import DescribeConf, describe_images, iter_describe
    from odoviz_server.htmap.global_descriptors import make_global_descriptor
    from odoviz_server.jobs.ray_executor import RayChunkMap

    root, _, _ = route
    images = sorted((root / "kitti").rglob("*.png"))[:40]
    conf = DescribeConf(make_global_descriptor("phog", {}), None)
    lines: list[str] = []
    spread = list(iter_describe(images, conf, map_chunks=RayChunkMap(Resources(cpus=1), lines.append,
                                                                     help_locally=False)))
    alone = describe_images(images, conf)
    assert [r.image_id for r in spread] == list(range(40))
    assert all(a.gdesc.tobytes() == b.gdesc.tobytes() and a.name == b.name for a, b in zip(spread, alone, strict=True))
    assert lines == ["map_chunks: 5 chunks, 5 from cluster tasks (1 slot(s)), the rest in the job's own process"]


def test_cancel_on_the_cluster(cluster: Cluster, tmp_path: Path) -> None:
    runner = JobRunner(cluster.settings(tmp_path, tmp_path / "state"), [SlowKind])
    try:
        job = runner.submit("slow", {"steps": 200}).id
        _wait_for(lambda: runner.get(job).progress > 0, DEADLINE_S, "the job's first progress")
        runner.cancel(job)
        record = runner.wait(job, timeout=DEADLINE_S)
    finally:
        runner.stop()
    assert record.status == "cancelled" and record.error == "cancelled on request"
    assert not (runner.job_dir(job) / "work").exists() and not (runner.job_dir(job) / "result").exists()


SERVER = """
import sys, time
from pathlib import Path
from odoviz_server.jobs import JobRunner
from odoviz_server.settings import Settings
from test_ray_executor import SlowKind
runner = JobRunner(Settings(data_root=Path(sys.argv[1]), state_dir=Path(sys.argv[2]), executor="ray",
                            ray_address=sys.argv[3]), [SlowKind])
print(runner.submit("slow", {"steps": 60, "step_s": 0.1}).id, flush=True)
time.sleep(600)
"""


def test_a_restarted_server_reattaches_to_its_running_job(cluster: Cluster, tmp_path: Path) -> None:
    state = tmp_path / "state"
    server = subprocess.Popen([sys.executable, "-c", SERVER, str(tmp_path), str(state), cluster.address],
                              env=cluster.env, stdout=subprocess.PIPE, text=True)
    try:
        job = (server.stdout.readline() if server.stdout else "").strip()
        assert len(job) == 32, job
        store = JobStore(state / "jobs.sqlite3")
        _wait_for(lambda: store.get(job).progress > 0.1, DEADLINE_S, "the job to be under way")
    finally:
        server.kill()  # the server dies mid-job; the job's actor runs on in the cluster
        server.wait()
    # A job whose actor is gone (it never existed) cannot be re-attached: interrupted.
    lost = store.create("slow", {}, {}, store.get(job).owner)
    store.update(lost.id, status="running", executor="ray")
    runner = JobRunner(cluster.settings(tmp_path, state), [SlowKind])
    try:
        runner.start()
        assert runner.get(lost.id).status == "interrupted"
        assert runner.get(job).status == "running" and runner.get(job).owner == runner.owner
        record = runner.wait(job, timeout=DEADLINE_S)
    finally:
        runner.stop()
    assert record.status == "succeeded", (record.status, record.error)
    assert record.summary == {"steps": 60} and (runner.result_dir(job) / "out.txt").is_file()
    # Every log line once, in order, across the two servers.
    lines = (runner.job_dir(job) / "log.txt").read_text().splitlines()
    assert lines == [f"step {i}" for i in range(60)]


def test_the_cluster_unreachable_at_submit_is_a_clear_error(cluster: Cluster, tmp_path: Path) -> None:
    script = ("import sys\nfrom pathlib import Path\nfrom odoviz_server.jobs import JobRunner\n"
              "from odoviz_server.settings import Settings\nfrom test_ray_executor import SlowKind\n"
              "runner = JobRunner(Settings(data_root=Path(sys.argv[1]), state_dir=Path(sys.argv[1]) / 'state', "
              "executor='ray', ray_address='127.0.0.1:' + sys.argv[2]), [SlowKind])\n"
              "try:\n    runner.submit('slow', {})\nexcept Exception as e:\n"
              "    print(type(e).__name__, e.http_status, runner.list()[0].status, runner.list()[0].error)\n")
    out = subprocess.run([sys.executable, "-c", script, str(tmp_path), str(_free_port())], env=cluster.env,
                         capture_output=True, text=True, timeout=DEADLINE_S)
    assert out.stdout.startswith("ClusterUnavailableError 503 failed not submitted: Ray cluster"), out.stdout + out.stderr


def test_a_lost_node_fails_a_job_or_retries_an_idempotent_one(cluster: Cluster, tmp_path: Path) -> None:
    """Last: the worker node dies for good. The head's one CPU is held by a blocker, so both jobs
    start on the worker node; when it is gone the plain job fails, the idempotent one waits for a
    CPU and, the blocker released, runs again on the head."""
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    head_node = next(n["NodeID"] for n in ray.nodes() if "node:__internal_head__" in n["Resources"])

    @ray.remote(num_cpus=1)
    class Blocker:
        def ready(self) -> bool:
            return True

    blocker = Blocker.options(scheduling_strategy=NodeAffinitySchedulingStrategy(head_node, soft=False)).remote()
    ray.get(blocker.ready.remote(), timeout=DEADLINE_S)
    runner = JobRunner(cluster.settings(tmp_path, tmp_path / "state"), [SlowKind, SlowIdempotentKind])
    try:
        plain = runner.submit("slow", {"steps": 100, "step_s": 0.05}).id
        again = runner.submit("slow_idempotent", {"steps": 100, "step_s": 0.05}).id
        for job in (plain, again):
            _wait_for(lambda job=job: runner.get(job).progress > 0, DEADLINE_S, "both jobs under way")
        os.killpg(cluster.worker.pid, signal.SIGKILL)  # the machine is gone: raylet, workers, all
        cluster.worker.wait()
        failed = runner.wait(plain, timeout=DEADLINE_S)
        _wait_for(lambda: any("node lost" in line for line in runner.get(again).log_tail), DEADLINE_S,
                  "the retry's log line")
        ray.kill(blocker)
        retried = runner.wait(again, timeout=DEADLINE_S)
    finally:
        runner.stop()
    assert failed.status == "failed" and (failed.error or "").startswith("node lost: "), failed.error
    assert retried.status == "succeeded", (retried.status, retried.error)
    assert retried.summary == {"steps": 100}
