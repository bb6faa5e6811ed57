"""Local features and geometric verification (odoviz_server.htmap.local_features, .verify)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.local_features import LocalFeatureConf, detect_fast, local_features, retain_best
from odoviz_server.htmap.records import ImageRecord
from odoviz_server.htmap.verify import (
    NO_NEIGHBOUR,
    geometric_inliers,
    knn2_hamming,
    ratio_mask,
    ratio_matches,
    verify_records,
)


@pytest.fixture(scope="module")
def sample(shared_data: Path) -> np.ndarray:
    image = cv2.imread(str(shared_data / "phog" / "image_sample.jpg"))
    assert image is not None
    return image


# -- retain_best ---------------------------------------------------------------------------------------
def test_retain_best_keeps_ties_at_the_cut() -> None:
    resp = np.array([5, 9, 7, 7, 7, 3], np.float32)
    assert retain_best(resp, 3).tolist() == [1, 2, 3, 4]  # the 3rd best is 7: all three 7s stay
    assert retain_best(resp, 1).tolist() == [1]
    assert retain_best(resp, 6).tolist() == list(range(6))
    assert retain_best(resp, None).tolist() == list(range(6))
    assert retain_best(resp, 0).tolist() == []


def test_retain_best_against_sorting() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        resp = rng.integers(10, 30, rng.integers(1, 200)).astype(np.float32)
        n = int(rng.integers(1, 250))
        cut = np.sort(resp)[::-1][min(n, len(resp)) - 1]
        assert retain_best(resp, n).tolist() == np.flatnonzero(resp >= cut).tolist()


# -- local features -----------------------------------------------------------------------------------
def test_local_features_are_aligned(sample: np.ndarray) -> None:
    lf = local_features(sample)
    k = len(lf.kp_xy)
    assert lf.kp_xy.shape == (k, 2) and lf.kp_xy.dtype == np.float32
    assert lf.kp_response.shape == (k,) and lf.desc.shape == (k, 32) and lf.desc.dtype == np.uint8
    assert 500 < k <= 1100
    gray = cv2.cvtColor(sample, cv2.COLOR_BGR2GRAY)
    fast = {kp.pt: kp.response for kp in detect_fast(gray, 10)}
    resp = np.array(list(fast.values()))
    cut = np.sort(resp)[::-1][999]
    assert all(fast[(float(x), float(y))] == r for (x, y), r in zip(lf.kp_xy, lf.kp_response, strict=True))
    assert (lf.kp_response >= cut).all()
    # ORB keeps only keypoints away from the border; each descriptor is the one of its own keypoint
    h, w = gray.shape
    assert (lf.kp_xy.min(axis=0) >= 31).all() and (lf.kp_xy.max(axis=0) < [w - 31, h - 31]).all()
    orb = cv2.ORB.create()
    for i in (0, k // 2, k - 1):
        x, y = lf.kp_xy[i]
        _, one = orb.compute(gray, [cv2.KeyPoint(float(x), float(y), 7.0, -1.0, float(lf.kp_response[i]))])
        np.testing.assert_array_equal(one[0], lf.desc[i])


def test_local_features_conf_and_inputs(sample: np.ndarray) -> None:
    few = local_features(sample, LocalFeatureConf(max_total_kps=50))
    assert 0 < len(few.kp_xy) <= 60
    blank = local_features(np.full((100, 100, 3), 128, np.uint8))
    assert blank.kp_xy.shape == (0, 2) and blank.desc.shape == (0, 32)
    with pytest.raises(ConfError):
        LocalFeatureConf(descriptor="ldb")
    with pytest.raises(ConfError):
        LocalFeatureConf(max_total_kps=-1)
    with pytest.raises(ParseError):
        local_features(np.zeros((10, 10), np.float64))


# -- kNN and ratio tests ----------------------------------------------------------------------------------
def _numpy_knn2(q: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = np.unpackbits(q[:, None, :] ^ t[None, :, :], axis=2).sum(axis=2)
    order = np.argsort(d, axis=1, kind="stable")[:, :2]
    return order, np.take_along_axis(d, order, axis=1)


def test_knn2_hamming_is_exact() -> None:
    rng = np.random.default_rng(2)
    q = rng.integers(0, 256, (40, 32), dtype=np.uint8)
    t = rng.integers(0, 256, (300, 32), dtype=np.uint8)
    t[7] = q[0]
    t[8] = q[0]  # a tie at distance 0: the lower row comes first
    idx, dist = knn2_hamming(q, t)
    ref_idx, ref_dist = _numpy_knn2(q, t)
    np.testing.assert_array_equal(dist, ref_dist)
    np.testing.assert_array_equal(idx, ref_idx)
    assert idx[0].tolist() == [7, 8] and dist[0].tolist() == [0, 0]


def test_knn2_hamming_small_train_sets() -> None:
    q = np.zeros((3, 32), np.uint8)
    idx, dist = knn2_hamming(q, np.full((1, 32), 1, np.uint8))
    assert idx.tolist() == [[0, -1]] * 3 and dist.tolist() == [[32, NO_NEIGHBOUR]] * 3
    assert not ratio_mask(dist, strict=False).any()  # no second neighbour: never distinctive
    idx, dist = knn2_hamming(q, np.zeros((0, 32), np.uint8))
    assert (idx == -1).all() and (dist == NO_NEIGHBOUR).all()
    assert knn2_hamming(np.zeros((0, 32), np.uint8), q)[0].shape == (0, 2)
    with pytest.raises(ConfError):
        knn2_hamming(np.zeros((3, 16), np.uint8), q)


def test_ratio_strict_and_not() -> None:
    dist = np.array([[8, 10], [7, 10], [9, 10]], np.int32)
    assert ratio_mask(dist, 0.8, strict=True).tolist() == [False, True, False]
    assert ratio_mask(dist, 0.8, strict=False).tolist() == [True, True, False]
    q = np.zeros((1, 32), np.uint8)
    t = np.zeros((2, 32), np.uint8)
    t[1, 0] = 0xFF
    qi, ti, d = ratio_matches(q, t)
    assert qi.tolist() == [0] and ti.tolist() == [0] and d.tolist() == [0]


# -- geometric verification ----------------------------------------------------------------------------
def _record(image: np.ndarray, i: int = 0) -> ImageRecord:
    lf = local_features(image)
    return ImageRecord(i, f"{i}.png", np.zeros(1), lf.kp_xy, lf.kp_response, lf.desc)


def test_verification_shifted_copy_vs_unrelated(sample: np.ndarray) -> None:
    h, w = sample.shape[:2]
    warp = cv2.warpPerspective(sample, np.array([[1.0, 0.02, 12], [-0.01, 1.0, 5], [1e-5, 0, 1]]), (w, h))
    noise = cv2.GaussianBlur(np.random.default_rng(3).integers(0, 256, (h, w, 3), dtype=np.uint8), (3, 3), 0)
    a, b, c = _record(sample), _record(warp), _record(noise)
    same = verify_records(a, b)
    other = verify_records(a, c)
    assert same.inliers > 300 and same.matches >= same.inliers
    assert other.inliers < 30
    assert verify_records(a, b) == same  # fixed-seed RANSAC: identical inputs, identical inliers


def test_verification_guards() -> None:
    rng = np.random.default_rng(4)
    desc = rng.integers(0, 256, (20, 32), dtype=np.uint8)
    xy = rng.random((20, 2)).astype(np.float32) * 100
    assert geometric_inliers(xy, desc, xy[:1], desc[:1]) == (0, 0)  # fewer than 2 candidate descriptors
    assert geometric_inliers(xy[:0], desc[:0], xy, desc) == (0, 0)
    assert geometric_inliers(xy[:7], desc[:7], xy, desc) == (7, 0)  # 7 matches: RANSAC is not tried
    line = np.zeros_like(xy)
    line[:, 0] = np.arange(20)
    # collinear points: RANSAC finds no model (and OpenCV's mask is then garbage, not to be counted)
    assert geometric_inliers(line, desc, line, desc) == (20, 0)
    with pytest.raises(ConfError):
        geometric_inliers(xy[:5], desc, xy, desc)
    with pytest.raises(ConfError):
        geometric_inliers(xy, desc, xy, desc, ratio=1.5)
