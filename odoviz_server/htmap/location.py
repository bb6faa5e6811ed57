"""One HTMap location (docs/htmap_reference.md §1.5): its member images, its global descriptor as a
running mean, and (with local features) its binary index.

The reference recomputes the column mean of its descriptor stack; a running sum gives the same value up
to rounding in O(D) per image. An image that makes the location hold ``loc_max_images`` or more members
no longer enters the mean, so at most ``loc_max_images − 1`` descriptors make the reference, and from
then on the index's words are frozen (only inverted entries are added).
"""

from __future__ import annotations

import numpy as np

from odoviz_server.htmap.binary_index import BinaryIndex, Knn2


class Location:
    """A location of the map.

    Args:
        loc_id: id in creation order (what img2loc holds).
        dim: D of the global descriptors.
        loc_max_images: the size cap of §1.5.
        with_index: keep a :class:`BinaryIndex` of the members' local descriptors.
        insert_ratio, knn2: passed to the index.
    """

    def __init__(self, loc_id: int, dim: int, loc_max_images: int, with_index: bool = True,
                 insert_ratio: float = 0.8, knn2: Knn2 | None = None) -> None:
        self.loc_id = loc_id
        self.loc_max_images = loc_max_images
        self._members = np.zeros(16, np.int64)
        self.size = 0
        self.desc_sum = np.zeros(dim)
        self.n_mean = 0
        self.index = BinaryIndex(insert_ratio, knn2) if with_index else None

    @property
    def members(self) -> np.ndarray:
        """(size,) int64 image ids, ascending (images join in sequence order)."""
        return self._members[:self.size]

    @property
    def mean(self) -> np.ndarray:
        """(D,) float64 the location's global descriptor."""
        return self.desc_sum / max(self.n_mean, 1)

    @property
    def frozen(self) -> bool:
        """True once the location holds ``loc_max_images`` members: mean and words stay fixed."""
        return self.size >= self.loc_max_images

    def add(self, image_id: int, gdesc: np.ndarray, desc: np.ndarray | None = None) -> bool:
        """Add an image (local id = its position here); returns True if the mean changed.

        Args:
            image_id: the image's sequence index.
            gdesc: (D,) float64 global descriptor.
            desc: (K, 32) uint8 local descriptors (ignored without an index).
        """
        if self.size == len(self._members):
            self._members = np.concatenate([self._members, np.zeros(self.size, np.int64)])
        self._members[self.size] = image_id
        self.size += 1
        grows = self.size == 1 or self.size < self.loc_max_images
        if grows:
            self.desc_sum += gdesc
            self.n_mean += 1
        if self.index is not None:
            self.index.add_image(np.zeros((0, 32), np.uint8) if desc is None else desc, update_words=grows)
        return grows

    def members_below(self, n: int) -> np.ndarray:
        """The members with image id < n (a prefix: members are ascending), e.g. those in the filter."""
        return self.members[:int(np.searchsorted(self.members, n))]

    def search(self, desc: np.ndarray, ratio: float) -> np.ndarray:
        """(size,) float64 TF-IDF score of every member for a query's (Q, 32) uint8 descriptors."""
        if self.index is None:
            return np.zeros(self.size)
        return self.index.search(desc, ratio)
