"""What the HTMap mapper knows of one image: its global descriptor and its local features.

Shared by the describers (PHOG, precomputed and learned descriptors, FAST + ORB/LDB local features),
the mapper, and the geometric verification, so each can be built and tested on its own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Bytes of one local binary descriptor (ORB and LDB: 256 bits).
LOCAL_DESCRIPTOR_BYTES = 32


@dataclass(frozen=True)
class ImageRecord:
    """One described image.

    Attributes:
        image_id: 0-based position in the sequence (the index every output file uses).
        name: the image's file name or path (for traces and errors).
        gdesc: (D,) float64 global descriptor (PHOG: 1260 bins; learned: e.g. 128).
        kp_xy: (K, 2) float32 keypoint pixel positions (col, row); K may be 0.
        kp_response: (K,) float32 detector responses.
        desc: (K, 32) uint8 local binary descriptors, aligned with ``kp_xy``.
        times_s: (global description, detection, local description) seconds, as HTMap's dtimes file.
    """

    image_id: int
    name: str
    gdesc: np.ndarray
    kp_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    kp_response: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    desc: np.ndarray = field(default_factory=lambda: np.zeros((0, LOCAL_DESCRIPTOR_BYTES), np.uint8))
    times_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def n_keypoints(self) -> int:
        return len(self.kp_xy)
