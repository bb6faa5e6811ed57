"""A tiny synthetic route for the training tests and benchmarks: several traversals of one straight
road in the KITTI Odometry layout, whose images depend on the place (so a descriptor can learn
places) and on the traversal (a lighting "condition" and noise, so it has to generalise).

    <root>/kitti/poses/NN.txt                 one 3×4 pose per line, camera 0 moving along +z
    <root>/kitti/sequences/NN/times.txt        seconds
    <root>/kitti/sequences/NN/image_0/NNNNNN.png

A place's look: vertical bands whose colours come from a fixed random palette indexed by metre
along the route, so the image slides smoothly as the camera moves and repeats nowhere.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

#: Brightness factor of traversal k (cycled): day, dusk, overcast.
CONDITIONS = (1.0, 0.55, 0.8)


def write_route(root: Path, *, traversals: int = 3, length_m: float = 60.0, step_m: float = 0.5,
                size: tuple[int, int] = (32, 32), seed: int = 0) -> list[str]:
    """Write the route under ``root``; return the data-root paths of the pose files (``kitti/poses/NN.txt``).

    Args:
        traversals: how many traversals (sequences 00, 01, ...).
        length_m: route length, metres; step_m: distance between poses (each traversal is jittered).
        size: image (W, H) pixels.
        seed: every pixel and pose comes from it.
    """
    rng = np.random.default_rng(seed)
    palette = rng.integers(0, 256, size=(int(length_m) + 64, 3), dtype=np.int64)
    out = []
    for k in range(traversals):
        z = np.arange(0.0, length_m, step_m) + rng.uniform(0, step_m, 1)
        x = 0.3 * (k - 1) + rng.normal(0, 0.05, len(z))
        seq = f"{k:02d}"
        base = Path(root) / "kitti"
        images = base / "sequences" / seq / "image_0"
        images.mkdir(parents=True, exist_ok=True)
        (base / "poses").mkdir(parents=True, exist_ok=True)
        rows = [f"1 0 0 {xi:.6f} 0 1 0 0 0 0 1 {zi:.6f}" for xi, zi in zip(x, z, strict=True)]
        (base / "poses" / f"{seq}.txt").write_text("\n".join(rows) + "\n", encoding="utf-8")
        (base / "sequences" / seq / "times.txt").write_text(
            "".join(f"{0.1 * i:.6f}\n" for i in range(len(z))), encoding="utf-8")
        for i, zi in enumerate(z):
            image = place_image(palette, float(zi), size, CONDITIONS[k % len(CONDITIONS)], rng)
            cv2.imwrite(str(images / f"{i:06d}.png"), image[:, :, ::-1])
        out.append(f"kitti/poses/{seq}.txt")
    return out


def place_image(palette: np.ndarray, z_m: float, size: tuple[int, int], brightness: float,
                rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 RGB view at ``z_m``: 8 bands per metre of colours ``palette[metre]``, slid by the
    sub-metre offset, times ``brightness``, plus Gaussian noise."""
    w, h = size
    columns = z_m + np.arange(w) / w * 4.0  # the view spans 4 m of the route
    colours = palette[columns.astype(np.int64)].astype(np.float64)
    rows = np.linspace(0.6, 1.0, h)[:, None, None]  # a vertical gradient, like sky to road
    image = rows * colours[None, :, :] * brightness + rng.normal(0, 8.0, size=(h, w, 3))
    return np.clip(image, 0, 255).astype(np.uint8)
