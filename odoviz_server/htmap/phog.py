"""PHOG: the pyramid histogram of oriented gradients as HTMap's reference computes it
(docs/htmap_reference.md §3.1).

Per pixel on an edge (Canny of the 3×3-blurred grey image, thresholds 0.66 and 1.33 × the mean grey
value), the L1 gradient magnitude |gx| + |gy| of the *unblurred* grey image (3×3 Sobel, float32,
OpenCV's default reflect-101 border) is added to the histogram bin of its signed orientation
(``cv2.phase`` in degrees, [0, 360), ``nbins`` equal bins). Histograms are taken over a pyramid of
cells (level ℓ: 2^ℓ × 2^ℓ cells of H // 2^ℓ × W // 2^ℓ pixels, rows first, row-major; leftover rows
and columns are skipped), concatenated level by level, and divided by their global sum (no per-level
weights). With the reference's 60 bins and 3 levels the descriptor has 60 · (1 + 4 + 16) = 1260 values.

The reference accumulates in float32 and stores float64; here the histograms are summed in float64, so
values differ from the C++ golden vector by ~1e-9 (relative ~1e-7), well inside 1e-8.
"""

from __future__ import annotations

import cv2
import numpy as np

from odoviz_server.errors import ConfError, ParseError

#: The reference's parameters (HTMap ``PHOGDescriptor::describe``).
NBINS = 60
LEVELS = 3


def phog_dim(nbins: int = NBINS, levels: int = LEVELS) -> int:
    """Length of the descriptor: ``nbins`` · Σ_{ℓ<levels} 4^ℓ (1260 for 60 bins, 3 levels)."""
    return nbins * sum(4 ** level for level in range(levels))


def phog(image: np.ndarray, nbins: int = NBINS, levels: int = LEVELS) -> np.ndarray:
    """The PHOG descriptor of one image.

    Args:
        image: (H, W, 3) BGR uint8 as ``cv2.imread`` gives it, or (H, W) grey uint8.
        nbins: orientation bins over the full 360° (signed gradients).
        levels: pyramid levels (level 0 = the whole image).

    Returns:
        (phog_dim(nbins, levels),) float64, non-negative, summing to 1; all zeros when the image has
        no edge pixel with a non-zero gradient (the reference would divide by zero there).

    Raises:
        ConfError: ``nbins`` < 1 or ``levels`` < 1.
        ParseError: not a uint8 grey or 3-channel image, or smaller than 2^(levels−1) pixels a side.
    """
    if nbins < 1 or levels < 1:
        raise ConfError(f"PHOG needs nbins >= 1 and levels >= 1, got nbins={nbins}, levels={levels}")
    gray = _gray(image, levels)
    rows, cols, mag, bins = _edge_gradients(gray, nbins)
    hist = _pyramid_histograms(rows, cols, mag, bins, gray.shape, nbins, levels)
    total = hist.sum()
    return hist / total if total > 0 else hist


def _gray(image: np.ndarray, levels: int) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or not (
            image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        shape = getattr(image, "shape", None)
        dtype = getattr(image, "dtype", type(image).__name__)
        raise ParseError("<image>", f"PHOG needs an (H, W) or (H, W, 3) uint8 image, got {dtype} {shape}")
    side = 2 ** (levels - 1)
    if min(image.shape[:2]) < max(side, 3):
        raise ParseError("<image>", f"image {image.shape[:2]} too small for {levels} PHOG levels")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def _edge_gradients(gray: np.ndarray, nbins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Edge pixels of ``gray`` with their L1 gradient magnitude and orientation bin.

    Returns rows, cols (E,) intp; mag (E,) float32; bins (E,) intp in [0, nbins).
    """
    mean = float(np.mean(gray, dtype=np.float64))
    edges = cv2.Canny(cv2.blur(gray, (3, 3)), 0.66 * mean, 1.33 * mean, apertureSize=3, L2gradient=False)
    rows, cols = np.nonzero(edges)
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)[rows, cols]
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)[rows, cols]
    mag = np.abs(gx) + np.abs(gy)
    # cv2.phase, not np.arctan2: the two differ by up to 0.01°, enough to move pixels across bins (§3.1).
    angle = cv2.phase(gx, gy, angleInDegrees=True).ravel()
    bins = np.minimum((angle / np.float32(360.0 / nbins)).astype(np.intp), nbins - 1)
    return rows, cols, mag, bins


def _pyramid_histograms(rows: np.ndarray, cols: np.ndarray, mag: np.ndarray, bins: np.ndarray,
                        shape: tuple[int, ...], nbins: int, levels: int) -> np.ndarray:
    """Concatenated (Σ 4^ℓ · nbins,) float64 magnitude histograms of every pyramid cell."""
    height, width = shape[:2]
    weights = mag.astype(np.float64)
    parts = []
    for level in range(levels):
        n = 2 ** level
        ch, cw = height // n, width // n
        r, c = rows // ch, cols // cw
        keep = (r < n) & (c < n)  # leftover rows/columns past n whole cells are skipped
        idx = ((r * n + c) * nbins + bins)[keep]
        parts.append(np.bincount(idx, weights[keep], minlength=n * n * nbins))
    return np.concatenate(parts)
