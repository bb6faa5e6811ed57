"""Images for the scene descriptor: a traversal's (optionally sampled) pose images, decoded in
parallel threads and squashed to S×S, and a seeded train/validation split.

No torch here: images are (N, S, S, 3) RGB uint8 numpy arrays (22 MB for 1,800 images at 64×64),
turned into tensors batch by batch (``vae.to_input``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.errors import ConfError
from odoviz_server.model.pose_images import default_camera, load_image, pose_image_ref
from odoviz_server.model.thresholds import threshold_to_json
from odoviz_server.paths import relative_to_root
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS

Progress = Callable[[float, str], None]


def _quiet(fraction: float, message: str) -> None:
    """A progress callback that ignores what it is told."""


@dataclass(frozen=True)
class TraversalImages:
    """The images one traversal contributes.

    Attributes:
        trajectory: the trajectory file, relative to the data root.
        parser: the parser that read it.
        camera: whose images (None: the trajectory has none).
        paths: absolute image paths, in pose order (poses whose file is missing are left out).
        poses: how many poses were asked for (all, or the sampled ones).
        missing: how many of those had no image file.
        every_m, every_deg: the sampling thresholds (None: not sampled; every_deg None also for ∞).
    """

    trajectory: str
    parser: str
    camera: str | None
    paths: list[Path] = field(default_factory=list)
    poses: int = 0
    missing: int = 0
    every_m: float | None = None
    every_deg: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {"trajectory": self.trajectory, "parser": self.parser, "camera": self.camera,
                "images": len(self.paths), "poses": self.poses, "missing": self.missing,
                "every_m": self.every_m, "every_deg": self.every_deg}


def traversal_images(loaded: Any, data_root: Path, *, camera: str | None = None, sample: bool = True,
                     every_m: float | None = None, every_deg: float | None = None) -> TraversalImages:
    """The pose images of a loaded trajectory (``TrajectoryStore.open``'s answer).

    Args:
        camera: None for the trajectory's default camera.
        sample: adaptive sampling (Algorithm 1) first, with the parser's default thresholds where
            ``every_m`` / ``every_deg`` are None; False keeps every pose.
    Raises:
        ConfError: an unknown camera. PathError: an image outside the data root.
    """
    traversal = Traversal.of(loaded)
    if sample:
        kept = curation.sample(traversal, every_m, every_deg)
        indices = [int(i) for i in kept.indices]
        tau_d: float | None = kept.every_m
        tau_theta = threshold_to_json(kept.every_deg)
    else:
        indices, tau_d, tau_theta = list(range(len(loaded.trajectory))), None, None
    refs = [pose_image_ref(loaded, i, camera, data_root) for i in indices]
    paths = [r.path for r in refs if r.path is not None and r.exists]
    return TraversalImages(trajectory=relative_to_root(data_root, Path(loaded.path)), parser=loaded.parser.name,
                           camera=refs[0].camera if refs else camera, paths=paths, poses=len(indices),
                           missing=len(indices) - len(paths), every_m=tau_d, every_deg=tau_theta)


def bayer_of(loaded: Any, camera: str | None) -> str | None:
    """The Bayer pattern of ``camera``'s raw images (None for colour or grey ones)."""
    cam = camera if camera is not None else default_camera(loaded)
    return getattr(loaded.parser, "bayer_patterns", {}).get(cam) if cam else None


def load_square(path: Path, size: int, bayer: str | None = None,
                max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """The image at ``path`` as (size, size, 3) RGB uint8, squashed (aspect not kept, area interpolation);
    LimitError when it has more than ``max_pixels`` pixels (read from its header, nothing decoded)."""
    rgb = load_image(path, bayer, max_pixels)
    interpolation = cv2.INTER_AREA if min(rgb.shape[:2]) >= size else cv2.INTER_LINEAR
    return cv2.resize(rgb, (size, size), interpolation=interpolation)


def load_images(paths: Sequence[Path], size: int, bayers: Sequence[str | None] | None = None, *,
                workers: int = 4, progress: Progress = _quiet,
                cancelled: Callable[[], bool] = lambda: False,
                max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """(N, size, size, 3) RGB uint8 of ``paths``, decoded by ``workers`` threads (OpenCV releases the GIL).

    Args:
        bayers: each image's Bayer pattern (None: none are raw).
        max_pixels: the most pixels one image may have (``Settings.max_image_pixels``).
    Raises:
        ConfError: no paths. NotFoundError / ParseError / LimitError: from :func:`load_image`.
        InterruptedError: ``cancelled()`` turned true (checked every 64 images).
    """
    if not paths:
        raise ConfError("no images to load")
    out = np.empty((len(paths), size, size, 3), np.uint8)
    patterns = list(bayers) if bayers is not None else [None] * len(paths)

    def one(i: int) -> None:
        out[i] = load_square(Path(paths[i]), size, patterns[i], max_pixels)

    with ThreadPoolExecutor(max(1, workers)) as pool:
        for start in range(0, len(paths), 64):
            if cancelled():
                raise InterruptedError("cancelled while loading images")
            list(pool.map(one, range(start, min(start + 64, len(paths)))))
            progress(min(start + 64, len(paths)) / len(paths), f"decoded {min(start + 64, len(paths))} images")
    return out


def split_indices(n: int, validation_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) index arrays: a random ``validation_fraction`` of ``range(n)`` (at least one
    image when the fraction is > 0 and n > 1), drawn from ``seed``; both sorted.

    Raises:
        ConfError: fraction outside [0, 1), or too few images to leave one for training.
    """
    if not 0.0 <= validation_fraction < 1.0:
        raise ConfError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    n_val = 0 if validation_fraction == 0 or n < 2 else max(1, round(n * validation_fraction))
    if n - n_val < 2:
        raise ConfError(f"{n} images leave {n - n_val} for training; at least 2 are needed")
    order = np.random.default_rng(seed).permutation(n)
    return np.sort(order[n_val:]), np.sort(order[:n_val])
