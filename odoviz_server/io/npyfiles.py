"""Reading ``.npy``/``.npz`` files safely: never unpickling, and every failure a typed error naming
the file (and the array)."""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import NotFoundError, ParseError

#: Errors numpy/zipfile raise on a truncated, corrupt or pickled .npy/.npz.
NPY_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def open_npy(path: Path) -> Any:
    """``np.load`` without pickles: an NpzFile or an ndarray; NotFoundError/ParseError otherwise."""
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise NotFoundError(f"no such file: {path}") from None
    except NPY_ERRORS as e:
        raise ParseError(path, f"not a readable .npy/.npz file ({e})") from None


def read_member(path: Path, z: Any, key: str) -> np.ndarray:
    """Array ``key`` of the open npz ``z`` of ``path``; ParseError if it cannot be read."""
    try:
        return np.asarray(z[key])
    except NPY_ERRORS as e:
        raise ParseError(path, f"unreadable array, truncated or corrupt ({e})", field=key) from None
