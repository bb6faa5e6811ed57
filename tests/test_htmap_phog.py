"""PHOG (odoviz_server.htmap.phog): the golden vector, the cell layout, orientation bins, guards."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.phog import phog, phog_dim


def _loop_phog(bgr: np.ndarray, nbins: int, levels: int) -> np.ndarray:
    """A literal, cell-by-cell PHOG (docs/htmap_reference.md §3.1) to check the vectorised one's layout."""
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    mean = gray.mean()
    edges = cv2.Canny(cv2.blur(gray, (3, 3)), 0.66 * mean, 1.33 * mean) > 0
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.abs(gx) + np.abs(gy)
    bins = np.minimum((cv2.phase(gx, gy, angleInDegrees=True) / np.float32(360 / nbins)).astype(int), nbins - 1)
    h, w = gray.shape
    out = []
    for level in range(levels):
        n = 2 ** level
        for r in range(n):
            for c in range(n):
                ys = slice(r * (h // n), (r + 1) * (h // n))
                xs = slice(c * (w // n), (c + 1) * (w // n))
                hist = np.zeros(nbins)
                for b, m, e in zip(bins[ys, xs].ravel(), mag[ys, xs].ravel(), edges[ys, xs].ravel(), strict=True):
                    if e:
                        hist[b] += m
                out.append(hist)
    v = np.concatenate(out)
    return v / v.sum()


def _blocks(h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 6 + 1, w // 6 + 1, 3), dtype=np.uint8)
    return np.ascontiguousarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_NEAREST))


def test_golden_vector(shared_data: Path) -> None:
    image = cv2.imread(str(shared_data / "phog" / "image_sample.jpg"))  # BGR, as HTMap reads it
    assert image is not None
    golden = np.loadtxt(shared_data / "phog" / "desc_cpp.txt")
    d = phog(image)
    assert d.shape == (1260,) and d.dtype == np.float64
    np.testing.assert_allclose(d, golden, rtol=0, atol=1e-8)
    # desc_ref (the original HTMap code) differs from the C++ reference by about 6e-6
    np.testing.assert_allclose(d, np.loadtxt(shared_data / "phog" / "desc_ref.txt"), rtol=0, atol=1e-5)
    assert d.sum() == pytest.approx(1.0)


@pytest.mark.parametrize(("h", "w", "nbins", "levels"), [(37, 53, 60, 3), (40, 64, 8, 2), (30, 30, 12, 1)])
def test_matches_cell_by_cell_reference(h: int, w: int, nbins: int, levels: int) -> None:
    """Odd sizes leave rows and columns over at levels 1-2: they are skipped there."""
    image = _blocks(h, w, seed=h + w)
    np.testing.assert_allclose(phog(image, nbins, levels), _loop_phog(image, nbins, levels), rtol=0, atol=1e-12)
    assert phog(image, nbins, levels).shape == (phog_dim(nbins, levels),)


def test_signed_orientation_bins() -> None:
    """Dark -> bright to the right is 0°, bright -> dark is 180° (bin 30 of 60), downward brightening 90°."""
    ramp = np.zeros((64, 64), np.uint8)
    ramp[:, 32:] = 200
    for image, expected in ((ramp, 0), (ramp[:, ::-1].copy(), 30), (ramp.T.copy(), 15)):
        d = phog(image)
        assert np.flatnonzero(d[:60]).tolist() == [expected]
        assert set(np.flatnonzero(d) % 60) == {expected}


def test_levels_share_the_mass_without_leftovers() -> None:
    d = phog(_blocks(96, 128, seed=3))
    np.testing.assert_allclose([d[:60].sum(), d[60:300].sum(), d[300:].sum()], [1 / 3] * 3, atol=1e-12)


def test_grey_equals_bgr_and_blank_is_zero() -> None:
    image = _blocks(48, 80, seed=5)
    np.testing.assert_array_equal(phog(image), phog(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)))
    blank = phog(np.full((32, 32, 3), 90, np.uint8))
    assert blank.shape == (1260,) and not blank.any()


def test_bad_inputs() -> None:
    with pytest.raises(ParseError):
        phog(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(ParseError):
        phog(np.zeros((32, 32, 4), np.uint8))
    with pytest.raises(ParseError):
        phog(np.zeros((2, 32), np.uint8))
    with pytest.raises(ConfError):
        phog(np.zeros((32, 32), np.uint8), nbins=0)
