"""A location's index of binary local descriptors with TF-IDF image scores (docs/htmap_reference.md §1.5).

Replaces the reference's OBIndex (FLANN hierarchical clustering, approximate) by exact Hamming kNN
(k = 2), so it finds slightly different, usually more, matches than the C++ run. Words are 32-byte
binary descriptors; a word matched on insertion becomes ``word AND query`` (OBIndex's AND merge policy);
every match leaves an inverted entry (local image id, Hamming distance).

Scores (closed form of ``BinaryIndex::getSimilarImages``): with Q query descriptors, ``nwi[w]`` the
matches to word w, T the images indexed and ``n_w`` the distinct images in w's inverted list,
``score[img] = Σ_w (nwi[w]²/Q)·ln(T/n_w)·count(w, img)``: one ``np.bincount`` over the entries.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from odoviz_server.htmap.records import LOCAL_DESCRIPTOR_BYTES
from odoviz_server.htmap.verify import knn2_hamming  # the one exact Hamming kNN (cv2.batchDistance)

#: ``knn2(query (Q,32) uint8, train (T,32) uint8) -> (indices (Q,2) int, distances (Q,2) int)``, exact.
Knn2 = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]

def ratio_matches(query: np.ndarray, train: np.ndarray, ratio: float, knn2: Knn2) -> tuple[np.ndarray, ...]:
    """Query rows whose nearest train row passes ``d1 < ratio·d2`` (strict; the location search rule).

    Returns:
        (M,) int64 query rows, (M,) int64 matched train rows, (M,) int64 distances. Empty when the train
        set has fewer than 2 rows (no second neighbour, no ratio test).
    """
    empty = np.zeros(0, np.int64)
    if len(train) < 2 or len(query) == 0:
        return empty, empty, empty
    idx, dist = knn2(query, train)
    idx, dist = np.asarray(idx, np.int64), np.asarray(dist, np.int64)
    ok = dist[:, 0] < ratio * dist[:, 1]
    rows = np.flatnonzero(ok)
    return rows, idx[ok, 0], dist[ok, 0]


class _Grow:
    """A growing 1-D or 2-D array (capacity doubles); ``view`` is the filled part."""

    def __init__(self, dtype: type, width: int | None = None, capacity: int = 256) -> None:
        shape = (capacity,) if width is None else (capacity, width)
        self.data: np.ndarray = np.zeros(shape, dtype)
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        need = self.n + len(rows)
        if need > len(self.data):
            new = np.zeros((max(need, 2 * len(self.data)),) + self.data.shape[1:], self.data.dtype)
            new[:self.n] = self.data[:self.n]
            self.data = new
        self.data[self.n:need] = rows
        self.n = need

    @property
    def view(self) -> np.ndarray:
        return self.data[:self.n]


class BinaryIndex:
    """Words (W, 32) uint8 with inverted entries (word, local image, distance) as int32 arrays.

    Args:
        insert_ratio: the insertion ratio test ``d1 < insert_ratio·d2`` (strict; 0.8 in the reference).
        knn2: exact kNN k = 2 (default :func:`knn2_hamming`).
    """

    def __init__(self, insert_ratio: float = 0.8, knn2: Knn2 | None = None) -> None:
        self.insert_ratio = insert_ratio
        self.knn2: Knn2 = knn2 or knn2_hamming
        self._words = _Grow(np.uint8, LOCAL_DESCRIPTOR_BYTES)
        self._n_distinct = _Grow(np.int32)
        self._last_img = _Grow(np.int32)
        self._e_word = _Grow(np.int32)
        self._e_img = _Grow(np.int32)
        self._e_dist = _Grow(np.int32)
        self.total_images = 0

    @property
    def words(self) -> np.ndarray:
        """(W, 32) uint8 current words (a view)."""
        return self._words.view

    @property
    def n_words(self) -> int:
        return self._words.n

    @property
    def n_distinct(self) -> np.ndarray:
        """(W,) int32 distinct images in each word's inverted list."""
        return self._n_distinct.view

    def entries(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(E,) int32 word, local image and Hamming distance of every inverted entry, in insertion order."""
        return self._e_word.view, self._e_img.view, self._e_dist.view

    def add_image(self, desc: np.ndarray, update_words: bool = True) -> None:
        """Index the next image (local id = :attr:`total_images`) with its (K, 32) uint8 descriptors.

        The first image's descriptors all become words. Later: descriptors passing the insertion ratio
        test AND-merge into their word (only with ``update_words``) and add an entry; the others become
        new words (only with ``update_words``: a full location's words are frozen).
        """
        desc = np.ascontiguousarray(desc, np.uint8).reshape(-1, LOCAL_DESCRIPTOR_BYTES)
        img = self.total_images
        if self.n_words == 0:
            if update_words:
                self._new_words(desc, img)
        else:
            rows, words, dist = ratio_matches(desc, self.words, self.insert_ratio, self.knn2)
            if update_words:
                # sequential AND of every query matched to the same word == one AND over all of them
                np.bitwise_and.at(self._words.data, words, desc[rows])
            self._add_entries(words, img, dist)
            if update_words:
                unmatched = np.ones(len(desc), bool)
                unmatched[rows] = False
                self._new_words(desc[unmatched], img)
        self.total_images += 1

    def _new_words(self, desc: np.ndarray, img: int) -> None:
        first = self.n_words
        self._words.append(desc)
        self._n_distinct.append(np.zeros(len(desc), np.int32))
        self._last_img.append(np.full(len(desc), -1, np.int32))
        self._add_entries(np.arange(first, first + len(desc)), img, np.zeros(len(desc), np.int64))

    def _add_entries(self, words: np.ndarray, img: int, dist: np.ndarray) -> None:
        if len(words) == 0:
            return
        self._e_word.append(words)
        self._e_img.append(np.full(len(words), img, np.int32))
        self._e_dist.append(dist)
        # images arrive in order, so a word's distinct-image count rises when its last image changes
        u = np.unique(words)
        last = self._last_img.data
        fresh = u[last[u] != img]
        self._n_distinct.data[fresh] += 1
        last[u] = img

    def search(self, desc: np.ndarray, ratio: float) -> np.ndarray:
        """TF-IDF scores (:attr:`total_images`,) float64 of every indexed image for a query image.

        Args:
            desc: (Q, 32) uint8 query descriptors; ratio: ``d1 < ratio·d2`` (strict).
        """
        desc = np.ascontiguousarray(desc, np.uint8).reshape(-1, LOCAL_DESCRIPTOR_BYTES)
        _, words, _ = ratio_matches(desc, self.words, ratio, self.knn2)
        return self.score(words, len(desc))

    def score(self, matched_words: np.ndarray, n_query: int) -> np.ndarray:
        """The closed-form TF-IDF score from (M,) matched word ids of a query of ``n_query`` descriptors."""
        t = self.total_images
        if len(matched_words) == 0 or n_query == 0:
            return np.zeros(t)
        nwi = np.bincount(matched_words, minlength=self.n_words).astype(np.float64)
        hit = np.flatnonzero(nwi)
        weight = np.zeros(self.n_words)
        weight[hit] = nwi[hit] ** 2 / n_query * np.log(t / self.n_distinct[hit])
        e_word, e_img, _ = self.entries()
        sel = weight[e_word] != 0.0
        return np.bincount(e_img[sel], weights=weight[e_word[sel]], minlength=t)
