"""Benchmark the trajectory store: first open (parse + write the cache) vs reopening from the disk cache.

Two RobotCar-sized cases (docs/methods.md §2: a 10 km journey has 118,763 INS poses and 35,514 images):
    * 118,763 TUM rows (the built-in TUM parser);
    * 35,514 image poses with exact microsecond timestamps, GPS and one camera of image names.
Each reopen uses a fresh TrajectoryStore on the same cache folder (as a restarted server would), so
nothing comes from memory. Target: reopening 35,514 image poses in 10 ms or less.

Run: ``python benchmarks/bench_cache.py [--runs 15]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import types
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.model.columns import pose_columns, to_json
from odoviz_server.model.parser_base import Progress, no_progress
from odoviz_server.model.trajectory import Trajectory
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.parsers.tum import TumParser
from odoviz_server.registry import Registry, build_registry

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine, repeat  # noqa: E402

INS_POSES = 118_763
IMAGE_POSES = 35_514


class ImagePosesParser(TumParser):
    """TUM rows standing for poses at image timestamps: adds µs times, GPS and stereo_centre names."""

    name = "bench_images"
    cameras = ("stereo_centre",)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        return 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        t = super().load(path, conf, progress)
        us = np.round(t.timestamps_s * 1e6).astype(np.int64)
        gps = np.c_[51.75 + t.positions_xyz_m[:, 1] / 111_000, -1.25 + t.positions_xyz_m[:, 0] / 69_000,
                    t.positions_xyz_m[:, 2]]
        names = np.char.add(us.astype(str), ".png")
        return t.replace(timestamps_us=us, gps_lla=gps, images={"stereo_centre": names})


def write_tum(path: Path, n: int, rate_hz: float) -> None:
    """``n`` TUM rows along a wiggly 2D path starting at a 2014 UNIX time (16-digit µs)."""
    rng = np.random.default_rng(0)
    t = 1418235050.0 + np.arange(n) / rate_hz
    heading = np.cumsum(rng.normal(0, 0.01, n))
    step = 10.0 / rate_hz
    x, y = np.cumsum(step * np.cos(heading)), np.cumsum(step * np.sin(heading))
    q = np.c_[np.zeros((n, 2)), np.sin(heading / 2), np.cos(heading / 2)]
    table = np.c_[t, x, y, rng.normal(0, 0.1, n), q]
    np.savetxt(path, table, fmt=["%.6f"] + ["%.9f"] * 7)


def bench_case(registry: Registry, work: Path, file: Path, parser: str, runs: int) -> dict[str, float]:
    """Median first-open and reopen times (ms) of ``file``, plus cache size and JSON timing."""
    parse_runs = max(3, runs // 5)
    counter = iter(range(10**6))

    def first_open() -> Any:
        return TrajectoryStore(registry, work / f"cold{next(counter)}").open(file, parser)

    parse_ms = repeat(first_open, parse_runs).median_ms
    warm = work / "warm"
    TrajectoryStore(registry, warm).open(file, parser)
    reopen = repeat(lambda: TrajectoryStore(registry, warm).open(file, parser), runs)
    reopen_ms, loaded = reopen.median_ms, reopen.result
    if not loaded.from_cache:
        raise SystemExit("reopen did not come from the cache")
    detect_ms = repeat(lambda: TrajectoryStore(registry, warm).open(file), runs).median_ms if parser == "tum" else 0.0
    as_json = repeat(lambda: to_json(pose_columns(loaded.trajectory)), runs)
    json_ms, data = as_json.median_ms, as_json.result
    entry = TrajectoryStore(registry, warm).entry_path(loaded.id)
    return {"poses": len(loaded.trajectory), "parse_ms": parse_ms, "reopen_ms": reopen_ms, "detect_reopen_ms": detect_ms,
            "entry_mb": entry.stat().st_size / 1e6, "json_ms": json_ms, "json_mb": len(data) / 1e6}



def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=15, help="repetitions for the reopen medians")
    runs = args.parse_args().runs
    registry = build_registry(use_entry_points=False)
    module = types.ModuleType("bench")
    module.register = lambda r: r.add_parser(ImagePosesParser)  # type: ignore[attr-defined]
    registry.load_module(module, "bench", "benchmark")
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        cases = [("TUM rows (INS-sized)", INS_POSES, 50.0, "tum"),
                 ("image poses + 1 camera", IMAGE_POSES, 16.0, "bench_images")]
        for label, n, rate, parser in cases:
            file = work / f"{parser}.txt"
            write_tum(file, n, rate)
            r = bench_case(registry, work / parser, file, parser, runs)
            print(f"{label}: {r['poses']:,} poses, file {file.stat().st_size / 1e6:.1f} MB, "
                  f"cache entry {r['entry_mb']:.1f} MB")
            print(f"  first open (parse + write cache): {r['parse_ms']:.1f} ms")
            print(f"  reopen from disk cache (fresh store): {r['reopen_ms']:.2f} ms (median of {runs})")
            if r["detect_reopen_ms"]:
                print(f"  reopen with parser detection: {r['detect_reopen_ms']:.2f} ms")
            print(f"  all pose columns to JSON: {r['json_ms']:.1f} ms, {r['json_mb']:.1f} MB")


if __name__ == "__main__":
    main()
