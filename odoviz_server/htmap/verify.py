"""Exact Hamming kNN, ratio tests and HTMap's geometric verification (docs/htmap_reference.md §1.5, §1.8).

* :func:`knn2_hamming`: the two nearest train descriptors of every query descriptor, exact (OpenCV's
  brute-force ``batchDistance``; ties go to the lower train index). Used by the location search
  (strict ratio test, §1.5) and by the verification below (non-strict, §1.8).
* :func:`geometric_inliers`: query → candidate kNN (k = 2), matches with d1 ≤ ratio · d2, and when
  there are more than 7 of them, ``cv2.findFundamentalMat(FM_RANSAC, 3.0 px, 0.985)`` on the raw pixel
  positions; the loop score is the number of RANSAC inliers (0 when RANSAC fails). OpenCV's classic
  RANSAC seeds its own generator with a fixed value, so identical inputs give identical inliers.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.htmap.records import LOCAL_DESCRIPTOR_BYTES, ImageRecord

#: Distance reported for a missing second neighbour (train sets of fewer than 2 descriptors): larger than
#: any 256-bit Hamming distance.
NO_NEIGHBOUR = np.iinfo(np.int32).max
MATCH_RATIO = 0.8
RANSAC_PX = 3.0
RANSAC_CONFIDENCE = 0.985
#: findFundamentalMat is only tried with more than this many matches (the reference's rule).
MIN_MATCHES = 7


class Verification(NamedTuple):
    """Outcome of one geometric verification: ratio-test matches and RANSAC inliers among them."""

    matches: int
    inliers: int


def knn2_hamming(query: np.ndarray, train: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two nearest neighbours by Hamming distance, exact.

    Args:
        query: (Q, 32) uint8 binary descriptors. train: (T, 32) uint8.

    Returns:
        indices: (Q, 2) int64 train rows, nearest first (ties: lower row first); −1 where T < 2 leaves
            no neighbour. distances: (Q, 2) int32 bit counts, :data:`NO_NEIGHBOUR` where there is none.

    Raises:
        ConfError: arrays that are not (·, 32) uint8.
    """
    query, train = _binary(query, "query"), _binary(train, "train")
    idx = np.full((len(query), 2), -1, np.int64)
    dist = np.full((len(query), 2), NO_NEIGHBOUR, np.int32)
    if len(query) == 0 or len(train) == 0:
        return idx, dist
    k = min(2, len(train))
    d, i = cv2.batchDistance(query, train, cv2.CV_32S, normType=cv2.NORM_HAMMING, K=k)
    dist[:, :k] = d
    idx[:, :k] = i
    return idx, dist


def ratio_mask(distances: np.ndarray, ratio: float = MATCH_RATIO, strict: bool = True) -> np.ndarray:
    """(Q,) bool: which kNN rows pass the ratio test d1 < ratio·d2 (``strict``) or d1 ≤ ratio·d2.

    Rows without a second neighbour never pass (no distinctiveness can be judged: the reference would
    read past the end there). ``distances`` is the (Q, 2) output of :func:`knn2_hamming`.
    """
    d1 = distances[:, 0].astype(np.float64)
    d2 = distances[:, 1].astype(np.float64)
    ok = d1 < ratio * d2 if strict else d1 <= ratio * d2
    return ok & (distances[:, 1] != NO_NEIGHBOUR)


def ratio_matches(query: np.ndarray, train: np.ndarray, ratio: float = MATCH_RATIO,
                  strict: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Matches passing the ratio test: (M,) query rows, (M,) train rows (int64), (M,) int32 distances."""
    idx, dist = knn2_hamming(query, train)
    ok = ratio_mask(dist, ratio, strict)
    q = np.flatnonzero(ok)
    return q, idx[q, 0], dist[q, 0]


def geometric_inliers(query_xy: np.ndarray, query_desc: np.ndarray, cand_xy: np.ndarray, cand_desc: np.ndarray,
                      ratio: float = MATCH_RATIO, ransac_px: float = RANSAC_PX,
                      confidence: float = RANSAC_CONFIDENCE) -> Verification:
    """Epipolar verification of a query image against a loop candidate (docs/htmap_reference.md §1.8).

    Args:
        query_xy: (Q, 2) float pixel positions (col, row) aligned with query_desc (Q, 32) uint8.
        cand_xy: (T, 2) float, aligned with cand_desc (T, 32) uint8.
        ratio: non-strict ratio test d1 ≤ ratio·d2. ransac_px: epipolar distance threshold in pixels.
        confidence: RANSAC confidence in (0, 1).

    Returns:
        (matches, inliers); inliers is 0 with at most 7 matches, with fewer than 2 candidate
        descriptors, or when RANSAC finds no model.

    Raises:
        ConfError: misaligned or mis-typed arrays, or parameters out of range.
    """
    if not 0 < ratio <= 1 or ransac_px <= 0 or not 0 < confidence < 1:
        raise ConfError(f"verification needs 0 < ratio <= 1, ransac_px > 0 and 0 < confidence < 1, got "
                        f"{ratio}, {ransac_px}, {confidence}")
    query_xy, cand_xy = _points(query_xy, query_desc, "query"), _points(cand_xy, cand_desc, "candidate")
    if len(cand_desc) < 2 or len(query_desc) == 0:
        return Verification(0, 0)
    q, t, _ = ratio_matches(query_desc, cand_desc, ratio, strict=False)
    if len(q) <= MIN_MATCHES:
        return Verification(len(q), 0)
    p1 = np.ascontiguousarray(query_xy[q], np.float32)
    p2 = np.ascontiguousarray(cand_xy[t], np.float32)
    try:
        fmat, mask = cv2.findFundamentalMat(p1, p2, cv2.FM_RANSAC, ransac_px, confidence)
    except cv2.error:  # some degenerate configurations make OpenCV throw
        return Verification(len(q), 0)
    # Without a model OpenCV hands back an uninitialised mask (seen with opencv 5.1): count nothing then.
    failed = fmat is None or mask is None
    return Verification(len(q), 0 if failed else int(np.count_nonzero(mask)))


def verify_records(query: ImageRecord, candidate: ImageRecord, ratio: float = MATCH_RATIO,
                   ransac_px: float = RANSAC_PX, confidence: float = RANSAC_CONFIDENCE) -> Verification:
    """:func:`geometric_inliers` of two described images."""
    return geometric_inliers(query.kp_xy, query.desc, candidate.kp_xy, candidate.desc, ratio, ransac_px,
                             confidence)


def _binary(a: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype != np.uint8 or a.ndim != 2 or a.shape[1] != LOCAL_DESCRIPTOR_BYTES:
        raise ConfError(f"{what} descriptors must be (N, {LOCAL_DESCRIPTOR_BYTES}) uint8, got {a.dtype} {a.shape}")
    return np.ascontiguousarray(a)


def _points(xy: np.ndarray, desc: np.ndarray, what: str) -> np.ndarray:
    xy = np.asarray(xy)
    _binary(desc, what)
    if xy.ndim != 2 or xy.shape != (len(desc), 2):
        raise ConfError(f"{what} keypoints must be ({len(desc)}, 2) to match its descriptors, got {xy.shape}")
    return xy
