"""Descriptor training and embedding benchmarks (docs/training.md, "Performance"), and the demo check.

``speed`` (default): medians of ``--runs`` timed repeats after one warm-up, on ``--device``:
  * one Eq. 4.3 batch (b = L·n_s = 10·3 = 30 images at 240×135): forward, custom loss (Eq. 4.9),
    backward and an Adam step, for the tiny and the ResNet-18 backbone (and ResNet-50 with --resnet50);
    throughput = 30 / (time per batch), images/s;
  * the data side of a batch: decoding 30 PNG frames, the working-size resize and the augmentation;
  * ``embed`` per image: decode + resize (1 thread and ``--workers`` threads) and the model (batch 64,
    inference mode), with the projection to 21,815 images (St Lucia's length).

``quality``: train a small model for ``--minutes`` on the demo's three RobotCar traversals (``--data``,
a demo data root; ``odoviz demo DIR`` writes one) and compare its test-split retrieval with its own
untrained weights and with PHOG (χ² distances) on the same images.

Run: ``python benchmarks/bench_training.py [speed] [--runs 5] [--device cpu|cuda]`` or
``python benchmarks/bench_training.py quality --data DEMO_ROOT [--minutes 4]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine, repeat  # noqa: E402

ST_LUCIA_IMAGES = 21_815


def median_ms(fn: Callable[[], object], runs: int, sync: Callable[[], None] = lambda: None) -> tuple[float, float, float]:
    """(median, min, max) wall ms of ``runs`` calls after one warm-up."""
    t = repeat(fn, runs, warmup=1, sync=sync)
    return t.median_ms, t.min_ms, t.max_ms


def show(label: str, t: tuple[float, float, float], extra: str = "") -> None:
    print(f"{label}: median {t[0]:.2f} ms (min {t[1]:.2f}, max {t[2]:.2f}){extra}")


def synthetic_frames(folder: Path, n: int, size: tuple[int, int] = (1280, 960)) -> list[Path]:
    """``n`` PNG frames of ``size`` (RobotCar's stereo resolution), smooth random texture."""
    rng = np.random.default_rng(0)
    paths = []
    for k in range(n):
        small = rng.integers(0, 256, (size[1] // 16, size[0] // 16, 3), dtype=np.uint8)
        image = cv2.GaussianBlur(cv2.resize(small, size, interpolation=cv2.INTER_NEAREST), (7, 7), 0)
        paths.append(folder / f"{k:04d}.png")
        cv2.imwrite(str(paths[-1]), image)
    return paths


def bench_speed(args: argparse.Namespace) -> None:
    import torch

    from odoviz_server.training.augment import Augment, augment, resize
    from odoviz_server.training.losses import batch_loss
    from odoviz_server.training.model import DescriptorNet
    from odoviz_server.training.params import ModelParams
    from odoviz_server.training.torch_support import describe_device, pick_device, set_threads

    device = pick_device(args.device)
    set_threads(args.threads)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    print(f"machine: {machine()}; torch {torch.__version__}, {torch.get_num_threads()} threads; "
          f"device {describe_device(device)}")
    size = (240, 135)
    labels = torch.arange(10).repeat_interleave(3).to(device)
    backbones = ["tiny", "resnet18"] + (["resnet50"] if args.resnet50 else [])
    for backbone in backbones:
        model = DescriptorNet(ModelParams(backbone=backbone)).to(device).train()
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        x = torch.rand(30, 3, size[1], size[0], device=device)

        def step(model: Any = model, opt: Any = opt, x: Any = x) -> None:
            loss = batch_loss("custom", model(x), labels)
            opt.zero_grad()
            loss.backward()
            opt.step()

        t = median_ms(step, args.runs, sync)
        show(f"train_descriptor {backbone} b=30 at 240x135 (forward+loss+backward+Adam)", t,
             f" = {30e3 / t[0]:.1f} images/s")
    with tempfile.TemporaryDirectory() as tmp:
        frames = synthetic_frames(Path(tmp), 30)
        rng = np.random.default_rng(0)
        settings = Augment()

        def data_side() -> None:
            for p in frames:
                work = resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (480, 270))
                augment(work, size, settings, rng)

        show("data side of one batch (decode 30 1280x960 PNGs + resize to 480x270 + augment, 1 thread)",
             median_ms(data_side, args.runs))
        bench_embed(args, frames, device, sync)


def bench_embed(args: argparse.Namespace, frames: list[Path], device: Any, sync: Callable[[], None]) -> None:
    from concurrent.futures import ThreadPoolExecutor

    import torch

    from odoviz_server.training.augment import resize
    from odoviz_server.training.model import DescriptorNet
    from odoviz_server.training.params import ModelParams

    def decode(p: Path) -> np.ndarray:
        return resize(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), (240, 135))

    one = median_ms(lambda: [decode(p) for p in frames], args.runs)
    with ThreadPoolExecutor(args.workers) as pool:
        many = median_ms(lambda: list(pool.map(decode, frames)), args.runs)
    n = len(frames)
    show(f"embed decode+resize per image, 1 thread ({n} PNGs 1280x960)", tuple(v / n for v in one))  # type: ignore[arg-type]
    show(f"embed decode+resize per image, {args.workers} threads", tuple(v / n for v in many))  # type: ignore[arg-type]
    for backbone in ("tiny", "resnet18"):
        model = DescriptorNet(ModelParams(backbone=backbone)).to(device).eval()
        x = torch.rand(64, 3, 135, 240, device=device)

        def forward(model: Any = model, x: Any = x) -> None:
            with torch.inference_mode():
                model(x).cpu()

        t = median_ms(forward, args.runs, sync)
        per = t[0] / 64
        total = (per + many[0] / n) * ST_LUCIA_IMAGES / 1e3
        show(f"embed model {backbone} per image (batch 64, 240x135)", tuple(v / 64 for v in t),  # type: ignore[arg-type]
             f"; {ST_LUCIA_IMAGES} images: about {total:.0f} s with decode on {args.workers} threads "
             f"(decode and model in sequence)")


def bench_quality(args: argparse.Namespace) -> None:
    """Train on the demo's RobotCar traversals for a time budget; compare with untrained and PHOG."""
    from odoviz_server.htmap.global_descriptors import chi2_distances
    from odoviz_server.htmap.phog import phog
    from odoviz_server.registry import build_registry
    from odoviz_server.training.data import ImageLoader
    from odoviz_server.training.descriptor_job import prepare, run_training
    from odoviz_server.training.evaluation import score, slot_labels, write_distances
    from odoviz_server.training.params import TrainDescriptorParams

    data = Path(args.data).resolve()
    runs = sorted((data / "oxford_robotcar").iterdir())
    paths = [r / "gps" / "ins.csv" for r in runs if (r / "gps" / "ins.csv").is_file()]
    params = TrainDescriptorParams(backbone="tiny", tiny_width=16, conv_blocks=1, block_channels=128,
                                   embedding_dim=64, image_width=160, image_height=120, epochs=args.epochs,
                                   lr=1e-3, lr_decay=0.98, device=args.device, eval_classes=40,
                                   eval_per_class=6, workers=2, seed=0, test_fraction=args.test_fraction,
                                   val_fraction=args.val_fraction, threads=args.threads)
    registry = build_registry()
    state = Path(tempfile.mkdtemp(prefix="odoviz-train-"))
    work = state / "jobs" / ("0" * 32) / "work"
    work.mkdir(parents=True)
    deadline = time.monotonic() + 60 * args.minutes
    start = time.perf_counter()

    def stop() -> bool:
        return time.monotonic() > deadline

    from odoviz_server.training.descriptor_job import TrainingCancelled

    try:
        summary = run_training(params, paths[0], paths[1:], None, work, data, state, registry,
                               progress=lambda f, m: None, log=print, cancelled=stop)
    except TrainingCancelled:  # the time budget ran out: resume the last checkpoint for the last epochs
        done = json.loads((work / "curve.json").read_text())["curve"][-1]["epoch"]
        print(f"time budget reached after epoch {done}; finishing from its checkpoint")
        work2 = state / "jobs" / ("1" * 32) / "work"
        work2.mkdir(parents=True)
        summary = run_training(params.model_copy(update={"epochs": done + 1, "resume_from": "0" * 32}), paths[0],
                               paths[1:], None, work2, data, state, registry, progress=lambda f, m: None, log=print)
        work = work2
    elapsed = time.perf_counter() - start
    curve = json.loads((work / "curve.json").read_text())["curve"]
    # PHOG on the same test images, chi-square distances, the same scoring.
    from odoviz_server.curation.exports import Traversal  # noqa: F401  (documented input type)
    from odoviz_server.training.descriptor_job import load_traversals

    traversals = load_traversals(registry, state, data, paths, None, None, lambda f, m: None)
    prep = prepare(params, traversals, data, lambda f, m: None)
    assert prep.test is not None
    loader = ImageLoader(prep.sources, (params.image_width, params.image_height), scale=1.0)
    vectors = np.stack([phog(im) for im in loader.many(prep.test.items)])
    distances = np.stack([chi2_distances(vectors, v) for v in vectors]).astype(np.float32)
    distances = (distances + distances.T) / 2
    np.fill_diagonal(distances, 0)
    (state / "phog").mkdir()
    write_distances(state / "phog" / "distances_000000.npz", slot_labels(prep.test), distances)
    phog_scores = score(state / "phog" / "distances_000000.npz", prep.test, distances)
    untrained = _test_of_untrained(params, prep, state)
    rows = {"untrained": untrained, "trained": summary["test"], "PHOG": phog_scores}
    print(f"\nmachine: {machine()}; {summary['epochs']} epochs, {summary['steps']} batches, {elapsed:.0f} s; "
          f"test split: {prep.test and len(prep.test)} images of {len(set(prep.test.labels.tolist()))} classes")
    keys = ("recall@1", "recall@1_cross", "recall@3", "precision@3", "roc_auc", "average_precision", "nmi")
    print("| model | " + " | ".join(keys) + " |")
    for name, m in rows.items():
        print(f"| {name} | " + " | ".join(f"{m[k]:.3f}" if m.get(k) is not None else "-" for k in keys) + " |")
    print("\nvalidation curve (epoch, step, loss, recall@1, recall@1_cross, roc_auc):")
    for c in curve:
        v = c.get("val") or {}
        print(f"  {c['epoch']:3d} {c['step']:5d} {c['loss'] if c['loss'] is not None else float('nan'):9.3f} "
              f"{v.get('recall@1', float('nan')):.3f} {v.get('recall@1_cross') or float('nan'):.3f} "
              f"{v.get('roc_auc', float('nan')):.3f}")
    print(f"\nfiles: {work}")


def _test_of_untrained(params: Any, prep: Any, state: Path) -> dict[str, Any]:
    """The test-split scores of the model at its initial (seeded) weights."""
    from odoviz_server.training.evaluation import evaluate
    from odoviz_server.training.model import DescriptorNet
    from odoviz_server.training.torch_support import pick_device, seed_everything

    seed_everything(params.seed)
    model = DescriptorNet(params.model_params()).to(pick_device(params.device))
    from odoviz_server.training.data import ImageLoader

    loader = ImageLoader(prep.sources, (params.image_width, params.image_height))
    return evaluate(model, loader, prep.test, pick_device(params.device), state / "untrained", 0, params.seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", nargs="?", default="speed", choices=("speed", "quality"))
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--workers", type=int, default=2, help="decode threads for embed")
    parser.add_argument("--resnet50", action="store_true", help="also time the thesis's ResNet-50")
    parser.add_argument("--data", default=None, help="demo data root (quality)")
    parser.add_argument("--minutes", type=float, default=4.0, help="training time budget (quality)")
    parser.add_argument("--epochs", type=int, default=40, help="most epochs (quality)")
    parser.add_argument("--test-fraction", type=float, default=1 / 3, help="share of classes for test (quality)")
    parser.add_argument("--val-fraction", type=float, default=0.33, help="share of the rest for validation")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: half the CPUs)")
    args = parser.parse_args()
    if args.what == "quality":
        if args.data is None:
            parser.error("quality needs --data DEMO_ROOT")
        bench_quality(args)
    else:
        bench_speed(args)


if __name__ == "__main__":
    main()
