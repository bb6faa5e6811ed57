"""The whole path on the full-size RobotCar run: file -> image poses -> sample -> match, and at 10x.

Stages, each timed as a median of ``--runs`` (default 7) after one untimed call:
    * parse: ``robotcar_ins`` (``poses_at: images``) of ``gps/ins.csv`` + ``stereo.timestamps``, no cache;
    * reopen: ``TrajectoryStore.open`` of the same file from its disk cache entry, each time with a
      fresh store (nothing from the store's memory); three cameras of image names; once as a
      server reopens (the process has verified the entry's checksum and allowed its companions
      before) and once with that forgotten, as the first reopen after a restart;
    * sample: ``curation.sample`` (12 m / 15 deg) of the reopened trajectory, as the slider, API, CLI
      and jobs call it (repeated calls on one loaded trajectory); the first call on a fresh
      trajectory is shown apart;
    * match: ``curation.match`` of the sampled poses against all poses of a second traversal
      (``bench_curation.second_traversal``: the route driven again, 1 m aside, speed ±20 %).

The full-size run is ``bench_parse.build_full_run`` (118,763 INS rows at 50 Hz, 35,514 stereo
timestamps). The 10x run drives that route ten times over, one lap after the other (1,187,630
rows, 355,140 timestamps). Files are written once into ``--work`` (default: a temporary folder).

``--save FILE --stages parse,reopen,sample,match`` writes the stages' outputs (poses, sampled
indices, matches) to an ``.npz``; ``--compare FILE`` checks the current outputs against one saved
earlier (poses to 1e-9 m, indices and matches exactly) and exits 1 on a difference.

Run: ``python benchmarks/bench_full_path.py [--runs 7] [--sizes 1 10] [--work DIR] [--data DIR]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_curation import second_traversal  # noqa: E402
from bench_parse import DEFAULT_DATA, build_full_run  # noqa: E402
from timing import machine, repeat  # noqa: E402

from odoviz_server.curation import pipelines as curation  # noqa: E402
from odoviz_server.curation.exports import Traversal  # noqa: E402
from odoviz_server.curation.matching import MatchParams  # noqa: E402
from odoviz_server.model import cache_entry, trajectory_store  # noqa: E402
from odoviz_server.model.limits import InputLimits  # noqa: E402
from odoviz_server.model.trajectory import Trajectory  # noqa: E402
from odoviz_server.model.trajectory_store import TrajectoryStore  # noqa: E402
from odoviz_server.registry import Registry, build_registry  # noqa: E402

CONF = {"poses_at": "images"}
LIMITS = InputLimits(default=1 << 40)  # the 10x file (200 MB) is over the server's default input limit
STAGES = ("parse", "reopen", "sample", "match")
POSE_TOL_M = 1e-9


# -- data ----------------------------------------------------------------------------------------
def full_size(work: Path, data: Path) -> Path:
    """``<work>/oxford_robotcar/full-size/gps/ins.csv``, built once."""
    ins = work / "oxford_robotcar" / "full-size" / "gps" / "ins.csv"
    if not ins.exists():
        build_full_run(data, work)
    return ins


def laps(work: Path, data: Path, times: int) -> Path:
    """The full-size run driven ``times`` times in a row (INS rows and stereo timestamps shifted
    by whole laps), built once into ``<work>/oxford_robotcar/laps-<times>/``."""
    src = full_size(work, data)
    run = work / "oxford_robotcar" / f"laps-{times}"
    ins = run / "gps" / "ins.csv"
    if ins.exists():
        return ins
    (run / "gps").mkdir(parents=True, exist_ok=True)
    header, *rows = src.read_text().splitlines()
    stamps = src.parent.parent.joinpath("stereo.timestamps").read_text().split()
    first, last = int(rows[0].split(",", 1)[0]), int(rows[-1].split(",", 1)[0])
    lap_us = last - first + 20_000  # one INS period after the last row
    tails = [r.split(",", 1)[1] for r in rows]
    row_us = np.array([int(r.split(",", 1)[0]) for r in rows], np.int64)
    img_us = np.array(stamps[0::2], np.int64)
    with open(ins, "w") as f:
        f.write(header + "\n")
        for k in range(times):
            f.writelines(f"{t},{tail}\n" for t, tail in zip((row_us + k * lap_us).tolist(), tails, strict=True))
    with open(run / "stereo.timestamps", "w") as f:
        for k in range(times):
            f.writelines(f"{t} {1 + (k * len(img_us) + i) // 4000}\n"
                         for i, t in enumerate((img_us + k * lap_us).tolist()))
    return ins


# -- stages --------------------------------------------------------------------------------------
class Path_:
    """The stages on one file, sharing a registry and a warm cache folder."""

    def __init__(self, registry: Registry, ins: Path, cache: Path) -> None:
        self.registry, self.ins, self.cache = registry, ins, cache
        self.parser = registry.parser("robotcar_ins")()
        self.conf = self.parser.resolve_conf(CONF)

    def parse(self) -> Trajectory:
        return self.parser.load(self.ins, self.conf)

    def reopen(self) -> Any:
        loaded = self.store().open(self.ins, "robotcar_ins", dict(CONF))
        if not loaded.from_cache:
            raise SystemExit("reopen did not come from the disk cache")
        return loaded

    def warm(self) -> Any:
        """Write the disk cache entry (first open) and return it."""
        return self.store().open(self.ins, "robotcar_ins", dict(CONF))

    def store(self) -> TrajectoryStore:
        """A fresh store on the cache folder (nothing from memory)."""
        return TrajectoryStore(self.registry, self.cache, input_limits=LIMITS)


def timed(label: str, fn: Callable[[], Any], runs: int) -> Any:
    """Print the wall-time median, min and max of ``fn`` and the median CPU time of this process
    (``time.process_time``: what the call cost, less the time other jobs held the CPUs)."""
    cpu: list[float] = []

    def call() -> Any:
        start = time.process_time()
        result = fn()
        cpu.append(time.process_time() - start)
        return result

    t = repeat(call, runs, warmup=1)
    print(f"  {label}: median {t.median_ms:.2f} ms, min {t.min_ms:.2f}, max {t.max_ms:.2f} over {t.runs} runs; "
          f"CPU {statistics.median(cpu[1:]) * 1e3:.2f} ms", flush=True)
    return t.result


def run_size(registry: Registry, ins: Path, cache: Path, runs: int, stages: set[str]) -> dict[str, np.ndarray]:
    """Time each stage on ``ins``; returns the outputs for ``--save`` / ``--compare``."""
    p = Path_(registry, ins, cache)
    out: dict[str, np.ndarray] = {}
    rows = ins.read_bytes().count(b"\n") - 1
    print(f"{ins.parent.parent.name}: {rows:,} INS rows, {ins.stat().st_size / 1e6:.1f} MB", flush=True)
    if "parse" in stages:
        t = timed("parse -> image poses (no cache)", p.parse, runs)
        out.update(poses_of("parse", t))
        if stages == {"parse"}:
            return out  # only the parse was asked for
    first = p.warm()
    entry = TrajectoryStore(registry, cache).entry_path(first.id)
    print(f"  {len(first.trajectory):,} image poses, cameras {', '.join(first.trajectory.cameras)}; "
          f"cache entry {entry.stat().st_size / 1e6:.1f} MB")
    loaded = timed("reopen from the disk cache (fresh store)", p.reopen, runs)
    def first_reopen() -> Any:
        forget()
        return p.reopen()

    timed("reopen, as the first in a process (nothing remembered)", first_reopen, runs)
    if "reopen" in stages:
        out.update(poses_of("reopen", loaded.trajectory))
    trav = Traversal.of(loaded)
    timed("reopen + the first sample of it", lambda: curation.sample(Traversal.of(p.reopen())), runs)
    kept = timed("sample 12 m / 15 deg of a loaded trajectory", lambda: curation.sample(trav, 12.0, 15.0), runs)
    print(f"  {len(kept.indices):,} poses kept")
    if "sample" in stages:
        out["sample_indices"] = np.asarray(kept.indices)
    other = Traversal(second_traversal(loaded.trajectory), trav.parser, trav.conf, Path("second.csv"))
    matches = timed(f"match {len(kept.indices):,} sampled x {len(other.trajectory):,}",
                    lambda: curation.match(trav, kept.indices, [other], MatchParams()), runs)[0]
    print(f"  {int(np.count_nonzero(matches.matches >= 0)):,} matched")
    if "match" in stages:
        out.update({f"match_{k}": np.asarray(getattr(matches, k)) for k in ("queries", "matches", "delta_m", "loss")})
    return out


def forget() -> None:
    """Drop what a process remembers between reopens (checksums verified per entry stamp, companions
    allowed per lstat identity), so the next reopen costs what the first after a restart does."""
    cache_entry._VERIFIED.clear()
    trajectory_store._ALLOWED.clear()


def poses_of(prefix: str, t: Trajectory) -> dict[str, np.ndarray]:
    """Every array of ``t`` under ``<prefix>_<field>`` (image names as ``<prefix>_images_<camera>``)."""
    out = {f"{prefix}_{name}": np.asarray(getattr(t, name))
           for name in ("timestamps_s", "timestamps_us", "positions_xyz_m", "orientations_wxyz", "headings_deg",
                        "gps_lla", "valid", "indices") if getattr(t, name) is not None}
    out.update({f"{prefix}_images_{cam}": np.asarray(names) for cam, names in t.images.items()})
    return out


def compare(saved: dict[str, np.ndarray], now: dict[str, np.ndarray]) -> bool:
    """Print each saved output's verdict; True when all that were measured again agree."""
    ok = True
    for key, want in saved.items():
        if key not in now:
            continue
        got = now[key]
        if want.dtype.kind == "f":
            same = want.shape == got.shape and bool(np.all((np.abs(got - want) <= POSE_TOL_M)
                                                           | (np.isnan(got) & np.isnan(want))))
            worst = float(np.nanmax(np.abs(got - want))) if same or want.shape == got.shape else float("nan")
            print(f"  {key}: {'same' if same else 'DIFFERENT'} (max |diff| {worst:.3g})")
        else:
            same = want.shape == got.shape and bool(np.array_equal(want, got))
            print(f"  {key}: {'same' if same else 'DIFFERENT'}")
        ok &= same
    return ok


def main() -> None:
    args = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    args.add_argument("--runs", type=int, default=7)
    args.add_argument("--sizes", type=int, nargs="+", default=[1, 10], help="1 = full size, 10 = ten laps")
    args.add_argument("--work", type=Path, help="folder for the generated runs (kept); default a temp folder")
    args.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the shared/data folder")
    args.add_argument("--stages", default=",".join(STAGES), help=f"outputs to --save/--compare: {','.join(STAGES)}")
    args.add_argument("--save", type=Path, help="write the outputs (full size) to this .npz, merged into it")
    args.add_argument("--compare", type=Path, help="check the outputs (full size) against this .npz")
    opts = args.parse_args()
    stages = {s for s in opts.stages.split(",") if s}
    print(f"machine: {machine()}; load average {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    registry = build_registry(use_entry_points=False)
    with tempfile.TemporaryDirectory() as tmp:
        work = opts.work or Path(tmp)
        ok = True
        for size in opts.sizes:
            ins = full_size(work, opts.data) if size == 1 else laps(work, opts.data, size)
            outputs = run_size(registry, ins, Path(tmp) / f"cache-{size}", opts.runs, stages)
            if size != 1:
                continue
            if opts.save:
                old = dict(np.load(opts.save)) if opts.save.exists() else {}
                np.savez(opts.save, **{**old, **outputs})
                print(f"  saved {', '.join(sorted(outputs))} to {opts.save}")
            if opts.compare:
                ok = compare(dict(np.load(opts.compare)), outputs)
                print(f"  outputs {'identical to' if ok else 'DIFFER from'} {opts.compare}")
        print(f"load average at the end {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
