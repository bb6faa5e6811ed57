"""Scene-descriptor (DIP-VAE) benchmark (docs/scene_descriptors.md, "Performance").

Timed (median, min, max of ``--runs`` calls after one warm-up) with the default 64×64 network
(width 32: channels 32 … 1024, 128-d latent, 13 M parameters):
  * encoder inference of the deployed descriptor (``VAEEncoder``: Conv+BN folded, μ only) at batch
    ``--batch`` (256; target <= 1 ms per image on the CPU) and at batch 1, with the unfused
    training network's ``encode`` at the same batch for comparison;
  * one epoch of ``train_vae``'s loop (DIP-I, batch 64, Adam at 0.005) on ``--images`` (1,800)
    64×64 images, plus validation on another 10 %, the checkpoint and the best weights, i.e. what a
    job's epoch costs once its images are in memory (target <= 60 s on the CPU);
  * decoding and squashing ``--images`` 640×480 JPEG files to 64×64 with ``load_images`` (4 threads),
    the part of a job before its first epoch.

Run: ``python benchmarks/bench_vae.py [--runs 5] [--device cpu|cuda] [--threads N] [--skip-epoch]``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine, repeat  # noqa: E402

from odoviz_server.training.torch_support import describe_device, pick_device, require_torch  # noqa: E402

torch = require_torch("benchmarks/bench_vae.py")

from odoviz_server.training.dip import LossConfig  # noqa: E402
from odoviz_server.training.scene_data import load_images  # noqa: E402
from odoviz_server.training.vae import ConvVAE, VAEConfig, VAEEncoder  # noqa: E402
from odoviz_server.training.vae_training import TrainConfig, train_vae  # noqa: E402


def synthetic_images(n: int, size: int = 64, seed: int = 0) -> np.ndarray:
    """(n, size, size, 3) uint8 smooth random scenes (a low-resolution noise field, upsampled)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    return np.stack([cv2.resize(s, (size, size), interpolation=cv2.INTER_CUBIC) for s in small])


def timed(fn, runs: int, warmup: int, device):
    """(wall times, CPU seconds of this process per timed call): on a machine shared with other work
    the CPU time of a one-thread run is what the call costs an idle core."""
    for _ in range(warmup):
        fn()
        syncer(device)()
    cpu = time.process_time()
    t = repeat(fn, runs, sync=syncer(device))
    return t, (time.process_time() - cpu) / t.runs


def syncer(device):
    """What makes a timed call wait for the device's queued work (nothing on the CPU)."""
    return torch.cuda.synchronize if device.type == "cuda" else (lambda: None)


def bench_inference(device, batch: int, runs: int) -> None:
    vae = ConvVAE(VAEConfig()).to(device).eval()
    encoder = VAEEncoder(vae).to(device)
    x = torch.rand(batch, 3, 64, 64, device=device)
    one = x[:1].clone()
    with torch.inference_mode():
        for label, fn, n in (("fused encoder (VAEEncoder)", lambda: encoder(x), batch),
                             ("fused encoder (VAEEncoder)", lambda: encoder(one), 1),
                             ("unfused encode (ConvVAE.encode)", lambda: vae.encode(x), batch)):
            t, cpu_s = timed(fn, runs, 2, device)
            line = (f"{label}, batch {n}: median {t.median_ms * 1e3 / n:.1f} µs per image "
                    f"(min {t.min_ms * 1e3 / n:.1f}, max {t.max_ms * 1e3 / n:.1f}, {t.runs} runs; "
                    f"CPU {cpu_s * 1e6 / n:.1f} µs per image)")
            if n == batch and label.startswith("fused"):
                line += f"; target <= 1000 µs: {'within' if t.median_ms / n <= 1.0 else 'OVER'}"
            print(line)


def bench_epoch(device, images: int, runs: int) -> None:
    n_val = images // 10
    data = synthetic_images(images + n_val)
    split = (np.arange(images), np.arange(images, images + n_val))
    config = TrainConfig(epochs=1, patience=100, batch_size=64, lr=0.005)
    with tempfile.TemporaryDirectory() as tmp:
        def one_epoch() -> dict:
            run = Path(tempfile.mkdtemp(dir=tmp))
            (run / "work").mkdir()
            return train_vae(data, split, VAEConfig(), LossConfig("dip_i", 10.0, 100.0), config, device=device,
                             workdir=run / "work", checkpoint=run / "checkpoint" / "last.pt")

        t, cpu_s = timed(one_epoch, runs, 0, device)
    loop_s = t.result["last"]["seconds"]
    print(f"one train_vae epoch, {images} training + {n_val} validation 64x64 images, batch 64, DIP-I: "
          f"median {t.median_s:.1f} s (min {t.min_ms / 1e3:.1f}, max {t.max_ms / 1e3:.1f}, {t.runs} runs; "
          f"target <= 60 s: {'within' if t.median_s <= 60 else 'OVER'}), of which the last run's "
          f"train + validation + checkpoint {loop_s:.1f} s; {images / t.median_s:.0f} training images/s; "
          f"CPU {cpu_s:.1f} s per epoch")


def bench_decode(images: int, runs: int) -> None:
    rng = np.random.default_rng(1)
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        base = synthetic_images(16, 480)
        for i in range(images):
            path = Path(tmp) / f"{i:05d}.jpg"
            frame = cv2.resize(base[i % 16], (640, 480))
            cv2.imwrite(str(path), np.roll(frame, int(rng.integers(0, 640)), axis=1))
            paths.append(path)
        t = repeat(lambda: load_images(paths, 64, workers=4), runs, warmup=1)
    print(f"decode + squash {images} 640x480 JPEGs to 64x64, 4 threads: median {t.median_s:.2f} s "
          f"({t.median_ms * 1e3 / images:.0f} µs per image, {t.runs} runs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--epoch-runs", type=int, default=3, help="runs of the (long) epoch benchmark")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--images", type=int, default=1800)
    ap.add_argument("--device", default="cpu", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    ap.add_argument("--skip-epoch", action="store_true")
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    device = pick_device(args.device)
    print(machine(), f"torch {torch.__version__}, device {describe_device(device)}, "
          f"load average {os.getloadavg()[0]:.1f} at the start")
    bench_inference(device, args.batch, args.runs)
    if not args.skip_epoch:
        bench_epoch(device, args.images, args.epoch_runs)
    bench_decode(args.images, max(1, args.runs // 2))


if __name__ == "__main__":
    main()
