"""Curation benchmark: adaptive sampling (Algorithm 1) and pose matching (Eq. 3.1) at full size.

The full-size run (docs/methods.md §2: a 10 km RobotCar journey with 35,514 stereo images at 16 Hz) is
the real 2014-12-10-18-10-50 INS (parsed with ``robotcar_ins``) interpolated at 35,514 timestamps,
16 Hz from its start. The second traversal drives the same route at a varying speed (±20 %), 1 m
off to the side with a slow lateral wander of about 1 m and 2° of heading noise, again with 35,514 poses.

Growth: synthetic routes (a smooth random drive at city speeds with stops, and its noisy second
traversal) of 10k to 1M poses (2.7 to 272 km); per size the sampling and matching figures.

Run: ``python benchmarks/bench_curation.py [--runs 7] [--sizes 10000 100000 1000000] [--data DIR]``.
Prints medians (with min and max) of ``--runs`` timed calls after one warm-up call.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA  # noqa: E402
from timing import machine, times_ms  # noqa: E402

from odoviz_server.curation.matching import MatchParams, match_poses  # noqa: E402
from odoviz_server.curation.sampling import adaptive_sample, sample_steps, steps_of  # noqa: E402
from odoviz_server.model.geo import enu_to_lla, lla_to_enu  # noqa: E402
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta  # noqa: E402
from odoviz_server.registry import build_registry  # noqa: E402

SAMPLE_RUN = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"
IMAGES = 35_514
RATE_HZ = 16.0
EVERY_M, EVERY_DEG = 12.0, 15.0


def trajectory(t_s: np.ndarray, lla: np.ndarray, headings_deg: np.ndarray, name: str) -> Trajectory:
    """A trajectory with GPS ``lla`` (N, 3), ENU positions about its first fix and ``headings_deg``."""
    origin = (float(lla[0, 0]), float(lla[0, 1]), float(lla[0, 2]))
    meta = TrajectoryMeta(dataset="benchmark", parser="benchmark", parser_version="1", source_files=(name,),
                          origin_lla=origin)
    return Trajectory(timestamps_s=t_s, positions_xyz_m=lla_to_enu(lla, origin), meta=meta,
                      headings_deg=np.mod(headings_deg, 360.0), gps_lla=lla)


def resample(t: Trajectory, at_s: np.ndarray, name: str) -> Trajectory:
    """``t``'s GPS and heading linearly interpolated at the times ``at_s`` (heading unwrapped)."""
    assert t.gps_lla is not None and t.headings_deg is not None
    lla = np.column_stack([np.interp(at_s, t.timestamps_s, t.gps_lla[:, j]) for j in range(3)])
    heading = np.interp(at_s, t.timestamps_s, np.degrees(np.unwrap(np.radians(t.headings_deg))))
    return trajectory(at_s, lla, heading, name)


def second_traversal(t: Trajectory, seed: int = 1) -> Trajectory:
    """The route of ``t`` driven again: speed varying ±20 %, 1 m to the side plus a ~1 m wander,
    headings 2° noisy; as many poses as ``t``, spread over the same stretch of road."""
    rng = np.random.default_rng(seed)
    n = len(t)
    pace = 1.0 + 0.2 * np.sin(np.linspace(0, 40 * np.pi, n) + rng.uniform(0, 2 * np.pi))
    at = np.cumsum(pace)
    at = t.timestamps_s[0] + (at - at[0]) / (at[-1] - at[0]) * (t.timestamps_s[-1] - t.timestamps_s[0])
    moved = resample(t, at, "second.csv")
    assert moved.headings_deg is not None and moved.meta.origin_lla is not None
    side = np.radians(moved.headings_deg + 90.0)
    wander = 1.0 + np.convolve(rng.normal(0, 1, n + 400), np.ones(400) / 20, "valid")[:n]
    enu = moved.positions_xyz_m + np.column_stack([np.sin(side) * wander, np.cos(side) * wander, np.zeros(n)])
    lla = enu_to_lla(enu, moved.meta.origin_lla)
    return trajectory(moved.timestamps_s, lla, moved.headings_deg + rng.normal(0, 2.0, n), "second.csv")


def full_size_run(data: Path) -> tuple[Trajectory, Trajectory]:
    """The 35,514-image run from the real 2014-12-10 INS, and its second traversal."""
    parser = build_registry(use_entry_points=False).parser("robotcar_ins")()
    real = parser.load(data / SAMPLE_RUN, parser.resolve_conf({}))
    at = real.timestamps_s[0] + np.arange(IMAGES) / RATE_HZ
    if at[-1] > real.timestamps_s[-1]:
        raise SystemExit("the sample spans too little time for the full-size run")
    first = resample(real, at, "2014-12-10-18-10-50 at 35,514 image times")
    return first, second_traversal(first)


def synthetic_route(n: int, seed: int = 0) -> Trajectory:
    """``n`` poses at 16 Hz of a smooth random drive near Oxford: speed cycling 0–10 m/s every 90 s
    (stopped about a fifth of the time), gentle curves and a 90° corner every ~300 m on average;
    about 0.27 m a pose, close to the real run's 0.25 m."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / RATE_HZ
    cycle = np.sin(2 * np.pi * np.arange(n) * dt / 90.0 + rng.uniform(0, 2 * np.pi))
    speed = np.clip(4.0 + 6.0 * cycle + rng.normal(0, 0.2, n), 0.0, 10.0)
    step = speed * dt
    turn = rng.normal(0, 0.3, n) * (step > 0) + np.where(rng.random(n) < step / 300, rng.choice([-90.0, 90.0], n), 0.0)
    heading = 90.0 + np.cumsum(np.convolve(turn, np.ones(16) / 16, "same"))
    h = np.radians(heading)
    enu = np.column_stack([np.cumsum(step * np.sin(h)), np.cumsum(step * np.cos(h)), np.zeros(n)])
    origin = (51.7606, -1.2612, 100.0)
    return trajectory(np.arange(n) * dt, enu_to_lla(enu, origin), heading, f"synthetic-{n}")


def report(label: str, times: list[float], target_ms: float | None = None) -> str:
    med = statistics.median(times)
    verdict = "" if target_ms is None else f" (target <= {target_ms:g} ms: {'within' if med <= target_ms else 'OVER'})"
    line = f"{label}: median {med:.2f} ms, min {min(times):.2f}, max {max(times):.2f} over {len(times)} runs{verdict}"
    print(line, flush=True)
    return f"{med:.3g}"


def bench_full_size(data: Path, runs: int) -> None:
    a, b = full_size_run(data)
    steps = steps_of(a)
    queries = sample_steps(steps, EVERY_M, EVERY_DEG)
    every = np.arange(len(a))
    print(f"full-size run: {len(a)} poses, {steps.cum_m[-1] / 1e3:.2f} km; second traversal {len(b)} poses")
    report("sampling: steps_of + sample_steps (12 m, 15 deg)",
           times_ms(lambda: sample_steps(steps_of(a), EVERY_M, EVERY_DEG), runs), 5)
    report("sampling: sample_steps on cached steps", times_ms(lambda: sample_steps(steps, EVERY_M, EVERY_DEG), runs), 5)
    m = match_poses(a, queries, b)
    d = m.delta_m[m.matched]
    print(f"  {len(queries)} sampled queries: {m.matched.sum()} matched, delta_m median {np.median(d):.2f} m, "
          f"p90 {np.percentile(d, 90):.2f} m, max {d.max():.2f} m")
    report(f"matching: {len(queries)} sampled queries vs {len(b)} poses",
           times_ms(lambda: match_poses(a, queries, b), runs), 100)
    m = match_poses(a, every, b)
    print(f"  all {len(a)} queries: {m.matched.sum()} matched")
    report(f"matching: all {len(a)} vs {len(b)} poses", times_ms(lambda: match_poses(a, every, b), runs), 1000)
    wide = MatchParams(tau_loss=float("inf"))
    report(f"matching: all {len(a)} vs {len(b)}, tau_loss = inf (search radius 30 m, not 10 m)",
           times_ms(lambda: match_poses(a, every, b, wide), max(3, runs // 2)))


def bench_growth(sizes: list[int], runs: int) -> None:
    print("size | km | sampled | steps_of+sample_steps ms | sample_steps ms | sampled vs all ms | all vs all ms")
    for n in sizes:
        a = synthetic_route(n)
        b = second_traversal(a)
        k = max(3, runs if n <= 100_000 else runs // 2)
        steps = steps_of(a)
        queries = sample_steps(steps, EVERY_M, EVERY_DEG)
        every = np.arange(n)
        cells = [f"{n:,}", f"{steps.cum_m[-1] / 1e3:.0f}", f"{len(queries):,}"]
        timed: list[tuple[str, Callable[[], object]]] = [
            ("sampling", partial(adaptive_sample, a, EVERY_M, EVERY_DEG)),
            ("sample_steps", partial(sample_steps, steps, EVERY_M, EVERY_DEG)),
            ("sampled vs all", partial(match_poses, a, queries, b)),
            ("all vs all", partial(match_poses, a, every, b)),
        ]
        for label, fn in timed:
            cells.append(report(f"  {n:,} poses, {label}", times_ms(fn, k)))
        print(" | ".join(cells), flush=True)


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=7)
    args.add_argument("--sizes", type=int, nargs="*", default=[10_000, 30_000, 100_000, 300_000, 1_000_000])
    args.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared/data folder")
    opts = args.parse_args()
    print(f"machine: {machine()}")
    start = time.perf_counter()
    bench_full_size(opts.data, opts.runs)
    bench_growth(opts.sizes, opts.runs)
    print(f"total {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
