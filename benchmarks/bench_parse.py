"""Parse benchmark: a full-size Oxford RobotCar run into image poses, and KITTI 00.

The full-size run (docs/methods.md §2: 118,763 INS poses at 50 Hz and 35,514 stereo images at 16 Hz) is
built in a temporary folder from the real 2014-12-10-18-10-50 sample (one INS row per stereo frame):
its rows are interpolated at 50 Hz (linear, wrap-safe yaw) and written in the native ins.csv format,
and 35,514 stereo timestamps at 16 Hz with a few dropped frames go into stereo.timestamps.

Run: ``python benchmarks/bench_parse.py [--runs 7] [--data /path/to/shared/data]``.
Prints the median, min and max wall time of the parse (read + interpolate + ENU) per case.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine, times_ms  # noqa: E402

from odoviz_server.registry import Registry, build_registry  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SAMPLE_RUN = "oxford_robotcar/2014-12-10-18-10-50"
INS_ROWS = 118_763
STEREO_FRAMES = 35_514
INS_PERIOD_US = 20_000  # 50 Hz
STEREO_PERIOD_US = 62_500  # 16 Hz
DROPS = 40  # frames the camera "dropped": each one leaves a double gap


def _read_sample(ins_csv: Path) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Header, (R,) int64 times, (R,) status strings and (R, 12) numeric columns of the real ins.csv."""
    lines = ins_csv.read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    times = np.array([int(r[0]) for r in rows], np.int64)
    status = np.array([r[1] for r in rows])
    numbers = np.array([[float(r[i]) for i in (2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14)] for r in rows])
    return lines[:1], times, status, numbers


def resample_ins(ins_csv: Path, out: Path, rows: int = INS_ROWS) -> tuple[int, int]:
    """Write ``rows`` INS rows at 50 Hz interpolated from the real sample; returns the time span (µs)."""
    header, times, status, numbers = _read_sample(ins_csv)
    t = times[0] + np.arange(rows, dtype=np.int64) * INS_PERIOD_US
    if t[-1] > times[-1]:
        raise SystemExit(f"the sample spans too little time for {rows} rows at 50 Hz")
    cols = [np.interp(t, times, numbers[:, j]) for j in range(11)]
    yaw = np.unwrap(numbers[:, 11])
    cols.append(np.mod(np.interp(t, times, yaw), 2 * np.pi))
    near = np.clip(np.searchsorted(times, t), 0, len(times) - 1)
    with open(out, "w") as f:
        f.write(header[0] + "\n")
        for k in range(rows):
            v = [f"{c[k]:.6f}" for c in cols]
            f.write(f"{t[k]},{status[near[k]]},{','.join(v[:6])},30U,{','.join(v[6:])}\n")
    return int(t[0]), int(t[-1])


def write_stereo_timestamps(out: Path, start_us: int, frames: int = STEREO_FRAMES, seed: int = 0) -> None:
    """``frames`` lines ``<µs> <chunk>`` at 16 Hz from ``start_us``, with ``DROPS`` dropped frames."""
    rng = np.random.default_rng(seed)
    steps = np.full(frames, STEREO_PERIOD_US, np.int64)
    steps[rng.choice(np.arange(1, frames), DROPS, replace=False)] *= 2
    steps += rng.integers(-300, 300, frames)  # trigger jitter of a few hundred µs
    steps[0] = 5_000
    t = start_us + np.cumsum(steps)
    chunk = 1 + np.arange(frames) // 4000
    out.write_text("".join(f"{a} {c}\n" for a, c in zip(t, chunk, strict=True)))


def build_full_run(data: Path, folder: Path) -> Path:
    """The full-size run under ``folder``; returns its ``gps/ins.csv``."""
    run = folder / "oxford_robotcar" / "full-size"
    (run / "gps").mkdir(parents=True)
    start, end = resample_ins(data / SAMPLE_RUN / "gps" / "ins.csv", run / "gps" / "ins.csv")
    write_stereo_timestamps(run / "stereo.timestamps", start)
    return run / "gps" / "ins.csv"


def report(label: str, times: list[float], target_ms: float) -> None:
    med = statistics.median(times)
    verdict = "within" if med <= target_ms else "OVER"
    print(f"{label}: median {med:.1f} ms, min {min(times):.1f} ms, max {max(times):.1f} ms "
          f"over {len(times)} runs (target <= {target_ms:.0f} ms: {verdict})")


def bench_robotcar(registry: Registry, data: Path, runs: int) -> None:
    parser = registry.parser("robotcar_ins")()
    with tempfile.TemporaryDirectory() as tmp:
        ins = build_full_run(data, Path(tmp))
        conf = parser.resolve_conf({"poses_at": "images"})
        t = parser.load(ins, conf)
        print(f"RobotCar full-size: {INS_ROWS} INS rows, {len(t)} image poses, "
              f"{len(t) - int(np.count_nonzero(np.asarray(t.valid)))} outside the INS span")
        report("RobotCar INS -> image poses", times_ms(lambda: parser.load(ins, conf), runs), 150)


def bench_kitti(registry: Registry, data: Path, runs: int) -> None:
    names = [n for n in registry.parsers if n == "kitti"] or [n for n in registry.parsers if n.startswith("kitti")]
    if not names:
        print("KITTI 00: skipped (no KITTI parser registered: parsers/kitti.py is missing)")
        return
    parser = registry.parser(names[0])()
    path = data / "kitti_odometry" / "KITTI_00_gt.txt"
    conf = parser.resolve_conf({})
    print(f"KITTI 00 ({names[0]}): {len(parser.load(path, conf))} poses")
    report("KITTI 00", times_ms(lambda: parser.load(path, conf), runs), 20)


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=7)
    args.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared/data folder")
    opts = args.parse_args()
    print(f"machine: {machine()}")
    registry = build_registry(use_entry_points=False)
    bench_robotcar(registry, opts.data, opts.runs)
    bench_kitti(registry, opts.data, opts.runs)


if __name__ == "__main__":
    main()
