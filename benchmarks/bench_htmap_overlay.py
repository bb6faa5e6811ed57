"""HTMap overlay benchmark: a St Lucia-sized result (21,815 images) read, coloured and summarised.

The synthetic run is built in a temporary folder: images walk a route, a new location opens every
2 to 60 images, and three stretches revisit earlier parts of the route, each revisiting image closing a
loop to the image it sees again (about 3,000 loops), as HTMap records them. It is written with
``write_results`` (img2loc + sparse loops + processed loops, plus the empty matrices).

Timed (median, min, max of ``--runs`` calls after one warm-up):
  * the overlay: ``load_result`` (img2loc + processed loops) + ``build_overlay`` + ``location_stats``
    (target <= 1 s);
  * the same reading the sparse file instead of the processed one;
  * the real 870-image OdoViz example, same steps;
  * St Lucia ground truth: reading ``loops_sl.csv`` and ``groundtruth_StLucia.mat``, and evaluating perfect
    detections (each GT row's first match) with ``pr_counts``;
  * with ``--dense``: writing and reading the 21,815-image dense loops file (0.95 GB on disk).
Peak traced memory (tracemalloc) of the streaming .mat reader and of ``scipy.io.loadmat`` is printed once.

Run: ``python benchmarks/bench_htmap_overlay.py [--runs 7] [--data DIR] [--dense]``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA  # noqa: E402
from timing import machine, times_ms  # noqa: E402

from odoviz_server.htmap.evaluate import location_stats, pr_counts  # noqa: E402
from odoviz_server.htmap.groundtruth import read_gt_csv, read_gt_mat  # noqa: E402
from odoviz_server.htmap.overlay import build_overlay  # noqa: E402
from odoviz_server.htmap.results import Loops, load_result, read_loops, write_loops, write_results  # noqa: E402

N_IMAGES = 21_815
INLIERS = 45
REVISITS = ((9_000, 11_500, 1_200), (15_000, 16_000, 6_000), (19_500, 20_300, 300))  # (start, stop, seen-at)


def synthetic_run(n: int = N_IMAGES, seed: int = 0) -> tuple[np.ndarray, Loops]:
    """(N,) img2loc and the loops of a HTMap-like run (see the module docstring)."""
    rng = np.random.default_rng(seed)
    img2loc = np.zeros(n, np.int64)
    query, match = [], []
    loc = top = 0
    left = int(rng.integers(2, 61))
    for i in range(n):
        hit = next((r for r in REVISITS if r[0] <= i < r[1]), None)
        if hit is not None:  # a revisit: the image joins the location of the image it sees again
            j = hit[2] + (i - hit[0])
            img2loc[i] = img2loc[j]
            query.append(i)
            match.append(j)
            if i + 1 == hit[1]:  # leaving the revisit: a new location
                top += 1
                loc, left = top, int(rng.integers(2, 61))
            continue
        img2loc[i] = loc
        left -= 1
        if left == 0:
            top += 1
            loc, left = top, int(rng.integers(2, 61))
    return img2loc, Loops.from_pairs(np.array(query), np.array(match), n)


def report(label: str, times: list[float], target_ms: float | None = None) -> None:
    med = statistics.median(times)
    verdict = "" if target_ms is None else f" (target <= {target_ms:.0f} ms: {'within' if med <= target_ms else 'OVER'})"
    print(f"{label}: median {med:.1f} ms, min {min(times):.1f} ms, max {max(times):.1f} ms over {len(times)} runs"
          f"{verdict}")


def overlay_of(folder: Path, n: int, loops_file: str | None = None) -> Callable[[], object]:
    def run() -> object:
        r = load_result(folder, expected_images=n)
        loops = r.loops if loops_file is None else read_loops(folder / loops_file, expected_images=n)[0]
        overlay = build_overlay(r.img2loc, loops, n_poses=n, source=r.files[0])
        return overlay, location_stats(r.img2loc, loops)
    return run


def peak_mb(fn: Callable[[], object]) -> float:
    tracemalloc.start()
    fn()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak / 2**20


def bench_synthetic(runs: int, dense: bool) -> None:
    img2loc, loops = synthetic_run()
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        report("write img2loc + sparse + processed (21,815 images)",
               times_ms(lambda: write_results(folder, INLIERS, img2loc, loops, loops_format="sparse"), runs))
        stats = location_stats(img2loc, loops)
        print(f"synthetic run: {N_IMAGES} images, {stats['n_locations']} locations, {loops.count} loops, "
              f"continuity {stats['continuity']:.3f} (t_ci {stats['t_ci']})")
        report("overlay 21,815 images: load (processed) + colours/segments + statistics",
               times_ms(overlay_of(folder, N_IMAGES), runs), 1000)
        report("overlay 21,815 images, reading the sparse file instead",
               times_ms(overlay_of(folder, N_IMAGES, f"htmap_loops_{INLIERS}.txt"), runs), 1000)
        r = load_result(folder)
        report("  of which build_overlay alone", times_ms(lambda: build_overlay(r.img2loc, r.loops), runs))
        if dense:
            path = folder / "dense" / f"htmap_loops_{INLIERS}.txt"
            report("write dense loops (21,815², 0.95 GB)", times_ms(lambda: write_loops(path, loops, "dense"), 1))
            print(f"  dense file: {path.stat().st_size / 1e9:.3f} GB")
            report("read dense loops (streamed)", times_ms(lambda: read_loops(path, expected_images=N_IMAGES), 3))
            print(f"  peak traced memory of the dense read: {peak_mb(lambda: read_loops(path)):.1f} MB")


def bench_real(data: Path, runs: int) -> None:
    folder = data / "htmap" / "odoviz_htmap_results"
    report("real OdoViz example (870 images): load + overlay + statistics", times_ms(overlay_of(folder, 870), runs))
    csv = data / "htmap" / "htmap_gt_loops" / "loops_sl.csv"
    mat = data / "htmap" / "emiliofidalgo_gtruths" / "groundtruth_StLucia.mat"
    report("St Lucia GT: read loops_sl.csv", times_ms(lambda: read_gt_csv(csv), runs))
    report("St Lucia GT: read groundtruth_StLucia.mat (streamed)", times_ms(lambda: read_gt_mat(mat), 3))
    gt = read_gt_csv(csv)
    perfect = Loops.from_rows([r[:1] for r in gt.rows()])
    counts = pr_counts(perfect, gt, 50)
    print(f"  perfect detections: P {counts.precision}, R {counts.recall} ({counts.tp} TP, m = 50)")
    report("St Lucia GT: evaluate perfect detections (pr_counts)", times_ms(lambda: pr_counts(perfect, gt, 50), runs))

    import scipy.io

    print(f"peak traced memory, St Lucia .mat: streaming reader {peak_mb(lambda: read_gt_mat(mat)):.0f} MB, "
          f"scipy.io.loadmat {peak_mb(lambda: scipy.io.loadmat(mat)):.0f} MB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--dense", action="store_true", help="also write and read a 0.95 GB dense loops file")
    args = ap.parse_args()
    print(machine())
    bench_synthetic(args.runs, args.dense)
    bench_real(args.data, args.runs)


if __name__ == "__main__":
    main()
