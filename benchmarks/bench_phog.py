"""PHOG and image description benchmark (HTMap mapper, step 1).

Timed (median, min, max of ``--runs`` calls after one warm-up), single-threaded: OpenCV set to one
thread and numpy's BLAS/OpenMP pools limited to one before numpy is imported:
  * PHOG (60 bins, 3 levels) of a 1280×480 BGR image, the real City Centre sample of ../shared/data/phog
    (target <= 30 ms);
  * FAST + retain_best(1000) and ORB descriptors of the same image;
  * describing ``--images`` 1280×480 images written as PNG (PHOG + FAST + ORB, read with cv2.imread)
    with ``describe_images`` at 1 and 2 worker processes: wall time per image, including process start-up.

Run: ``python benchmarks/bench_phog.py [--runs 15] [--images 48] [--data DIR]``.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # before numpy is imported
    os.environ[_var] = "1"

import argparse  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_parse import DEFAULT_DATA, report  # noqa: E402
from timing import machine, repeat, times_ms  # noqa: E402

from odoviz_server.htmap.describe import DescribeConf, describe_images  # noqa: E402
from odoviz_server.htmap.global_descriptors import PHOGDescriptor  # noqa: E402
from odoviz_server.htmap.local_features import LocalFeatureConf, local_features  # noqa: E402
from odoviz_server.htmap.phog import phog  # noqa: E402


def sample_image(data: Path) -> np.ndarray:
    """The real 1280×480 City Centre frame, or a synthetic one of the same size when data is absent."""
    image = cv2.imread(str(data / "phog" / "image_sample.jpg"))
    if image is not None:
        return image
    rng = np.random.default_rng(0)
    small = rng.integers(0, 256, (60, 160, 3), dtype=np.uint8)
    return cv2.GaussianBlur(cv2.resize(small, (1280, 480), interpolation=cv2.INTER_NEAREST), (5, 5), 0)


def bench_single(image: np.ndarray, runs: int) -> None:
    report(f"PHOG 60 bins x 3 levels, {image.shape[1]}x{image.shape[0]}", times_ms(lambda: phog(image), runs), 30)
    lf = local_features(image)
    times = [local_features(image) for _ in range(runs)]
    det = [t.t_detect_s * 1e3 for t in times]
    orb = [t.t_describe_s * 1e3 for t in times]
    print(f"FAST(10) + retain_best(1000): median {statistics.median(det):.1f} ms; ORB at {len(lf.kp_xy)} "
          f"keypoints: median {statistics.median(orb):.1f} ms")


def bench_describe(image: np.ndarray, n: int, runs: int) -> None:
    conf = DescribeConf(PHOGDescriptor(), LocalFeatureConf())
    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i in range(n):  # shifted copies: every file decodes and describes like a real frame
            p = Path(tmp) / f"{i:06d}.png"
            cv2.imwrite(str(p), np.roll(image, 7 * i, axis=1))
            paths.append(p)
        for workers in (1, 2):
            timed = repeat(lambda w=workers: describe_images(paths, conf, workers=w, chunk_size=4),
                           max(1, runs // 5))
            walls, recs = [ms / n for ms in timed.ms], timed.result
            stage = np.median(np.array([r.times_s for r in recs]), axis=0) * 1e3
            print(f"describe {n} PNG images, workers={workers}: median {statistics.median(walls):.1f} ms/image "
                  f"wall over {len(walls)} runs (in-worker medians: global {stage[0]:.1f}, detect {stage[1]:.1f}, "
                  f"local {stage[2]:.1f} ms)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=15)
    ap.add_argument("--images", type=int, default=48)
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(machine(), f"opencv {cv2.__version__}, cv2 threads {cv2.getNumThreads()}")
    image = sample_image(args.data)
    bench_single(image, args.runs)
    bench_describe(image, args.images, args.runs)


if __name__ == "__main__":
    main()
