"""Global image descriptors behind one interface, for the HTMap mapper
(docs/htmap_reference.md §1.6, §1.9 B1/B8, §3).

A global descriptor has a ``name``, a dimension ``dim``, a ``metric`` ('chi2' or 'l2'), a
``describe(image, name, index)`` giving one (dim,) float64 vector, and the distances the mapper needs:
``distance(a, b)`` for one pair and the vectorised ``distances(A, b)`` of one image against every
location descriptor (the LLC step, docs/htmap_reference.md §1.6). Back ends, by registry name:

* ``phog``: PHOG computed from the pixels (:mod:`odoviz_server.htmap.phog`), chi-square distance.
* ``precomputed``: vectors read from a file (learned descriptors such as NetVLAD or DIPVAE, or PHOG
  computed elsewhere), looked up by image name or path (:class:`PrecomputedDescriptor`), Euclidean
  distance by default, as the reference's learned descriptor branch uses (§1.9 B8).

Distances are raw (not normalised), so the mapper's ``t_nn`` must be tuned per descriptor.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from pathlib import Path, PurePath, PurePosixPath
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap.phog import LEVELS, NBINS, phog, phog_dim
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.io.npyfiles import read_member
from odoviz_server.review.descriptors import load_descriptors

METRICS = ("chi2", "l2")


# -- distances ---------------------------------------------------------------------------------------
def chi2_distances(A: np.ndarray, b: np.ndarray, nan_compat: bool = False) -> np.ndarray:
    """Chi-square distances Σ_d (A_ld − b_d)² / (A_ld + b_d) of every row of ``A`` to ``b``, no ½ factor.

    Args:
        A: (L, D) float array. b: (D,) float array.
        nan_compat: False (default): bins where A_ld + b_d = 0 are skipped (the B1 guard); True: such
            a bin makes the whole distance NaN, as the reference C++ does (docs/htmap_reference.md §1.9 B1).

    Returns:
        (L,) float64.
    """
    A, b = _check_pair(A, b)
    diff2 = (A - b) ** 2
    den = A + b
    if nan_compat:
        with np.errstate(divide="ignore", invalid="ignore"):
            return (diff2 / den).sum(axis=1)
    terms = np.divide(diff2, den, out=np.zeros_like(diff2), where=den != 0)
    return terms.sum(axis=1)


def l2_distances(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances ‖A_l − b‖₂ of every row of (L, D) ``A`` to (D,) ``b``; (L,) float64."""
    A, b = _check_pair(A, b)
    diff = A - b
    return np.sqrt(np.einsum("ld,ld->l", diff, diff))


def _check_pair(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A = np.asarray(A, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    if A.ndim != 2 or b.ndim != 1 or A.shape[1] != b.shape[0]:
        raise ConfError(f"descriptor shapes do not match: (L, D) {A.shape} against (D,) {b.shape}")
    return A, b


# -- the interface ------------------------------------------------------------------------------------
class GlobalDescriptor(ABC):
    """One global descriptor back end (see the module docstring).

    Attributes:
        name: registry name (``phog``, ``precomputed``).
        dim: descriptor length D.
        metric: ``chi2`` or ``l2``.
        needs_pixels: whether :meth:`describe` reads the image (False: looked up by name/index).
    """

    name: str
    dim: int
    metric: str
    needs_pixels: bool = True
    nan_compat: bool = False

    @abstractmethod
    def describe(self, image: np.ndarray | None, name: str = "", index: int | None = None) -> np.ndarray:
        """(dim,) float64 descriptor of one image.

        Args:
            image: (H, W, 3) BGR uint8 as ``cv2.imread`` gives it; None when ``needs_pixels`` is False.
            name: the image's file name or path (used by look-up back ends and in errors).
            index: the image's 0-based position in the sequence (used by look-ups without names).
        """

    def distances(self, A: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(L,) float64 distances of each row of (L, D) ``A`` to (D,) ``b`` under :attr:`metric`."""
        if self.metric == "chi2":
            return chi2_distances(A, b, self.nan_compat)
        return l2_distances(A, b)

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Distance between two (D,) descriptors; equal to ``distances(a[None], b)[0]``."""
        return float(self.distances(np.asarray(a)[None, :], b)[0])

    def params(self) -> dict[str, Any]:
        """The parameters that rebuild this descriptor with :func:`make_global_descriptor` (for job records)."""
        return {}


class PHOGDescriptor(GlobalDescriptor):
    """PHOG from the pixels (docs/htmap_reference.md §3.1): ``nbins`` orientation bins, ``levels`` levels,
    chi-square distance with the B1 guard (``nan_compat`` to get the reference's NaN instead)."""

    name = "phog"
    metric = "chi2"
    needs_pixels = True

    def __init__(self, nbins: int = NBINS, levels: int = LEVELS, nan_compat: bool = False) -> None:
        if not isinstance(nbins, int) or not isinstance(levels, int) or nbins < 1 or levels < 1:
            raise ConfError(f"phog: nbins and levels must be integers >= 1, got {nbins!r}, {levels!r}")
        self.nbins, self.levels, self.nan_compat = nbins, levels, bool(nan_compat)
        self.dim = phog_dim(nbins, levels)

    def describe(self, image: np.ndarray | None, name: str = "", index: int | None = None) -> np.ndarray:
        if image is None:
            raise ConfError(f"phog needs the pixels of {name or 'the image'}")
        return phog(image, self.nbins, self.levels)

    def params(self) -> dict[str, Any]:
        return {"nbins": self.nbins, "levels": self.levels, "nan_compat": self.nan_compat}


class PrecomputedDescriptor(GlobalDescriptor):
    """Descriptors read from a file and looked up per image (learned ones, docs/htmap_reference.md §3.2).

    Accepted files:

    * ``.npy`` (N, D) float, or ``.npz`` with an (N, D) array (``key``, default ``descriptors`` or the
      only array) and optional (N,) ``paths_key`` strings, as :func:`odoviz_server.review.descriptors.load_descriptors`
      reads them; without names, images are looked up by their 0-based ``index``;
    * ``.npz`` with one (D,) float array per image, named by the image (as DIPVAE's ``infer.py`` writes
      ``{basename-without-extension: latent}``).

    An image is found by its name or path: the longest trailing part of its path (``a/b/0001.png``,
    ``b/0001.png``, ``0001.png``) that ends one stored name, compared with and then without the file
    extension; a part shared by several stored names is ambiguous and never matched.

    Args:
        path: the file. key, paths_key: array names in an ``.npz`` of the first kind.
        metric: ``l2`` (default, learned descriptors) or ``chi2`` (e.g. PHOG computed elsewhere).
        nan_compat: chi-square only, see :func:`chi2_distances`.

    Raises:
        NotFoundError, ParseError: from reading the file. ConfError: a bad metric.
    """

    name = "precomputed"
    needs_pixels = False

    def __init__(self, path: Path | str, key: str | None = None, paths_key: str = "paths",
                 metric: str = "l2", nan_compat: bool = False) -> None:
        if metric not in METRICS:
            raise ConfError(f"precomputed: metric must be one of {', '.join(METRICS)}, got {metric!r}")
        self.path, self.key, self.paths_key = Path(path), key, paths_key
        self.metric, self.nan_compat = metric, bool(nan_compat)
        self.vectors, self.names = _read_vectors(self.path, key, paths_key)
        self.dim = int(self.vectors.shape[1])
        self._exact: dict[str, int] = {}
        self._suffix: dict[str, int] = {}
        for row, stored in enumerate(self.names or ()):
            self._exact.setdefault(_norm(stored), row)
            for part in _suffixes(stored):
                self._suffix[part] = row if part not in self._suffix else _AMBIGUOUS

    def describe(self, image: np.ndarray | None, name: str = "", index: int | None = None) -> np.ndarray:
        return np.array(self.vectors[self.row(name, index)], dtype=np.float64)

    def row(self, name: str, index: int | None = None) -> int:
        """Row of the file holding image ``name`` (or ``index`` when the file has no names).

        Raises:
            NotFoundError: the image is not in the file, or its name is ambiguous there.
        """
        if self.names is None:
            if index is None or not 0 <= index < len(self.vectors):
                raise NotFoundError(f"{self.path}: holds {len(self.vectors)} unnamed descriptors, so images are "
                                    f"looked up by position; {name or 'image'} has position {index}")
            return index
        row = self._exact.get(_norm(name))
        if row is not None:
            return row
        for part in _suffixes(name):
            row = self._suffix.get(part)
            if row == _AMBIGUOUS:
                raise NotFoundError(f"{self.path}: image {name!r} is ambiguous there (several stored names end in "
                                    f"{part!r}); store fuller paths")
            if row is not None:
                return row
        raise NotFoundError(f"{self.path}: no descriptor for image {name!r} ({len(self.names)} stored, e.g. "
                            f"{', '.join(repr(n) for n in self.names[:3])})")

    def params(self) -> dict[str, Any]:
        return {"path": str(self.path), "key": self.key, "paths_key": self.paths_key, "metric": self.metric,
                "nan_compat": self.nan_compat}


_AMBIGUOUS = -1


def _norm(name: str) -> str:
    return PurePath(str(name).replace("\\", "/")).as_posix()


def _suffixes(name: str) -> list[str]:
    """Trailing parts of a path, longest first, each with and then without the extension."""
    parts = PurePosixPath(_norm(name)).parts
    parts = parts[1:] if parts and parts[0] == "/" else parts
    out = []
    for i in range(len(parts)):
        tail = parts[i:]
        out.append("/".join(tail))
        stem = PurePosixPath(tail[-1]).stem
        if stem != tail[-1]:
            out.append("/".join((*tail[:-1], stem)))
    return out


def _read_vectors(path: Path, key: str | None, paths_key: str) -> tuple[np.ndarray, tuple[str, ...] | None]:
    """(N, D) float vectors and their N names (None when the file has none).

    The file was resolved in the data root when the job was submitted (a real path); it is read
    confined to its own folder, so a symlink swapped in since is refused (PathError), not followed."""
    files = ConfinedFiles(path.parent, label=f"the folder {path.parent.name}/")
    z = files.load_npy(path)
    if isinstance(z, np.lib.npyio.NpzFile):
        with z:
            names = list(z.files)
            per_image = key is None and len(names) > 1 and not {"descriptors", paths_key} & set(names)
            if per_image:
                return _stack_members(path, z, names)
    found = load_descriptors(path, key, paths_key, files=files)
    return found.descriptors, found.paths


def _stack_members(path: Path, z: Any, names: list[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    rows = [read_member(path, z, n) for n in names]
    dim = rows[0].shape
    for n, r in zip(names, rows, strict=True):
        if r.ndim != 1 or r.shape != dim or not np.issubdtype(r.dtype, np.floating):
            raise ParseError(path, f"expected one ({dim[0]},) float vector per image, found {r.dtype} with "
                                   f"shape {r.shape}", field=n)
    vectors = np.stack(rows).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(vectors).all(axis=1))
    if len(bad):
        raise ParseError(path, "NaN or infinite values", field=names[int(bad[0])])
    vectors.flags.writeable = False
    return vectors, tuple(names)


# -- registry -----------------------------------------------------------------------------------------
#: Registry name -> factory taking the back end's keyword parameters.
GLOBAL_DESCRIPTORS: dict[str, Callable[..., GlobalDescriptor]] = {
    "phog": PHOGDescriptor,
    "precomputed": PrecomputedDescriptor,
}
_PARAMS = {"phog": {"nbins", "levels", "nan_compat"},
           "precomputed": {"path", "key", "paths_key", "metric", "nan_compat"}}


def make_global_descriptor(name: str, params: Mapping[str, Any] | None = None) -> GlobalDescriptor:
    """The global descriptor registered as ``name``, built from a job's parameters.

    Args:
        name: ``phog`` or ``precomputed``.
        params: keyword parameters of that back end (``phog``: nbins, levels, nan_compat;
            ``precomputed``: path (required), key, paths_key, metric, nan_compat).

    Raises:
        ConfError: an unknown name, an unknown parameter, or a bad value.
    """
    if name not in GLOBAL_DESCRIPTORS:
        raise ConfError(f"unknown global descriptor {name!r} (known: {', '.join(GLOBAL_DESCRIPTORS)})")
    params = dict(params or {})
    unknown = sorted(set(params) - _PARAMS[name])
    if unknown:
        raise ConfError(f"global descriptor {name!r}: unknown parameter(s) {', '.join(unknown)} "
                        f"(known: {', '.join(sorted(_PARAMS[name]))})")
    try:
        return GLOBAL_DESCRIPTORS[name](**params)
    except TypeError as e:  # a missing required parameter, e.g. precomputed without a path
        raise ConfError(f"global descriptor {name!r}: {e}") from None
