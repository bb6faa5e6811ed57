"""HTTP latency of the curation endpoints a viewer calls while a slider is dragged.

Builds the full-size RobotCar run of ``bench_parse.py`` (118,763 INS rows, 35,514 stereo
timestamps) in a temporary data root, loads it through ``POST /api/trajectories``, then times
``GET /api/trajectories/{id}/sample`` with a different ``every_m`` on each request (what a slider
sends), and the sampled-vs-all ``POST /api/curation/match`` of the run against a copy of itself
in another folder (a second traversal). In-process (Starlette's TestClient): no network, but the
whole request path: routing, validation, memoised prefix sums, sampling, orjson.

Run: ``python benchmarks/bench_api.py [--runs 50] [--data DIR]``
"""

from __future__ import annotations

import argparse
import itertools
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA, build_full_run  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from timing import machine, repeat  # noqa: E402

from odoviz_server.app import create_app  # noqa: E402
from odoviz_server.settings import Settings  # noqa: E402


def summary(label: str, times: list[float]) -> None:
    print(f"{label}: median {statistics.median(times):.2f} ms (min {min(times):.2f}, max {max(times):.2f}, "
          f"{len(times)} requests)")


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=50)
    args.add_argument("--data", type=Path, default=DEFAULT_DATA)
    opts = args.parse_args()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data" / "oxford_robotcar"
        run = build_full_run(opts.data, root / "2020-01-01-00-00-00")
        shutil.copytree(run.parent.parent, root / "2020-01-02-00-00-00")
        client = TestClient(create_app(Settings(data_root=Path(tmp) / "data", state_dir=Path(tmp) / "state")))
        first = client.post("/api/trajectories", json={"path": str(run.relative_to(Path(tmp) / "data"))}).json()
        other_path = (root / "2020-01-02-00-00-00" / "gps" / "ins.csv").relative_to(Path(tmp) / "data")
        other = client.post("/api/trajectories", json={"path": str(other_path)}).json()
        print(f"loaded {first['poses']} poses ({first['pose_source']})")
        url = f"/api/trajectories/{first['id']}/sample"
        client.get(url)  # the first request computes the prefix sums once
        k = itertools.count()  # a different every_m on each request, as a dragged slider sends
        summary("GET sample (slider: every_m 1..30 m, 15 deg)",
                repeat(lambda: client.get(url, params={"every_m": 1 + next(k) % 30, "every_deg": 15}), opts.runs).ms)
        body = {"reference": first["id"], "targets": [other["id"]]}
        summary("POST match (sampled 12 m / 15 deg vs all)",
                repeat(lambda: client.post("/api/curation/match", json=body), max(opts.runs // 5, 3)).ms)


if __name__ == "__main__":
    main()
