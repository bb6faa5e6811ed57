"""Retrieval-review benchmark: the real top-k epochs with all their metrics, and exact chunked top-k.

(i) Load the seven real ``distances_<epoch>.npz`` files and ``data.json``
    (shared/data/oxford_robotcar/odoviz_robotcar_embeddings) and compute every epoch's metrics
    (recall@k and precision@k for k = 1…25, ROC AUC, AP, NMI). Target ≤ 200 ms in all.
(ii) Exact top-25 of 10,000 queries against 100,000 database descriptors, 256-d float32, uniform
    random in [0, 1), on 2 BLAS threads. Target ≤ 30 s within 2 GB; the peak RSS of the process
    (``resource.getrusage``) is printed, and a sample of queries is checked against brute force.

Run: ``python benchmarks/bench_retrieval.py [--runs 7] [--topk-runs 3] [--threads 2] [--quick]``.
``--quick`` runs (ii) at 1,000 × 10,000 for a smoke test. Prints medians (with min and max) of the
timed calls after one warm-up call (for (ii), no warm-up: each run is seconds long).
"""

from __future__ import annotations

import argparse
import resource
import statistics
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA, report  # noqa: E402
from timing import machine, repeat, times_ms  # noqa: E402

from odoviz_server.review.metrics import epoch_metrics  # noqa: E402
from odoviz_server.review.readers import find_epochs, load_epoch, load_image_index  # noqa: E402
from odoviz_server.review.topk import DEFAULT_MAX_BYTES, exact_sq_distances, top_k  # noqa: E402

EMBEDDINGS = "oxford_robotcar/odoviz_robotcar_embeddings"
FULL = (10_000, 100_000, 256)
QUICK = (1_000, 10_000, 256)
K = 25


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (Linux reports KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_and_score(folder: Path) -> list[dict[str, object]]:
    """(i): everything the review page needs from the original format."""
    load_image_index(folder / "data.json")
    return [epoch_metrics(load_epoch(p), K) for p in find_epochs(folder)]


def bench_epochs(data: Path, runs: int) -> None:
    folder = data / EMBEDDINGS
    if not folder.is_dir():
        print(f"(i) skipped: {folder} not found")
        return
    metrics = load_and_score(folder)
    print(f"(i) {len(metrics)} epochs, B = {metrics[0]['batch_size']}: "
          + ", ".join(f"{m['epoch']}: R@1 {m['recall_at_k'][0]:.2f} AUC {m['roc_auc']:.3f} "  # type: ignore[index]
                      f"NMI {m['nmi']:.3f}" for m in metrics))
    report("(i) load 7 epochs + data.json, all metrics", times_ms(lambda: load_and_score(folder), runs), 200)


def check_sample(q: np.ndarray, d: np.ndarray, indices: np.ndarray, samples: int = 8) -> bool:
    """Brute-force float64 (stable argsort) of a few queries equals the result."""
    for i in np.linspace(0, len(q) - 1, samples).astype(int):
        sq = np.concatenate([exact_sq_distances(q[i], d[s:s + 10_000]) for s in range(0, len(d), 10_000)])
        if not np.array_equal(np.argsort(sq, kind="stable")[:K], indices[i]):
            return False
    return True


def bench_topk(size: tuple[int, int, int], runs: int, threads: int) -> None:
    nq, nd, dim = size
    rng = np.random.default_rng(0)
    q = rng.random((nq, dim), dtype=np.float32)
    d = rng.random((nd, dim), dtype=np.float32)
    before = peak_rss_mb()
    timed = repeat(lambda: top_k(q, d, K), max(runs, 1))
    times, result = timed.seconds, timed.result
    med = statistics.median(times)
    peak = peak_rss_mb()
    verdict = "within" if med <= 30 and peak <= 2048 else "OVER"
    print(f"(ii) top-{K} of {nq:,} x {nd:,} x {dim} float32 on {threads} threads, max_bytes "
          f"{DEFAULT_MAX_BYTES >> 20} MiB: median {med:.2f} s, min {min(times):.2f} s, max {max(times):.2f} s "
          f"over {runs} runs; peak RSS {peak:.0f} MiB (inputs {(q.nbytes + d.nbytes) / 2**20:.0f} MiB, "
          f"{before:.0f} MiB before the first call); exact fallbacks {result.fallback_queries}; "
          f"sample equals brute force: {check_sample(q, d, result.indices)} "
          f"(target <= 30 s within 2 GB{'' if nq == FULL[0] else ', full size only'}: {verdict})")


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=7)
    args.add_argument("--topk-runs", type=int, default=3)
    args.add_argument("--threads", type=int, default=2, help="BLAS threads for (ii)")
    args.add_argument("--quick", action="store_true", help=f"(ii) at {QUICK[0]:,} x {QUICK[1]:,}")
    args.add_argument("--data", type=Path, default=DEFAULT_DATA)
    a = args.parse_args()
    print(f"machine: {machine()}")
    bench_epochs(a.data, a.runs)
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # threadpoolctl comes with scikit-learn (test extra); without it, all cores
        print("threadpoolctl not installed: BLAS uses its default thread count")
        bench_topk(QUICK if a.quick else FULL, a.topk_runs, 0)
        return
    with threadpool_limits(limits=a.threads, user_api="blas"):
        bench_topk(QUICK if a.quick else FULL, a.topk_runs, a.threads)


if __name__ == "__main__":
    main()
