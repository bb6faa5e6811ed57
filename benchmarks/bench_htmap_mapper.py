"""HTMap mapper benchmark: mapping time per stage and its growth with N, and a simulated KITTI 00 run.

1. **St Lucia-sized** (21,815 frames): a simulated route of about 14,000 distinct places, of which
   three stretches are driven again (about 7,800 revisiting frames); the 128-d descriptors are random
   Fourier features of the 2-D position (a smooth function of it) plus noise, compared with Euclidean
   distance. Verification off, image likelihood 'global'. Mapped on the first N = 2,000, 5,000,
   10,000 and 21,815 frames; per N the wall time (median of ``--runs``) and per stage the total and the
   median per image over the last 500 images (how the per-image cost grows with N). Target: 21,815 ≤ 60 s.
2. **KITTI 00**: the real 4,541 poses (``kitti_odometry/KITTI_00_gt.txt``); descriptor = smooth function of
   position and heading plus noise; mapped over a sweep of t_loop × t_llc (verification off, so the
   loop test is posterior > t_loop) and evaluated against the real ``loops_k00.csv`` with HTMap's
   protocol (margin 10): recall at 100 % precision and runtime.

Run: ``python benchmarks/bench_htmap_mapper.py [--runs 3] [--data DIR] [--quick]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA  # noqa: E402
from timing import machine, repeat  # noqa: E402

from odoviz_server.htmap.evaluate import location_stats, recall_at_100_precision  # noqa: E402
from odoviz_server.htmap.groundtruth import read_gt_csv  # noqa: E402
from odoviz_server.htmap.htmap_params import LAUNCH_DEFAULTS, HTMapParams  # noqa: E402
from odoviz_server.htmap.mapper import STAGES, MappingResult, run_mapping  # noqa: E402
from odoviz_server.htmap.records import ImageRecord  # noqa: E402
from odoviz_server.htmap.simulate import fourier_features, kitti_descriptors  # noqa: E402

DIM = 128


def l2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(L,) Euclidean distances of the rows of (L, D) ``a`` to (D,) ``b``."""
    diff = a - b
    return np.sqrt(np.einsum("ij,ij->i", diff, diff))


def features(x: np.ndarray, scales: tuple[float, ...], seed: int, noise: float) -> np.ndarray:
    """(N, DIM) random Fourier features of (N, F) inputs (a smooth function of them) plus noise."""
    return fourier_features(x, scales, DIM, seed, noise)


def st_lucia_like(n: int = 21_815, step_m: float = 1.0) -> np.ndarray:
    """(n, 2) positions in metres: a wandering route with three stretches driven again."""
    rng = np.random.default_rng(7)
    revisits = [(3_000, 2_500, 9_000), (9_000, 2_800, 15_000), (16_000, 2_500, 19_000)]  # (from, length, at)
    heading = np.cumsum(rng.normal(0, 0.03, n))
    fresh = np.cumsum(step_m * np.stack([np.cos(heading), np.sin(heading)], 1), axis=0)
    pos = fresh.copy()
    for src, length, at in revisits:
        # the fresh route is continued from the end of each revisit, so later places stay new
        pos[at:at + length] = fresh[src:src + length]
        shift = fresh[src + length - 1] - fresh[at + length - 1]
        fresh[at + length:] += shift
        pos[at + length:] = fresh[at + length:]
    return pos


def records(g: np.ndarray) -> list[ImageRecord]:
    return [ImageRecord(i, f"{i:06d}", g[i]) for i in range(len(g))]


def stage_rows(result: MappingResult, last: int = 500) -> dict[str, float]:
    """Median seconds per image of each stage over the last ``last`` images."""
    rows = [r for r in result.lc_times[-last:] if len(r) == 5]
    return {s: statistics.median(r[i] for r in rows) if rows else float("nan") for i, s in enumerate(STAGES)}


def bench_growth(runs: int, sizes: list[int]) -> None:
    pos = st_lucia_like()
    g = features(pos, (25.0, 25.0), seed=1, noise=0.15)
    recs = records(g)
    p = LAUNCH_DEFAULTS.replace(verification=False, image_likelihood="global", t_nn=0.6, t_loop=0.3)
    print(f"St Lucia-like route, {len(g)} frames, {DIM}-d, verification off, params: t_nn={p.t_nn}, "
          f"t_llc={p.t_llc}, disc_recent={p.disc_recent}, loc_max_images={p.loc_max_images}")
    print(f"{'N':>7} {'wall med':>9} {'min':>7} {'max':>7} {'locs':>5} {'loops':>6} | totals s: "
          + " ".join(f"{s:>9}" for s in STAGES[:4]) + " | per image (last 500) ms: "
          + " ".join(f"{s:>8}" for s in STAGES[:4]))
    for n in sizes:
        timed = repeat(lambda n=n: run_mapping(recs[:n], p, distance=l2, keep_trace=False),
                       runs if n < len(recs) else max(1, runs))
        walls, result = timed.seconds, timed.result
        per = stage_rows(result)
        print(f"{n:>7} {statistics.median(walls):>8.2f}s {min(walls):>6.2f}s {max(walls):>6.2f}s "
              f"{result.n_locations:>5} {result.loops.count:>6} | "
              + " ".join(f"{result.stage_seconds[s]:>9.2f}" for s in STAGES[:4]) + " | "
              + " ".join(f"{1e3 * per[s]:>8.3f}" for s in STAGES[:4]))


def kitti_records(data: Path) -> list[ImageRecord]:
    return records(kitti_descriptors(data / "kitti_odometry" / "KITTI_00_gt.txt", DIM))


def bench_kitti(data: Path, quick: bool) -> None:
    recs = kitti_records(data)
    gt = read_gt_csv(data / "htmap" / "htmap_gt_loops" / "loops_k00.csv")
    base = LAUNCH_DEFAULTS.replace(verification=False, image_likelihood="global", t_nn=0.6)
    t_loops = [0.1, 0.3, 0.5] if quick else [0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.7]
    t_llcs = [0.65] if quick else [0.5, 0.65, 0.8]
    t_nns = [0.6] if quick else [0.4, 0.6, 0.8]
    print(f"\nKITTI 00 simulated descriptors: {len(recs)} frames, GT {gt.count} pairs, "
          f"{int(np.count_nonzero(np.diff(gt.indptr)))} images with a GT loop; margin 10")
    print(f"{'t_nn':>5} {'t_llc':>6} | {'R@100P':>7} {'best t_loop':>11} | {'P':>5} {'R':>5} at t_loop 0.3 "
          f"| locs continuity | wall (median per run)")
    best = (0.0, None)
    for t_nn in t_nns:
        for t_llc in t_llcs:
            runs, walls = {}, []
            for t_loop in t_loops:
                p: HTMapParams = base.replace(t_nn=t_nn, t_llc=t_llc, t_loop=t_loop)
                one = repeat(lambda p=p: run_mapping(recs, p, distance=l2, keep_trace=False), 1)
                walls.append(one.seconds[0])
                runs[t_loop] = one.result
            ev = recall_at_100_precision({k: v.loops for k, v in runs.items()}, gt, 10)
            at = next((e for e in ev["runs"] if e["run"] == 0.3), ev["runs"][0])
            stats = location_stats(runs[t_loops[0]].img2loc, runs[t_loops[0]].loops)
            print(f"{t_nn:>5} {t_llc:>6} | {ev['recall_at_100_precision']:>7.3f} {str(ev['run']):>11} | "
                  f"{_f(at['precision']):>5} {_f(at['recall']):>5}              | {stats['n_locations']:>4} "
                  f"{stats['continuity']:>10.3f} | {statistics.median(walls):.2f} s")
            if ev["recall_at_100_precision"] > best[0]:
                best = (ev["recall_at_100_precision"], (t_nn, t_llc, ev["run"]))
    print(f"best recall at 100 % precision: {best[0]:.3f} at (t_nn, t_llc, t_loop) = {best[1]}")


def _f(x: float | None) -> str:
    return "  n/a" if x is None else f"{x:.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--quick", action="store_true", help="fewer sizes and sweep values")
    args = ap.parse_args()
    print(f"machine: {machine()} (shared with other jobs: figures taken under load)")
    bench_growth(args.runs, [2_000, 5_000] if args.quick else [2_000, 5_000, 10_000, 21_815])
    bench_kitti(args.data, args.quick)


if __name__ == "__main__":
    main()
