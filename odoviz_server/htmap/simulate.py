"""Descriptors simulated from a trajectory, for the checks that have no real image sequence here:
a smooth function of position and heading (random Fourier features) plus noise, so that images of
one place look alike and revisits are found, as a learned descriptor would make them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

#: A turn of the heading moves the input by this many "metres" per radian (a point on a circle).
HEADING_RADIUS_M = 10.0


def fourier_features(x: np.ndarray, scales: Sequence[float], dim: int = 128, seed: int = 0,
                     noise: float = 0.15) -> np.ndarray:
    """(N, dim) random Fourier features of (N, F) inputs, each input dimension at its length scale
    ``scales`` (F,), plus Gaussian noise of norm ≈ ``noise``; deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    freq = rng.normal(size=(x.shape[1], dim)) / np.asarray(scales, np.float64)[:, None]
    phase = rng.uniform(0, 2 * np.pi, dim)
    g = np.cos(x @ freq + phase) * np.sqrt(2.0 / dim)
    return g + noise / np.sqrt(dim) * rng.normal(size=g.shape)


def kitti_descriptors(poses_file: Path, dim: int = 128, seed: int = 3, noise: float = 0.15,
                      scale_m: float = 12.0) -> np.ndarray:
    """(N, dim) descriptors of a KITTI poses file (N lines of a row-major 3×4 camera-to-world pose):
    features of (x, z) — the ground plane of KITTI's camera frame — and the heading as a point on a
    circle of :data:`HEADING_RADIUS_M`, all at length scale ``scale_m``."""
    poses = np.loadtxt(poses_file).reshape(-1, 3, 4)
    heading = np.arctan2(poses[:, 0, 2], poses[:, 2, 2])
    x = np.column_stack([poses[:, [0, 2], 3], HEADING_RADIUS_M * np.cos(heading),
                         HEADING_RADIUS_M * np.sin(heading)])
    return fourier_features(x, (scale_m,) * 4, dim, seed, noise)
