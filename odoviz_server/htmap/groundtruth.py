"""Ground-truth loops (docs/htmap_reference.md §4.1): ``loops_*.csv`` (saravanabalagi/htmap_gt_loops) and
HTMap's ``groundtruth_*.mat``, both read into :class:`~odoviz_server.htmap.results.Loops`, whose rows hold the
sorted GT matches j < i of each image i.

CSV: ``#`` comment lines (a bare ``# `` included), the header ``img,index,loops``, then one row per
image ``filename,index,spec``; ``spec`` is empty or ``;``-separated inclusive ranges ``a:b`` or single
indices ``a``. Rows must come in index order 0, 1, …; blank lines are skipped.

MAT: variable ``truth``, N×N, strictly lower-triangular (row i marks earlier images j). The St Lucia
matrix is 21,815² = 476 MB as uint8 (MATLAB ``logical``), zlib-compressed to 1.8 MB in a MAT v5 file.
:func:`read_gt_mat` streams it: it inflates the compressed element in 8 MB pieces and keeps only
the non-zero positions, so the peak stays near 70 MB traced (``scipy.io.loadmat``: about 570 MB).
Layouts the streaming reader does not handle (uncompressed, non-uint8 data, sparse, MAT v7.3) go
to ``scipy.io.loadmat``.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

import numpy as np

from odoviz_server.errors import ParseError
from odoviz_server.htmap.loops import Loops
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles

HEADER = ("img", "index", "loops")
_MI_INT8, _MI_UINT8, _MI_INT32, _MI_UINT32, _MI_MATRIX, _MI_COMPRESSED = 1, 2, 5, 6, 14, 15
_PIECE = 8 << 20  # bytes inflated at a time


class _Fallback(Exception):
    """The streaming MAT reader met a layout it leaves to scipy."""


def read_gt_csv(path: Path, files: ConfinedFiles = UNCONFINED) -> Loops:
    """A ``loops_*.csv`` file → per image the sorted GT matches.

    Raises:
        ParseError with the line: missing or wrong header, a row without three fields, an index out of
        order, a range that is not ``a:b`` / ``a`` integers with a <= b, or a match j >= i or j < 0.
    """
    path = Path(path)
    rows: list[np.ndarray] = []
    header_seen = False
    for number, raw in enumerate(files.read_text(path).splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if not header_seen:
            if tuple(f.strip() for f in line.split(",")) != HEADER:
                raise ParseError(path, f"expected the header 'img,index,loops', found {line[:60]!r}", line=number)
            header_seen = True
            continue
        parts = line.rsplit(",", 2)  # the spec and the index hold no commas; a file name might
        if len(parts) != 3:
            raise ParseError(path, f"expected 3 fields img,index,loops, found {len(parts)}", line=number)
        i = len(rows)
        try:
            index = int(parts[1])
        except ValueError:
            raise ParseError(path, f"not an integer: {parts[1][:40]!r}", line=number, field="index") from None
        if index != i:
            raise ParseError(path, f"expected index {i}, found {index} (rows must be in index order)", line=number,
                             field="index")
        rows.append(_parse_spec(path, parts[2].strip(), i, number))
    if not header_seen:
        raise ParseError(path, "no header 'img,index,loops'")
    if not rows:
        raise ParseError(path, "no data rows after the header")
    counts = np.fromiter((len(r) for r in rows), np.int64, len(rows))
    return Loops(np.concatenate([[0], np.cumsum(counts)]), np.concatenate(rows))


def _parse_spec(path: Path, spec: str, i: int, number: int) -> np.ndarray:
    """``'a:b;c'`` (inclusive ranges) of row ``i`` → sorted unique (K,) int64 matches."""
    if not spec:
        return np.zeros(0, np.int64)
    parts = []
    for item in spec.split(";"):
        ends = item.split(":")
        try:
            if len(ends) > 2:
                raise ValueError
            a, b = int(ends[0]), int(ends[-1])
        except ValueError:
            raise ParseError(path, f"range must be 'a:b' or 'a' with integers, found {item[:40]!r}", line=number,
                             field="loops") from None
        if a > b:
            raise ParseError(path, f"range {item!r} runs backwards", line=number, field="loops")
        if a < 0 or b >= i:
            raise ParseError(path, f"image {i} matches {item!r}; GT matches must be earlier images (0 <= j < i)",
                             line=number, field="loops")
        parts.append(np.arange(a, b + 1, dtype=np.int64))
    out = np.concatenate(parts)
    return out if len(parts) == 1 else np.unique(out)


def read_gt_mat(path: Path, variable: str = "truth", files: ConfinedFiles = UNCONFINED) -> Loops:
    """An HTMap ``groundtruth_*.mat`` → per image the sorted GT matches (any non-zero entry is a match).

    Raises:
        ParseError: not a MAT file, no such variable, not a square 2-D matrix, or an entry on or above
            the diagonal (the matrix must be strictly lower-triangular).
    """
    path = Path(path)
    try:
        with files.open_bytes(path) as f:
            found = _stream_mat(path, f, variable)
    except _Fallback:
        with files.open_bytes(path) as f:
            found = _scipy_mat(path, f, variable)
    except (zlib.error, struct.error, EOFError) as e:
        raise ParseError(path, f"corrupt MAT file ({e})") from None
    n, rows, cols = found
    return _to_loops(path, n, rows, cols)


def read_ground_truth(path: Path, files: ConfinedFiles = UNCONFINED) -> Loops:
    """``.csv`` → :func:`read_gt_csv`, ``.mat`` → :func:`read_gt_mat`."""
    readers: dict[str, Callable[[Path, ConfinedFiles], Loops]] = {
        ".csv": read_gt_csv, ".mat": lambda p, f: read_gt_mat(p, files=f)}
    path = Path(path)
    reader = readers.get(path.suffix.lower())
    if reader is None:
        raise ParseError(path, "ground truth must be a loops_*.csv or a groundtruth_*.mat file")
    return reader(path, files)


def _to_loops(path: Path, n: int, rows: np.ndarray, cols: np.ndarray) -> Loops:
    """Non-zero (row, col) positions of an N×N matrix → Loops, rows sorted by column."""
    upper = cols >= rows
    if upper.any():
        k = int(np.argmax(upper))
        raise ParseError(path, f"entry ({rows[k]}, {cols[k]}) is set on or above the diagonal; the matrix must "
                         "be strictly lower-triangular (row i marks earlier images j < i)")
    order = np.lexsort((cols, rows))
    counts = np.bincount(rows, minlength=n)
    return Loops(np.concatenate([[0], np.cumsum(counts)]), cols[order])


def _scipy_mat(path: Path, f: BinaryIO, variable: str) -> tuple[int, np.ndarray, np.ndarray]:
    import scipy.io
    import scipy.sparse

    try:
        m = scipy.io.loadmat(f, variable_names=[variable])[variable]
    except KeyError:
        raise ParseError(path, f"no variable {variable!r}", field=variable) from None
    except (ValueError, TypeError, NotImplementedError, OSError) as e:
        raise ParseError(path, f"not a readable MAT file ({e})") from None
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ParseError(path, f"{variable} must be a square matrix, found shape {m.shape}", field=variable)
    if scipy.sparse.issparse(m):
        coo = scipy.sparse.coo_matrix(m)
        keep = coo.data != 0
        return m.shape[0], coo.row[keep].astype(np.int64), coo.col[keep].astype(np.int64)
    rows, cols = np.nonzero(np.asarray(m))
    return m.shape[0], rows.astype(np.int64), cols.astype(np.int64)


class _Inflate:
    """``read(n)`` over a zlib stream of ``size`` compressed bytes of ``f``, inflating as needed."""

    def __init__(self, f: BinaryIO, size: int) -> None:
        self.f, self.left, self.z, self.buf = f, size, zlib.decompressobj(), b""

    def read(self, n: int) -> bytes:
        parts, have = [self.buf], len(self.buf)
        while have < n:
            if self.z.unconsumed_tail:
                chunk = self.z.decompress(self.z.unconsumed_tail, _PIECE)
            elif self.left > 0:
                data = self.f.read(min(self.left, 1 << 20))
                self.left -= len(data)
                if not data:
                    raise EOFError("compressed element ends early")
                chunk = self.z.decompress(data, _PIECE)
            else:
                raise EOFError("compressed element ends early")
            parts.append(chunk)
            have += len(chunk)
        joined = b"".join(parts)
        self.buf = joined[n:]
        return joined[:n]


def _stream_mat(path: Path, f: BinaryIO, variable: str) -> tuple[int, np.ndarray, np.ndarray]:
    head = f.read(128)
    if len(head) < 128 or not head.startswith(b"MATLAB"):
        raise ParseError(path, "not a MAT file (no 'MATLAB' header)")
    if head[124:126] != b"\x00\x01" or head[126:128] != b"IM":
        raise _Fallback  # big-endian or v7.3 (HDF5)
    while tag := f.read(8):
        kind, size = struct.unpack("<II", tag)
        if kind != _MI_COMPRESSED:
            raise _Fallback
        src = _Inflate(f, size)
        kind, _ = struct.unpack("<II", src.read(8))
        if kind != _MI_MATRIX:
            raise _Fallback
        found = _matrix(path, src, variable)
        if found is not None:
            return found
        f.seek(src.left, 1)  # another variable: skip the rest of its compressed bytes
    raise ParseError(path, f"no variable {variable!r}", field=variable)


def _element(src: _Inflate) -> tuple[int, bytes]:
    """One sub-element of a matrix (type, payload), small-element format included, padding skipped."""
    kind, size = struct.unpack("<II", src.read(8))
    if kind >> 16:  # small element: size in the upper half, payload in the next 4 bytes
        return kind & 0xFFFF, src.read(4)[:kind >> 16]
    data = src.read(size)
    src.read(-size % 8)
    return kind, data


def _matrix(path: Path, src: _Inflate, variable: str) -> tuple[int, np.ndarray, np.ndarray] | None:
    """The non-zero positions of the matrix ``variable`` (None if this element is another variable)."""
    _, flags = _element(src)
    _, dims = _element(src)
    _, name = _element(src)
    if name.decode("latin-1") != variable:
        return None
    shape = struct.unpack(f"<{len(dims) // 4}i", dims)
    if (flags[0] & 0xFF) == 5:  # mxSPARSE_CLASS
        raise _Fallback
    if len(shape) != 2 or shape[0] != shape[1]:
        raise ParseError(path, f"{variable} must be a square matrix, found shape {shape}", field=variable)
    kind, size = struct.unpack("<II", src.read(8))
    n = shape[0]
    if kind >> 16 or kind not in (_MI_UINT8, _MI_INT8) or size != n * n:
        raise _Fallback
    rows, cols, done = [], [], 0
    while done < size:
        piece = np.frombuffer(src.read(min(_PIECE, size - done)), np.uint8)
        hit = _nonzero(piece) + done  # column-major linear positions
        rows.append(hit % n)
        cols.append(hit // n)
        done += len(piece)
    return n, np.concatenate(rows), np.concatenate(cols)


def _nonzero(piece: np.ndarray) -> np.ndarray:
    """(K,) int64 positions of the non-zero bytes of ``piece``: a GT matrix is almost all zeros, so
    look at 8-byte words first (8× fewer elements than ``flatnonzero`` on the bytes)."""
    whole = len(piece) // 8 * 8
    words = np.flatnonzero(piece[:whole].view(np.uint64))
    inner = piece[:whole].reshape(-1, 8)[words]
    r, c = np.nonzero(inner)
    hits = words[r].astype(np.int64) * 8 + c
    tail = np.flatnonzero(piece[whole:]).astype(np.int64) + whole
    return np.concatenate([hits, tail])
