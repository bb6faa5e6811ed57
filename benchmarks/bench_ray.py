"""Ray executor benchmark: the ``embed`` and ``htmap`` jobs on a local Ray cluster of 1 and 2 nodes
(1 CPU each, started here with ``ray start`` on loopback) against the local executor, and the
per-job overhead of the Ray executor (a job that does nothing, submit to succeeded).

Data: the synthetic route of ``odoviz_server.training.synthetic`` (``--length`` m, a pose every 0.5 m,
64×64 images) and an untrained tiny descriptor model (fixed seed); ``embed`` embeds every pose
(``all_poses``, 16 per batch), ``htmap`` maps the images sampled every 0.5 m with PHOG and no
verification (its describe step is the part spread over the cluster).

Timed: wall seconds from submission to ``succeeded`` (the record's ``elapsed_s`` is printed too),
median of ``--runs``. On a machine with 2 CPUs, two 1-CPU nodes are the most it can show.

Run: ``PYTHONPATH=. python benchmarks/bench_ray.py [--length 300] [--runs 3]`` (needs
``odoviz-server[cluster,train]``).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from timing import machine

from odoviz_server.jobs import JobKind, JobRunner
from odoviz_server.settings import Settings

REPO = Path(__file__).resolve().parents[1]


class NoopKind(JobKind):
    """Does nothing: the executor's own cost per job."""

    name = "noop"

    def run(self, params: Any, inputs: dict[str, Path], workdir: Path, reporter: Any) -> dict[str, Any]:
        return {}


def small_registry(plugin_dirs: Sequence[Path]) -> Any:
    import odoviz_server.parsers.kitti as kitti
    import odoviz_server.plugins.htmap as htmap
    import odoviz_server.plugins.training as training
    from odoviz_server.registry import Registry

    registry = Registry()
    for module, name in ((kitti, "kitti"), (training, "training"), (htmap, "htmap")):
        registry.load_module(module, name, "builtin")
    return registry


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _node(args: list[str], env: dict[str, str], temp: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "ray.scripts.scripts", "start", "--block", "--num-cpus", "1",
                             "--temp-dir", str(temp), "--disable-usage-stats", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)


def _stop(process: subprocess.Popen[bytes]) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            process.wait(10)


def _time(runner: JobRunner, kind: str, params: dict[str, Any], inputs: dict[str, str], runs: int) -> str:
    walls, elapsed = [], []
    for _ in range(runs):
        start = time.perf_counter()
        record = runner.wait(runner.submit(kind, params, inputs).id, timeout=1800, poll_s=0.02)
        walls.append(time.perf_counter() - start)
        if record.status != "succeeded":
            raise SystemExit(f"{kind}: {record.status}: {record.error}")
        elapsed.append(record.to_dict()["elapsed_s"])
    walls.sort()
    return f"{walls[len(walls) // 2]:7.2f} s (elapsed_s {sorted(elapsed)[len(elapsed) // 2]:.2f}, min {walls[0]:.2f})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--length", type=float, default=300.0, help="route length, metres")
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    import bench_ray  # this file by its module name: Ray's workers import the kind and registry from it
    import ray
    import torch

    from odoviz_server.plugins.htmap.job_kind import HTMapKind
    from odoviz_server.plugins.training.descriptor_jobs import EmbedKind
    from odoviz_server.training.model import DescriptorNet, ModelParams, save_model
    from odoviz_server.training.synthetic import write_route

    print(machine())
    work = Path(tempfile.mkdtemp(prefix="odvbench", dir="/tmp"))
    root = work / "data"
    trajectory = write_route(root, traversals=1, length_m=args.length, size=(64, 64))[0]
    torch.manual_seed(0)
    save_model(root / "model.pt", DescriptorNet(ModelParams(backbone="tiny", tiny_width=4, conv_blocks=1,
                                                           block_channels=16, embedding_dim=16)).eval(),
               (64, 64), {})
    jobs = [("noop", {}, {}),
            ("embed", {"device": "cpu", "all_poses": True, "batch_size": 16, "threads": 1},
             {"trajectory": trajectory, "model": "model.pt"}),
            ("htmap", {"verification": False, "every_m": 0.5}, {"trajectory": trajectory})]
    kinds = [bench_ray.NoopKind, HTMapKind, EmbedKind]
    registry = bench_ray.small_registry
    rows: dict[str, list[str]] = {name: [] for name, _, _ in jobs}
    local = JobRunner(Settings(data_root=root, state_dir=work / "local", job_workers=1), kinds,
                      registry_factory=registry)
    for name, params, inputs in jobs:
        rows[name].append(_time(local, name, params, inputs, args.runs))
    local.stop()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "benchmarks")]),
           "RAY_USAGE_STATS_ENABLED": "0"}
    port, temp = _free_port(), work / "ray"
    nodes = [_node(["--head", "--port", str(port), "--include-dashboard=false",
                    "--ray-client-server-port", str(_free_port())], env, temp)]
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:  # the head's GCS port answers: it is up
            with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", port), timeout=1.0):
                break
            time.sleep(0.5)
        for count in (1, 2):
            if count == 2:
                nodes.append(_node(["--address", f"127.0.0.1:{port}"], env, temp))
            if not ray.is_initialized():
                ray.init(address=f"127.0.0.1:{port}", namespace="odoviz", log_to_driver=False)
            while len([n for n in ray.nodes() if n["Alive"]]) < count:
                time.sleep(0.5)
            runner = JobRunner(Settings(data_root=root, state_dir=work / f"ray{count}", executor="ray",
                                        ray_address=f"127.0.0.1:{port}"), kinds, registry_factory=registry)
            for name, params, inputs in jobs:
                rows[name].append(_time(runner, name, params, inputs, args.runs))
            runner.stop()
    finally:
        with contextlib.suppress(Exception):
            ray.shutdown()
        for process in reversed(nodes):
            _stop(process)
        shutil.rmtree(work, ignore_errors=True)
    print(f"{'job':<6} {'local executor':<40} {'ray, 1 node':<40} {'ray, 2 nodes'}")
    for name, cells in rows.items():
        print(f"{name:<6} " + " ".join(f"{c:<40}" for c in cells))


if __name__ == "__main__":
    main()
