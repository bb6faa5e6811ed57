"""Global descriptors (odoviz_server.htmap.global_descriptors): distances, PHOG, precomputed look-ups, registry."""

from __future__ import annotations

import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap.global_descriptors import (
    GLOBAL_DESCRIPTORS,
    PHOGDescriptor,
    PrecomputedDescriptor,
    chi2_distances,
    l2_distances,
    make_global_descriptor,
)
from odoviz_server.htmap.phog import phog


def test_chi2_skips_empty_bins_or_gives_nan() -> None:
    a = np.array([0.5, 0.5, 0.0, 0.0])
    b = np.array([0.25, 0.5, 0.25, 0.0])  # the last bin is 0 in both: 0/0
    expected = 0.25 ** 2 / 0.75 + 0 + 0.25 ** 2 / 0.25
    assert chi2_distances(a[None], b)[0] == pytest.approx(expected)
    assert np.isnan(chi2_distances(a[None], b, nan_compat=True)[0])
    assert np.isnan(PHOGDescriptor(nan_compat=True).distance(a, b))
    assert PHOGDescriptor().distance(a, b) == pytest.approx(expected)


def test_distances_vectorise_distance() -> None:
    rng = np.random.default_rng(1)
    A = rng.random((7, 20))
    A /= A.sum(axis=1, keepdims=True)
    b = A[3]
    desc = PHOGDescriptor()
    many = desc.distances(A, b)
    assert many.shape == (7,) and many[3] == 0
    assert [desc.distance(a, b) for a in A] == many.tolist()
    assert (many >= 0).all() and (many <= 2).all()  # chi-square without the 1/2 factor: range [0, 2]
    np.testing.assert_allclose(l2_distances(A, b), np.linalg.norm(A - b, axis=1), rtol=1e-14)
    with pytest.raises(ConfError):
        desc.distances(A, b[:5])


def test_phog_descriptor(shared_data: Path) -> None:
    image = cv2.imread(str(shared_data / "phog" / "image_sample.jpg"))
    assert image is not None
    desc = make_global_descriptor("phog")
    assert (desc.name, desc.dim, desc.metric, desc.needs_pixels) == ("phog", 1260, "chi2", True)
    np.testing.assert_array_equal(desc.describe(image, "x.jpg", 0), phog(image))
    assert make_global_descriptor("phog", {"nbins": 8, "levels": 2}).dim == 40
    with pytest.raises(ConfError):
        desc.describe(None, "x.jpg")


def _npz(path: Path, **arrays: np.ndarray) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


def test_precomputed_by_path_name_and_stem(tmp_path: Path) -> None:
    vec = np.arange(12, dtype=np.float32).reshape(3, 4)
    f = _npz(tmp_path / "d.npz", descriptors=vec, paths=np.array(["run/cam/0001.png", "run/cam/0002.png",
                                                                 "run/cam/0003.png"]))
    desc = make_global_descriptor("precomputed", {"path": f})
    assert (desc.name, desc.dim, desc.metric, desc.needs_pixels) == ("precomputed", 4, "l2", False)
    got = desc.describe(None, "run/cam/0002.png")
    assert got.dtype == np.float64 and got.tolist() == [4, 5, 6, 7]
    assert desc.describe(None, "/data/root/run/cam/0003.png").tolist() == vec[2].tolist()
    assert desc.describe(None, "0001.png").tolist() == vec[0].tolist()
    assert desc.describe(None, "cam/0001.jpg").tolist() == vec[0].tolist()  # same stem, other extension
    with pytest.raises(NotFoundError, match="0009.png"):
        desc.describe(None, "run/cam/0009.png")
    assert desc.distance(vec[0], vec[1]) == pytest.approx(8.0)  # Euclidean: sqrt(4 * 4**2)


def test_precomputed_ambiguous_names_are_not_guessed(tmp_path: Path) -> None:
    f = _npz(tmp_path / "d.npz", descriptors=np.eye(2), paths=np.array(["left/0001.png", "right/0001.png"]))
    desc = PrecomputedDescriptor(f)
    assert desc.describe(None, "/x/right/0001.png").tolist() == [0, 1]
    with pytest.raises(NotFoundError, match="ambiguous"):
        desc.describe(None, "0001.png")


def test_precomputed_one_array_per_image(tmp_path: Path) -> None:
    """DIPVAE's infer.py layout: {basename-without-extension: latent}."""
    f = _npz(tmp_path / "z.npz", **{"0001": np.ones(3, np.float32), "0002": np.zeros(3, np.float32)})
    desc = PrecomputedDescriptor(f, metric="chi2")
    assert desc.dim == 3 and desc.metric == "chi2"
    assert desc.describe(None, "/imgs/0002.png").tolist() == [0, 0, 0]
    bad = _npz(tmp_path / "bad.npz", **{"0001": np.ones(3), "0002": np.ones(4)})
    with pytest.raises(ParseError, match="0002"):
        PrecomputedDescriptor(bad)


def test_precomputed_npy_by_position(tmp_path: Path) -> None:
    np.save(tmp_path / "d.npy", np.eye(3))
    desc = PrecomputedDescriptor(tmp_path / "d.npy")
    assert desc.describe(None, "a.png", 2).tolist() == [0, 0, 1]
    with pytest.raises(NotFoundError, match="position"):
        desc.describe(None, "a.png", 3)
    with pytest.raises(NotFoundError, match="position"):
        desc.describe(None, "a.png")


def test_precomputed_file_errors(tmp_path: Path) -> None:
    with pytest.raises(NotFoundError):
        PrecomputedDescriptor(tmp_path / "missing.npy")
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(ParseError):
        PrecomputedDescriptor(tmp_path / "junk.npy")
    with pytest.raises(ConfError):
        PrecomputedDescriptor(tmp_path / "junk.npy", metric="cosine")


def test_registry_and_params_round_trip(tmp_path: Path) -> None:
    assert set(GLOBAL_DESCRIPTORS) == {"phog", "precomputed"}
    with pytest.raises(ConfError, match="unknown global descriptor"):
        make_global_descriptor("sift")
    with pytest.raises(ConfError, match="unknown parameter"):
        make_global_descriptor("phog", {"bins": 60})
    with pytest.raises(ConfError):
        make_global_descriptor("precomputed", {})
    with pytest.raises(ConfError):
        make_global_descriptor("phog", {"nbins": "60"})
    np.save(tmp_path / "d.npy", np.eye(3))
    pre = make_global_descriptor("precomputed", {"path": str(tmp_path / "d.npy"), "metric": "chi2"})
    again = make_global_descriptor(pre.name, pre.params())
    assert again.metric == "chi2" and again.describe(None, "", 1).tolist() == [0, 1, 0]
    copy = pickle.loads(pickle.dumps(pre))  # sent to describe workers
    assert copy.describe(None, "", 0).tolist() == [1, 0, 0]
