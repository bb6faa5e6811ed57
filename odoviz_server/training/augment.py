"""Training-image augmentation (thesis §2.2 as docs/training.md describes it), OpenCV only.

With probability ``p`` an image is augmented, anew for every draw (so per image and per epoch):

1. **rotation** by θ ~ U[−r, r] about the centre, then the crop to the largest axis-aligned
   rectangle of the image's own aspect ratio that lies inside the rotated image, so no border is
   filled (``inscribed_scale``);
2. **zoom** in by z ~ U[0, zoom]: the crop window shrinks to 1/(1 + z) of that rectangle;
3. **translation**: the window is shifted by up to ``translate`` of the image size in x and y,
   within the rotated image's valid area (its position is drawn uniformly in the room left).

The window is then resized to the network's input size. Without augmentation the whole image is
resized. All functions take and return (H, W, 3) uint8 RGB arrays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Augment:
    """Augmentation settings: probability, rotation range r (degrees), translation and zoom fractions."""

    p: float = 0.5
    rotation_deg: float = 5.0
    translate: float = 0.1
    zoom: float = 0.15


def inscribed_scale(width: float, height: float, angle_rad: float) -> float:
    """Largest s such that an axis-aligned (s·W × s·H) rectangle centred in a W × H image rotated by
    ``angle_rad`` lies inside it.

    The rectangle's corners, rotated back by −θ, must satisfy |x| ≤ W/2 and |y| ≤ H/2:
    ``s·(W·cos + H·sin) ≤ W`` and ``s·(W·sin + H·cos) ≤ H`` with cos, sin of |θ|.
    """
    c, s = abs(math.cos(angle_rad)), abs(math.sin(angle_rad))
    return min(width / (width * c + height * s), height / (width * s + height * c))


def resize(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """``image`` resized to ``size`` = (W, H) (area filter when shrinking, linear when enlarging)."""
    w, h = size
    if image.shape[1] == w and image.shape[0] == h:
        return image
    shrink = w < image.shape[1] or h < image.shape[0]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def augment(image: np.ndarray, size: tuple[int, int], settings: Augment, rng: np.random.Generator) -> np.ndarray:
    """With probability ``settings.p`` a random rotation + zoom + translation crop of ``image``, resized
    to ``size`` = (W, H); otherwise ``image`` resized. Draws from ``rng`` in a fixed order (three or
    five numbers), so a seeded run is repeatable."""
    if rng.random() >= settings.p:
        return resize(image, size)
    h, w = image.shape[:2]
    theta = math.radians(rng.uniform(-settings.rotation_deg, settings.rotation_deg))
    zoom = rng.uniform(0.0, settings.zoom)
    shift_x, shift_y = rng.uniform(-1.0, 1.0, size=2)
    # Two pixels inside the exact bound, so bilinear sampling at the window's corners never reaches
    # past the image's edge pixels.
    scale = inscribed_scale(w, h, theta) * (1 - 4 / min(w, h))
    win_w, win_h = scale * w / (1 + zoom), scale * h / (1 + zoom)
    # Room to move: the window stays inside the inscribed rectangle (of size scale·W × scale·H).
    room_x = min(settings.translate * w, (scale * w - win_w) / 2)
    room_y = min(settings.translate * h, (scale * h - win_h) / 2)
    cx, cy = w / 2 + shift_x * room_x, h / 2 + shift_y * room_y
    # One affine warp: rotate about the image centre, then map the window onto the output.
    out_w, out_h = size
    rot = cv2.getRotationMatrix2D((w / 2, h / 2), math.degrees(theta), 1.0)
    to_out = np.array([[out_w / win_w, 0, out_w / 2 - cx * out_w / win_w],
                       [0, out_h / win_h, out_h / 2 - cy * out_h / win_h]])
    matrix = to_out @ np.vstack([rot, [0, 0, 1]])
    return cv2.warpAffine(image, matrix, (out_w, out_h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REFLECT101)
