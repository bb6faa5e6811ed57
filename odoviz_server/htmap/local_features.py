"""Local features for HTMap: FAST keypoints, the best few kept, 32-byte binary descriptors
(docs/htmap_reference.md §1.3).

* **Detection**: OpenCV FAST, threshold 10, non-max suppression, on the grey image (the reference runs it
  on the BGR image and OpenCV converts to grey inside, which gives the same keypoints).
* **retain_best**: keep every keypoint whose response is ≥ the n-th best response, so ties at the
  cut-off keep *more* than n (FAST responses are integers). OpenCV's ``KeyPointsFilter::retainBest`` has
  no Python binding; :func:`retain_best` is its rule in numpy. The kept keypoints stay in detection order
  (OpenCV leaves them in a partial-sort order that is an implementation detail).
* **Descriptors**: ORB's 256-bit rBRIEF (``cv2.ORB.create().compute``) at the FAST keypoints. FAST gives
  angle −1, so the pattern is used essentially upright, as the reference's LDB is. ORB drops keypoints
  closer than its edge threshold (31 px) to the border; positions and responses are filtered with it so
  the three arrays stay aligned. The reference's default descriptor, LDB, is not ported: ORB is a
  documented substitute and gives different bits (the mapper only needs a 32-byte Hamming descriptor).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.records import LOCAL_DESCRIPTOR_BYTES

FAST_THRESHOLD = 10
MAX_TOTAL_KPS = 1000
#: Local descriptors available by name.
LOCAL_DESCRIPTORS = ("orb",)


@dataclass(frozen=True)
class LocalFeatureConf:
    """How local features are computed.

    Attributes:
        threshold: FAST intensity threshold (grey levels).
        max_total_kps: keypoints kept by :func:`retain_best` (more on ties); None keeps all.
        descriptor: one of :data:`LOCAL_DESCRIPTORS`.
    """

    threshold: int = FAST_THRESHOLD
    max_total_kps: int | None = MAX_TOTAL_KPS
    descriptor: str = "orb"

    def __post_init__(self) -> None:
        if not isinstance(self.threshold, int) or not 0 <= self.threshold <= 255:
            raise ConfError(f"FAST threshold must be an integer in 0..255, got {self.threshold!r}")
        if self.max_total_kps is not None and (not isinstance(self.max_total_kps, int) or self.max_total_kps < 0):
            raise ConfError(f"max_total_kps must be an integer >= 0 or None, got {self.max_total_kps!r}")
        if self.descriptor not in LOCAL_DESCRIPTORS:
            raise ConfError(f"unknown local descriptor {self.descriptor!r} (known: {', '.join(LOCAL_DESCRIPTORS)})")


@dataclass(frozen=True)
class LocalFeatures:
    """Local features of one image, aligned row by row (the fields of an ImageRecord).

    Attributes:
        kp_xy: (K, 2) float32 pixel positions (col, row).
        kp_response: (K,) float32 FAST responses.
        desc: (K, 32) uint8 binary descriptors.
        t_detect_s: seconds for detection and retain_best. t_describe_s: seconds for the descriptors.
    """

    kp_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    kp_response: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    desc: np.ndarray = field(default_factory=lambda: np.zeros((0, LOCAL_DESCRIPTOR_BYTES), np.uint8))
    t_detect_s: float = 0.0
    t_describe_s: float = 0.0


def retain_best(responses: np.ndarray, n: int | None) -> np.ndarray:
    """Indices of the keypoints to keep: every one with response ≥ the n-th largest response.

    Args:
        responses: (K,) detector responses.
        n: how many to keep at least (all when K ≤ n or n is None; none when n = 0).

    Returns:
        (M,) intp indices in increasing order (detection order), M ≥ min(n, K).
    """
    r = np.asarray(responses)
    if n is None or len(r) <= n:
        return np.arange(len(r))
    if n <= 0:
        return np.zeros(0, np.intp)
    cut = np.partition(r, len(r) - n)[len(r) - n]  # the n-th largest
    return np.flatnonzero(r >= cut)


def detect_fast(gray: np.ndarray, threshold: int = FAST_THRESHOLD) -> list[cv2.KeyPoint]:
    """FAST keypoints (non-max suppression on) of an (H, W) uint8 grey image."""
    return list(cv2.FastFeatureDetector.create(threshold, True).detect(gray))


def orb_descriptors(gray: np.ndarray, keypoints: list[cv2.KeyPoint]) -> tuple[np.ndarray, np.ndarray]:
    """ORB descriptors at given keypoints.

    Returns:
        kept: (M,) intp indices into ``keypoints`` of those ORB kept (it drops those near the border).
        desc: (M, 32) uint8.
    """
    tagged = []
    for i, kp in enumerate(keypoints):
        kp = cv2.KeyPoint(kp.pt[0], kp.pt[1], kp.size, kp.angle, kp.response, kp.octave, i)
        tagged.append(kp)
    out, desc = cv2.ORB.create().compute(gray, tagged)
    if desc is None or not out:
        return np.zeros(0, np.intp), np.zeros((0, LOCAL_DESCRIPTOR_BYTES), np.uint8)
    # class_id carries each keypoint's input position through ORB's filtering.
    return np.array([kp.class_id for kp in out], np.intp), np.ascontiguousarray(desc, np.uint8)


def local_features(image: np.ndarray, conf: LocalFeatureConf | None = None) -> LocalFeatures:
    """FAST keypoints, the best ``conf.max_total_kps`` kept, and their descriptors.

    Args:
        image: (H, W, 3) BGR uint8 (as ``cv2.imread`` gives it) or (H, W) grey uint8.
        conf: parameters (default: threshold 10, 1000 keypoints, ORB).

    Raises:
        ParseError: not a uint8 grey or 3-channel image.
    """
    conf = conf or LocalFeatureConf()
    gray = _gray(image)
    t0 = time.perf_counter()
    kps = detect_fast(gray, conf.threshold)
    resp = np.array([kp.response for kp in kps], np.float32)
    keep = retain_best(resp, conf.max_total_kps)
    kps = [kps[i] for i in keep]
    t1 = time.perf_counter()
    kept, desc = orb_descriptors(gray, kps)
    t2 = time.perf_counter()
    xy = np.array([kps[i].pt for i in kept], np.float32).reshape(-1, 2)
    return LocalFeatures(xy, resp[keep][kept], desc, t1 - t0, t2 - t1)


def _gray(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or not (
            image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)):
        shape = getattr(image, "shape", None)
        raise ParseError("<image>", f"local features need an (H, W) or (H, W, 3) uint8 image, got {shape}")
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
