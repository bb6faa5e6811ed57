"""HTMap end to end through ``pipeline.run_htmap``: simulated KITTI 00 descriptors and the demo's images.

1. **KITTI 00**: the real 4,541 poses of ``kitti_odometry/KITTI_00_gt.txt``; 128-d descriptors simulated as
   a smooth function of position and heading plus noise (random Fourier features, as
   ``bench_htmap_mapper.py`` builds them) in a ``.npz`` keyed by image name; verification off, so the loop
   test is posterior > t_loop and the sweep is over t_loop; image likelihood 'global'. Evaluated against
   the real ``loops_k00.csv`` with HTMap's protocol (margin 10): recall at 100 % precision, and the runtime
   (wall of the whole call, median of ``--runs``) with the per-stage sums.
2. **Demo**: the demo run ``oxford_robotcar/2014-11-14-12-05-31`` (rendered Bayer GBRG images) sampled at
   the parser's defaults (288 images), PHOG + FAST/ORB + verification, a t_inliers sweep; ground truth
   derived from the trajectory (within 15 m, j <= i − disc_recent); images described with 1 and 2 workers.

Run: ``python benchmarks/bench_htmap_kitti.py [--runs 3] [--data DIR] [--demo DIR]`` (the demo is generated
into a temporary folder unless ``--demo`` names one already generated).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA  # noqa: E402
from timing import machine, repeat  # noqa: E402

from odoviz_server.htmap.htmap_params import LAUNCH_DEFAULTS  # noqa: E402
from odoviz_server.htmap.mapper import STAGES  # noqa: E402
from odoviz_server.htmap.pipeline import run_htmap  # noqa: E402
from odoviz_server.htmap.simulate import kitti_descriptors  # noqa: E402

DIM = 128
KITTI_SWEEP = [0.1, 0.2, 0.3, 0.5]
DEMO_SWEEP = [10, 15, 20, 25, 30]
DEMO_RUN = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"


def kitti_npz(data: Path, folder: Path, seed: int = 3) -> tuple[Path, list[Path]]:
    """The simulated descriptors as ``descriptors`` (4541, 128) + ``paths``, and the (absent) image paths."""
    g = kitti_descriptors(data / "kitti_odometry" / "KITTI_00_gt.txt", DIM, seed)
    names = [f"{i:06d}.png" for i in range(len(g))]
    np.savez(folder / "k00.npz", descriptors=g, paths=np.array(names))
    return folder / "k00.npz", [folder / "image_2" / s for s in names]


def report(title: str, walls: list[float], s: dict[str, Any], key: str) -> None:
    print(f"\n{title}: {s['n_images']} images, median wall {statistics.median(walls):.2f} s "
          f"(min {min(walls):.2f}, max {max(walls):.2f}, {len(walls)} runs)")
    print(f"  recall at 100 % precision: {s['recall_at_100_precision']:.3f} at {key} = {s['sweep_evaluation']['run']}")
    print(f"  {key:>9} | {'P':>5} {'R':>5} {'TP':>4} {'FP':>4} | locs continuity | FPLC mean distinct. | map s")
    for r in s["runs"]:
        e, f = r["evaluation"], r["fplc"]
        p = "  n/a" if e["precision"] is None else f"{e['precision']:.3f}"
        d = "inf" if f["distinctiveness"] is None else f"{f['distinctiveness']:.2f}"
        print(f"  {r['run']:>9} | {p} {e['recall']:.3f} {e['tp']:>4} {e['fp']:>4} | {r['n_locations']:>4} "
              f"{r['stats']['continuity']:>10.3f} | {f['fplc_mean']:>9.3f} {d:>9} | {r['stage_seconds']['wall']:.2f}")
    rt = s["runtime_s"]
    print("  runtime s (last run, summed over the sweep): "
          + ", ".join(f"{k} {rt[k]:.3f}" for k in ("describe_wall", "global_desc", "detect", "local_desc", *STAGES,
                                                   "mapping_wall", "evaluate_and_write", "total")))


def bench_kitti(data: Path, runs: int) -> None:
    params = LAUNCH_DEFAULTS.replace(verification=False, image_likelihood="global", t_nn=0.4, t_llc=0.8)
    with tempfile.TemporaryDirectory() as tmp:
        npz, images = kitti_npz(data, Path(tmp))
        gt = data / "htmap" / "htmap_gt_loops" / "loops_k00.csv"
        t = repeat(lambda: run_htmap(
            images, descriptor={"name": "precomputed", "path": str(npz)}, params=params, sweep=KITTI_SWEEP,
            sweep_param="t_loop", workdir=Path(tmp) / "work", ground_truth=gt), runs)
        walls, s = list(t.seconds), t.result
    print(f"KITTI 00 params: t_nn {params.t_nn}, t_llc {params.t_llc}, disc_recent {params.disc_recent}, "
          f"image_likelihood {params.image_likelihood}, t_loop sweep {KITTI_SWEEP}")
    report("KITTI 00, simulated 128-d descriptors, verification off", walls, s, "t_loop")


def demo_frames(root: Path, folder: Path) -> dict[str, Any]:
    from odoviz_server.curation.exports import Traversal
    from odoviz_server.curation.pipelines import sample
    from odoviz_server.model.pose_images import pose_image_ref
    from odoviz_server.model.trajectory_store import TrajectoryStore
    from odoviz_server.registry import build_registry

    store = TrajectoryStore(build_registry(use_entry_points=False), folder / "cache", data_root=root)
    loaded = store.open(root / DEMO_RUN)
    kept = sample(Traversal.of(loaded))
    refs = [pose_image_ref(loaded, int(i), None, root) for i in kept.indices]
    xy = loaded.trajectory.positions_xyz_m[kept.indices][:, list(loaded.parser.ground_axes)]
    lines = ["img,index,loops"]
    for i, ref in enumerate(refs):
        near = np.flatnonzero(np.linalg.norm(xy[:max(i - 19, 0)] - xy[i], axis=1) < 15.0)
        lines.append(f"{ref.name},{i},{';'.join(map(str, near.tolist()))}")
    (folder / "loops_demo.csv").write_text("\n".join(lines) + "\n")
    return {"paths": [r.path for r in refs], "bayer": [r.bayer for r in refs], "gt": folder / "loops_demo.csv"}


def bench_demo(demo: Path | None, runs: int) -> None:
    from odoviz_server.demo import generate

    params = LAUNCH_DEFAULTS.replace(disc_recent=20, t_nn=0.7)
    with tempfile.TemporaryDirectory() as tmp:
        root = demo if demo is not None else generate(Path(tmp) / "demo", images=True)
        frames = demo_frames(root, Path(tmp))
        for workers in (1, 2):
            t = repeat(lambda w=workers: run_htmap(
                frames["paths"], bayer=frames["bayer"], descriptor={"name": "phog"}, params=params,
                sweep=DEMO_SWEEP, workdir=Path(tmp) / f"work{w}", ground_truth=frames["gt"], workers=w), runs)
            walls, s = list(t.seconds), t.result
            per_image = 1e3 * s["runtime_s"]["describe_wall"] / s["n_images"]
            report(f"demo {DEMO_RUN.split('/')[1]}, PHOG + FAST/ORB + verification, workers {workers} "
                   f"(describe {per_image:.1f} ms/image wall)", walls, s, "t_inliers")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--demo", type=Path, default=None, help="an already generated demo data root")
    args = ap.parse_args()
    print(f"machine: {machine()} (shared with other jobs: figures taken under load)")
    bench_kitti(args.data, args.runs)
    bench_demo(args.demo, args.runs)


if __name__ == "__main__":
    main()
