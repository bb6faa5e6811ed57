"""Global image descriptors as today's VPR tools write them (issue: top-k review input (b); later
the HTMap mapper's precomputed descriptors): an ``.npy`` (N, D) float array, or an ``.npz`` with the
array under ``descriptors`` (or another key) and optionally ``paths`` (N,) strings and ``positions``
(N, 2|3) float metres in the same file. See docs/retrieval.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.npyfiles import read_member


@dataclass(frozen=True)
class Descriptors:
    """Global descriptors of N images (arrays are read-only).

    Attributes:
        path: the file read.
        descriptors: (N, D) float32 or float64 (float16 is widened to float32), finite.
        paths: (N,) image paths, or None when the file has none.
        positions: (N, 2) or (N, 3) float64 positions in metres (any metric frame shared by query and
            database, e.g. UTM or a trajectory's ``positions_xyz_m``), or None.
    """

    path: Path
    descriptors: np.ndarray
    paths: tuple[str, ...] | None = None
    positions: np.ndarray | None = None


def load_descriptors(path: Path, key: str | None = None, paths_key: str = "paths",
                     positions_key: str = "positions", files: ConfinedFiles = UNCONFINED) -> Descriptors:
    """Read ``.npy`` (the (N, D) array alone) or ``.npz`` (arrays ``key``, optional ``paths_key``
    and ``positions_key``) through ``files``. ``key`` None: ``descriptors``, or the only array of the file.

    Raises:
        PathError: from ``files`` (the file leads outside the data root).
        NotFoundError: no such file.
        ParseError: unreadable or truncated, pickled objects, a missing key, not 2-D float, empty,
            non-finite values, or ``paths``/``positions`` that do not have N rows.
    """
    path = Path(path)
    z = files.load_npy(path)
    if not isinstance(z, np.lib.npyio.NpzFile):
        return Descriptors(path, _descriptor_array(path, "descriptors", z))
    with z:
        names = z.files
        if key is None:
            key = names[0] if len(names) == 1 else "descriptors"
        if key not in names:
            raise ParseError(path, f"missing array (found: {', '.join(names) or 'none'})", field=key)
        desc = _descriptor_array(path, key, read_member(path, z, key))
        paths = _paths(path, paths_key, read_member(path, z, paths_key), len(desc)) \
            if paths_key in names else None
        pos = _positions(path, positions_key, read_member(path, z, positions_key), len(desc)) \
            if positions_key in names else None
    return Descriptors(path, desc, paths, pos)


def _descriptor_array(path: Path, key: str, a: np.ndarray) -> np.ndarray:
    if not np.issubdtype(a.dtype, np.floating) or a.ndim != 2 or 0 in a.shape:
        raise ParseError(path, f"expected a non-empty 2-D float array (N, D), found {a.dtype} with shape "
                               f"{a.shape}", field=key)
    a = a.astype(np.float32) if a.dtype == np.float16 else np.ascontiguousarray(a)
    bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
    if len(bad):
        raise ParseError(path, f"row {int(bad[0])} has NaN or infinite values", field=key)
    a.flags.writeable = False
    return a


def _paths(path: Path, key: str, a: np.ndarray, n: int) -> tuple[str, ...]:
    if a.dtype.kind not in "US" or a.shape != (n,):
        raise ParseError(path, f"expected ({n},) strings, found {a.dtype} with shape {a.shape}", field=key)
    return tuple(s.decode("utf-8", "replace") if isinstance(s, bytes) else str(s) for s in a.tolist())


def _positions(path: Path, key: str, a: np.ndarray, n: int) -> np.ndarray:
    if a.dtype.kind not in "fiu" or a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (2, 3):
        raise ParseError(path, f"expected ({n}, 2) or ({n}, 3) numbers (metres), found {a.dtype} with shape "
                               f"{a.shape}", field=key)
    a = a.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(a).all(axis=1))
    if len(bad):
        raise ParseError(path, f"row {int(bad[0])} has NaN or infinite values", field=key)
    a.flags.writeable = False
    return a
