"""Loop closures of N images in compressed-row form (never an N×N matrix): what HTMap's loops
files, the ground truths and the evaluation share."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from odoviz_server.errors import ConfError


@dataclass(frozen=True, eq=False)
class Loops:
    """Loop closures of N images, compressed-row style (never N×N).

    Attributes:
        indptr: (N + 1,) int64; the loops of image i are ``indices[indptr[i]:indptr[i + 1]]``.
        indices: (M,) int64 matched (earlier) images, ``0 <= j < i``, in file order within a row.
    """

    indptr: np.ndarray
    indices: np.ndarray

    def __post_init__(self) -> None:
        indptr, indices = np.array(self.indptr, np.int64), np.array(self.indices, np.int64)
        if indptr.ndim != 1 or indices.ndim != 1 or len(indptr) < 1 or indptr[0] != 0 \
                or indptr[-1] != len(indices) or np.any(np.diff(indptr) < 0):
            raise ConfError("loops: indptr must rise from 0 to len(indices)")
        query = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
        bad = (indices < 0) | (indices >= query)
        if bad.any():
            k = int(np.argmax(bad))
            raise ConfError(f"loops: image {query[k]} loops to {indices[k]}; loops must point back (0 <= j < i)")
        for a in (indptr, indices):
            a.flags.writeable = False
        object.__setattr__(self, "indptr", indptr)
        object.__setattr__(self, "indices", indices)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Loops) and np.array_equal(self.indptr, other.indptr) \
            and np.array_equal(self.indices, other.indices)

    @classmethod
    def from_rows(cls, rows: Sequence[Sequence[int]]) -> Loops:
        """From a ragged list: ``rows[i]`` = the images image i loops to."""
        counts = np.fromiter((len(r) for r in rows), np.int64, len(rows))
        flat = [j for r in rows for j in r]
        return cls(np.concatenate([[0], np.cumsum(counts)]), np.array(flat, np.int64))

    @classmethod
    def from_pairs(cls, query: np.ndarray, match: np.ndarray, n_images: int) -> Loops:
        """From (M,) query images i and (M,) matches j; pairs are ordered by i (stable)."""
        query, match = np.asarray(query, np.int64), np.asarray(match, np.int64)
        if query.shape != match.shape or query.ndim != 1 or (query.size and not 0 <= query.min() <= query.max()
                                                               < n_images):
            raise ConfError(f"loops: query and match must be equal 1-D arrays with queries in [0, {n_images})")
        order = np.argsort(query, kind="stable")
        counts = np.bincount(query, minlength=n_images)
        return cls(np.concatenate([[0], np.cumsum(counts)]), match[order])

    @property
    def n_images(self) -> int:
        return len(self.indptr) - 1

    @property
    def count(self) -> int:
        """Number of loop pairs."""
        return len(self.indices)

    @property
    def query(self) -> np.ndarray:
        """(M,) int64 querying image of each pair (aligned with :attr:`indices`)."""
        return np.repeat(np.arange(self.n_images, dtype=np.int64), np.diff(self.indptr))

    @property
    def match(self) -> np.ndarray:
        """(M,) int64 matched image of each pair (= :attr:`indices`)."""
        return self.indices

    def row(self, i: int) -> np.ndarray:
        return self.indices[self.indptr[i]:self.indptr[i + 1]]

    def rows(self) -> list[list[int]]:
        """The ragged form: per image the list of images it loops to."""
        flat, ptr = self.indices.tolist(), self.indptr.tolist()
        return [flat[a:b] for a, b in zip(ptr[:-1], ptr[1:], strict=True)]

    def first(self) -> np.ndarray:
        """(N,) int64 first loop of each image (HTMap's PR protocol uses it), -1 where none."""
        out = np.full(self.n_images, -1, np.int64)
        has = np.diff(self.indptr) > 0
        out[has] = self.indices[self.indptr[:-1][has]]
        return out
