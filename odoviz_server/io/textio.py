"""Reading text tables fast, and failing with the file, line and reason when they are malformed.

The fast path hands the whole text to numpy's C tokenizer; only when that fails (or a check on the
parsed numbers fails) is the text walked line by line in Python to name the first bad line exactly.
Line numbers are 1-based and count every physical line of the file.
"""

from __future__ import annotations

import io
import warnings
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from odoviz_server.errors import ParseError

BOM = b"\xef\xbb\xbf"


def read_bytes(path: Path) -> bytes:
    """The file's bytes without a UTF-8 BOM; raises ParseError if empty, binary or not UTF-8 text.

    Tables are parsed from bytes (numpy's tokenizer reads them directly); :func:`read_text` decodes.
    """
    with open(path, "rb") as f:
        return checked_text(path, f.read())


def checked_text(path: Path | str, raw: bytes) -> bytes:
    """``raw`` (the bytes of ``path``) without a UTF-8 BOM; ParseError if empty, binary or not UTF-8.

    Shared by :func:`read_bytes` and :meth:`odoviz_server.io.confined.ConfinedFiles.read_text_bytes`.
    """
    if raw.startswith(BOM):
        raw = raw[len(BOM):]
    if not raw or raw.isspace():  # isspace() scans without copying: strip() copied every big file
        raise ParseError(path, "file is empty")
    nul = raw.find(b"\x00")
    if nul >= 0:
        raise ParseError(path, "binary data (NUL byte), not a text file", line=raw.count(b"\n", 0, nul) + 1)
    if not raw.isascii():
        try:
            raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ParseError(path, "not UTF-8 text", line=raw.count(b"\n", 0, e.start) + 1) from None
    return raw


def read_text(path: Path) -> str:
    """The file decoded as UTF-8 without a BOM (same checks as :func:`read_bytes`)."""
    return read_bytes(path).decode("utf-8")


def read_head(path: Path, size: int = 4096) -> str:
    """The first ``size`` bytes as text, for content sniffing; never raises on binary data."""
    with open(path, "rb") as f:
        raw = f.read(size)
    if raw.startswith(BOM):
        raw = raw[len(BOM):]
    return raw.decode("utf-8", errors="replace")


def data_lines(data: bytes | str, comments: str | None = None) -> Iterator[tuple[int, str]]:
    """(line number, stripped line) of every line that is neither blank nor a comment."""
    text = data.decode("utf-8", errors="replace") if isinstance(data, bytes) else data
    for number, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if line and not (comments and line.startswith(comments)):
            yield number, line


def is_number(text: str) -> bool:
    """Whether ``text`` reads as a float (``nan`` and ``inf`` included), for sniffers and validators."""
    try:
        float(text)
    except ValueError:
        return False
    return True


def split_fields(line: str, delimiter: str | None) -> list[str]:
    """Fields of one line; ``delimiter=None`` splits on any run of whitespace."""
    return line.split() if delimiter is None else [f.strip() for f in line.split(delimiter)]


def load_table(path: Path, data: bytes, ncols: int | Sequence[int], usecols: Sequence[int], *,
               delimiter: str | None = None, skip_lines: int = 0, comments: str | None = None,
               names: Sequence[str] | None = None) -> np.ndarray:
    """Parse the numeric columns ``usecols`` of a delimited table into a float64 array.

    Args:
        path: the file (for error messages).
        data: its bytes (see :func:`read_bytes`).
        ncols: the number of fields every data line must have (or the allowed numbers).
        usecols: the columns to convert to float64; other columns may hold text.
        delimiter: field separator; None means any whitespace.
        skip_lines: leading physical lines to skip (a header).
        comments: prefix of comment lines, if the format has them.
        names: column names for error messages (indexed like the fields).
    Returns:
        (rows, len(usecols)) float64 array, one row per data line.
    Raises:
        ParseError naming the first line with a wrong field count or a non-numeric field.
    """
    allowed = {ncols} if isinstance(ncols, int) else set(ncols)
    body = _skip(data, skip_lines)
    # When every column is used, numpy itself rejects ragged lines, so the Python count check is not needed.
    whole = len(allowed) == 1 and sorted(usecols) == list(range(min(allowed)))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            arr = np.loadtxt(io.BytesIO(body), delimiter=delimiter, usecols=None if whole else tuple(usecols),
                             comments=comments, dtype=np.float64, ndmin=2, encoding="utf-8")
    except ValueError:
        arr = None
    if arr is not None and whole:
        arr = arr[:, list(usecols)] if arr.shape[1] == min(allowed) else None
    if arr is not None and (whole or _field_count_ok(body, len(arr), allowed, max(usecols), delimiter, comments)):
        if arr.shape[0] == 0:
            raise ParseError(path, "no data lines")
        return arr
    _raise_first_bad_line(path, data, skip_lines, allowed, usecols, delimiter, comments, names)
    raise ParseError(path, "could not parse the table")  # unreachable unless numpy and Python disagree


def line_of_row(data: bytes, row: int, skip_lines: int = 0, comments: str | None = None) -> int:
    """Physical line number of data row ``row`` (0-based) as :func:`load_table` counted rows."""
    for i, (number, _) in enumerate(data_lines(_skip(data, skip_lines), comments)):
        if i == row:
            return number + skip_lines
    return -1


def require_finite(path: Path, data: bytes, values: np.ndarray, field: str, *, skip_lines: int = 0,
                   comments: str | None = None) -> None:
    """Raise ParseError at the first row where ``values`` (rows, ...) holds NaN or infinity."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise ParseError(path, "not a finite number (NaN or inf)", line=line_of_row(data, row, skip_lines, comments),
                         field=field)


def require_increasing(path: Path, data: bytes, times: np.ndarray, field: str = "timestamp", *,
                       skip_lines: int = 0, comments: str | None = None) -> None:
    """Raise ParseError at the first row whose time is not greater than the previous row's."""
    bad = np.diff(times) <= 0
    if bad.any():
        row = int(np.argmax(bad)) + 1
        raise ParseError(path, f"timestamps must increase: {times[row]} follows {times[row - 1]}",
                         line=line_of_row(data, row, skip_lines, comments), field=field)


def _skip(data: bytes, skip_lines: int) -> bytes:
    start = 0
    for _ in range(skip_lines):
        start = data.find(b"\n", start) + 1
        if start == 0:
            return b""
    return data[start:] if start else data


def _field_count_ok(body: bytes, rows: int, allowed: set[int], last_used: int, delimiter: str | None,
                    comments: str | None) -> bool:
    """Check that numpy did not silently accept ragged lines (with usecols it ignores extra columns, and
    missing ones when they are not used)."""
    if delimiter is not None and len(allowed) == 1 and not comments:
        (want,) = allowed
        if last_used == want - 1:
            # numpy rejects a line that lacks the last column, so no line is short; then any long
            # line shows up in the total number of delimiters (blank lines hold none).
            return body.count(delimiter.encode()) == (want - 1) * rows
    return all(len(split_fields(line, delimiter)) in allowed for _, line in data_lines(body, comments))


def _raise_first_bad_line(path: Path, data: bytes, skip_lines: int, allowed: set[int], usecols: Sequence[int],
                          delimiter: str | None, comments: str | None, names: Sequence[str] | None) -> None:
    seen = False
    for number, line in data_lines(_skip(data, skip_lines), comments):
        seen = True
        fields = split_fields(line, delimiter)
        if len(fields) not in allowed:
            want = " or ".join(str(n) for n in sorted(allowed))
            raise ParseError(path, f"expected {want} fields, found {len(fields)}", line=number + skip_lines)
        for col in usecols:
            try:
                float(fields[col])
            except ValueError:
                field = names[col] if names is not None and col < len(names) else f"column {col + 1}"
                raise ParseError(path, f"not a number: {fields[col][:40]!r}", line=number + skip_lines,
                                 field=field) from None
    if not seen:
        raise ParseError(path, "no data lines")
