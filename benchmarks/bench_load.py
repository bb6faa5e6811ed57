"""Load test: 50 users hitting a real `odoviz serve` on loopback with a mix of list, load, poses,
sample, match and thumbnail requests, driven by locust (headless, as a library, in this process).

The server is a subprocess serving the demo data root (with images) from a fresh state folder. With
``--auth on`` (the default when the accounts code is there) the script adds one account per user to
the state folder, each with a login session made in the store before the server starts, and each
simulated user sends its own session cookie, as a logged-in browser does (logging 50 users in over
HTTP from one address would spend that address's login budget); ``--auth off`` serves without
accounts. The users have no think time: each sends
its next request when the last one answered (a closed loop), so the figures are the server's
throughput at 50 concurrent clients and the latency those clients see. Each run waits for every
user to log in, warms up, resets the counters, then measures ``--duration`` seconds; figures are printed per
run and as the median of the runs. Rate limits stay at their defaults (a 429 counts as a failure).

Run: ``pip install -e ".[bench]" && python benchmarks/bench_load.py [--users 50] [--duration 30]
[--runs 3] [--auth on|off] [--demo DIR]``
"""

from __future__ import annotations

import argparse
import itertools
import random
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

# httpcore before locust, whose import patches the standard library for gevent: httpcore imports
# trio, which needs select.epoll (gone once patched). gevent is locust's runtime.
import gevent
import httpcore  # noqa: F401
import httpx
from locust import FastHttpUser, constant, task
from locust.env import Environment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_websockets import add_users, auth_wanted, start_server, stop_server  # noqa: E402
from timing import machine  # noqa: E402

from odoviz_server.api.auth_routes import SESSION_COOKIE  # noqa: E402

RUNS = ("oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv", "oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv",
        "oxford_robotcar/2015-02-03-09-10-05/gps/ins.csv")
KITTI = "kitti/poses/00.txt"
FOLDERS = ("", "oxford_robotcar", "oxford_robotcar/2014-11-14-12-05-31", "kitti/poses", "new_college")

#: Filled by main() before the users start: the loaded trajectories' ids and pose counts.
SHARED: dict[str, Any] = {}


class LabUser(FastHttpUser):
    """One person with the viewer open: browses folders, loads runs, reads poses and samples,
    matches two runs, looks at thumbnails. Weights: list 3, load 1, poses 2, sample 2, match 1,
    thumbnail 2."""

    wait_time = constant(0)
    names = itertools.count()
    headers: dict[str, str] = {}  # noqa: RUF012 (each user sets its own in on_start)

    def on_start(self) -> None:
        if SHARED["auth"]:
            sid = SHARED["sessions"][next(self.names) % len(SHARED["sessions"])]
            # The cookie and, with POSTs, the Origin header a logged-in browser sends.
            self.headers = {"Cookie": f"{SESSION_COOKIE}={sid}", "Origin": str(self.host)}
        SHARED["started"] += 1

    @task(3)
    def list_folder(self) -> None:
        self.client.get(f"/api/files/{random.choice(FOLDERS)}", name="GET /api/files/{path}", headers=self.headers)

    @task(1)
    def load(self) -> None:
        self.client.post("/api/trajectories", json={"path": random.choice((*RUNS, KITTI))},
                         name="POST /api/trajectories", headers=self.headers)

    @task(2)
    def poses(self) -> None:
        self.client.get(f"/api/trajectories/{random.choice(SHARED['runs'])}/poses?fields=position",
                        name="GET /api/trajectories/{id}/poses", headers=self.headers)

    @task(2)
    def sample(self) -> None:
        self.client.get(f"/api/trajectories/{random.choice(SHARED['runs'])}/sample"
                        f"?every_m={random.randint(1, 30)}&every_deg=15",
                        name="GET /api/trajectories/{id}/sample", headers=self.headers)

    @task(1)
    def match(self) -> None:
        reference, target = random.sample(SHARED["runs"], 2)
        self.client.post("/api/curation/match", json={"reference": reference, "targets": [target]},
                         name="POST /api/curation/match", headers=self.headers)

    @task(2)
    def thumbnail(self) -> None:
        index = random.randrange(SHARED["kitti_poses"])
        self.client.get(f"/api/trajectories/{SHARED['kitti']}/image/{index}?max_size=96",
                        name="GET /api/trajectories/{id}/image/{i}", headers=self.headers)


def prepare(base: str, auth: bool) -> None:
    """Load the trajectories once (parsing is not what this measures) and remember their ids."""
    with httpx.Client(base_url=base, timeout=300) as c:
        if auth:
            c.cookies.set(SESSION_COOKIE, SHARED["sessions"][0])
        runs = [c.post("/api/trajectories", json={"path": p}).json()["id"] for p in RUNS]
        kitti = c.post("/api/trajectories", json={"path": KITTI}).json()
    SHARED.update(runs=runs, kitti=kitti["id"], kitti_poses=kitti["poses"])


def one_run(base: str, users: int, warmup_s: float, duration_s: float) -> dict[str, Any]:
    env = Environment(user_classes=[LabUser], host=base)
    runner = env.create_local_runner()
    SHARED["started"] = 0
    runner.start(users, spawn_rate=users)
    deadline = time.monotonic() + 300
    while SHARED["started"] < users and time.monotonic() < deadline:
        gevent.sleep(0.2)
    gevent.sleep(warmup_s)
    env.stats.reset_all()
    started = time.monotonic()
    gevent.sleep(duration_s)
    elapsed = time.monotonic() - started
    total = env.stats.total
    limited = sum(e.occurrences for e in env.stats.errors.values() if "429" in str(e.error))
    result = {"requests": total.num_requests, "failures": total.num_failures, "rate_limited": limited,
              "rps": total.num_requests / elapsed, "p50_ms": total.get_response_time_percentile(0.5),
              "p99_ms": total.get_response_time_percentile(0.99),
              "per_route": {name: (s.num_requests, s.get_response_time_percentile(0.5),
                                   s.get_response_time_percentile(0.99))
                            for (name, _), s in sorted(env.stats.entries.items())}}
    runner.quit()
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--users", type=int, default=50)
    parser.add_argument("--duration", type=float, default=30.0, help="measured seconds per run")
    parser.add_argument("--warmup", type=float, default=5.0,
                        help="seconds after every user has logged in before the counters are reset")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--auth", choices=("on", "off"), default=None,
                        help="default: on when the accounts code (odoviz_server.auth) is installed")
    parser.add_argument("--demo", type=Path, default=None, help="an existing demo data root (else generated)")
    opts = parser.parse_args()
    auth = auth_wanted(opts.auth)
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        demo = opts.demo
        if demo is None:
            from odoviz_server.demo import generate

            demo = generate(Path(tmp) / "demo", images=True, workers=1)  # no process pool under gevent
        state = Path(tmp) / "state"
        SHARED.update(auth=auth, sessions=add_users(state, opts.users) if auth else [])
        proc, base = start_server(demo, state, auth)
        try:
            prepare(base, auth)
            print(f"{opts.users} users, no think time, auth {'on (a session cookie per user)' if auth else 'off'}, "
                  f"{opts.runs} runs of {opts.duration:.0f} s after {opts.warmup:.0f} s warm-up")
            results = []
            for run in range(opts.runs):
                r = one_run(base, opts.users, opts.warmup, opts.duration)
                results.append(r)
                print(f"run {run + 1}: {r['rps']:.0f} req/s, p50 {r['p50_ms']:.0f} ms, p99 {r['p99_ms']:.0f} ms, "
                      f"{r['requests']} requests, {r['failures']} failures ({r['rate_limited']} rate-limited)")
                for name, (n, p50, p99) in r["per_route"].items():
                    if n:
                            print(f"    {name:42s} {n:6d} requests, p50 {p50:5.0f} ms, p99 {p99:5.0f} ms")
            print(f"median of {opts.runs} runs: {statistics.median(r['rps'] for r in results):.0f} req/s, "
                  f"p50 {statistics.median(r['p50_ms'] for r in results):.0f} ms, "
                  f"p99 {statistics.median(r['p99_ms'] for r in results):.0f} ms, "
                  f"failures {sum(r['failures'] for r in results)} of {sum(r['requests'] for r in results)}")
        finally:
            stop_server(proc)


if __name__ == "__main__":
    main()
