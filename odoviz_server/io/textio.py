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


#: What a parser with a ``repeated_timestamps`` conf key does with a row whose timestamp equals the
#: previous row's: keep both (evo does), drop the later row, or refuse the file.
REPEAT_POLICIES = ("keep", "drop", "refuse")


def check_time_order(path: Path, data: bytes, times: np.ndarray, policy: str = "refuse", field: str = "timestamp",
                     *, skip_lines: int = 0, comments: str | None = None) -> tuple[np.ndarray | None, int]:
    """Check that ``times`` (N,) never decrease, and apply ``policy`` to rows that repeat a timestamp.

    Compare exact values (pass int64 nanoseconds or microseconds where the file has them).

    Args:
        policy: one of :data:`REPEAT_POLICIES` for a row whose time equals the previous row's.
    Returns:
        (keep, repeats): ``keep`` is None when every row stays, else the (N,) bool mask of the rows
        to keep (``"drop"``: the first row of each run of equal timestamps); ``repeats`` is the
        number of rows whose time equals the previous row's.
    Raises:
        ParseError: at the first row whose time is smaller than the previous row's (always), or at
            the first repeat when ``policy`` is ``"refuse"``.
    """
    step = np.diff(times)
    back = step < 0
    if back.any():
        row = int(np.argmax(back)) + 1
        raise ParseError(path, f"timestamps must increase: {times[row]} follows {times[row - 1]} (time goes back)",
                         line=line_of_row(data, row, skip_lines, comments), field=field)
    same = step == 0
    repeats = int(same.sum())
    if repeats == 0 or policy == "keep":
        return None, repeats
    if policy == "refuse":
        row = int(np.argmax(same)) + 1
        raise ParseError(path, f"timestamps must increase: {times[row]} repeats the previous row's "
                         f"(conf repeated_timestamps = 'refuse'; 'keep' or 'drop' loads the file)",
                         line=line_of_row(data, row, skip_lines, comments), field=field)
    return np.concatenate([[True], ~same]), repeats


def repeat_note(repeats: int, policy: str) -> str:
    """The summary note about ``repeats`` rows with a repeated timestamp under ``policy``."""
    done = "kept (conf repeated_timestamps = 'keep')" if policy == "keep" else \
        "dropped, the first row of each stamp kept (conf repeated_timestamps = 'drop')"
    return f"{repeats} row{'s' if repeats != 1 else ''} repeat the previous row's timestamp: {done}"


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


def _numeric_line(fields: list[str], allowed: set[int], usecols: Sequence[int]) -> bool:
    """Whether ``fields`` has an allowed count and numbers in every used column."""
    return len(fields) in allowed and all(is_number(fields[c]) for c in usecols if c < len(fields))


def _raise_first_bad_line(path: Path, data: bytes, skip_lines: int, allowed: set[int], usecols: Sequence[int],
                          delimiter: str | None, comments: str | None, names: Sequence[str] | None) -> None:
    seen = False
    for number, line in data_lines(_skip(data, skip_lines), comments):
        seen = True
        fields = split_fields(line, delimiter)
        want = " or ".join(str(n) for n in sorted(allowed))
        if delimiter is None and "," in line and not _numeric_line(fields, allowed, usecols):
            # A CSV forced into a whitespace format (e.g. EuRoC's data.csv with --parser tum) reads as
            # one field, or as numbers with commas stuck to them: say what the file is instead.
            raise ParseError(path, f"the file is comma-separated ({len(line.split(','))} fields between commas), "
                             f"but this format has {want} fields separated by whitespace; choose the parser "
                             "of the file's format", line=number + skip_lines)
        if len(fields) not in allowed:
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


def require_complete_last_line(path: Path, data: bytes, *, delimiter: str | None = None, comments: str | None = None,
                               names: Sequence[str] | None = None, window: int = 20) -> None:
    """Raise ParseError when the file looks cut inside its last line (a copy or download that stopped).

    Only a file that does not end with a newline is looked at. Its last data line is compared with up
    to ``window`` data lines above it: fewer fields than all of them have, or a last number written
    with fewer decimals or exponent digits than the same column uses on every one of them (a
    fixed-format writer such as ``%e`` or ``%.6f``), means the last number was cut, e.g.
    ``2.232970e+0`` below lines ending ``...e+00``. Files whose numbers vary in format (``%g``) are
    not judged: a cut there cannot be told from a short number.
    """
    if not data or data.endswith((b"\n", b"\r")) or data[-1:].isspace():
        return
    start = max(len(data) - 65536, 0)  # only the tail is looked at: cheap on any file
    lines = list(data_lines(data[start:], comments))[1 if start else 0:]  # the tail's first line may be partial
    if len(lines) < 2:
        return
    number, last = lines[-1]
    number += data.count(b"\n", 0, start)  # the tail's line numbers count from where it starts
    above = [split_fields(line, delimiter) for _, line in lines[-1 - window:-1]]
    fields = split_fields(last, delimiter)
    counts = {len(f) for f in above}
    if len(counts) == 1 and len(fields) < counts.pop():
        raise ParseError(path, f"the last line has {len(fields)} fields where the lines above have {len(above[-1])}, "
                         "and the file ends without a newline: it looks cut short (truncated)", line=number)
    if not fields:  # nothing left to judge on the last line
        return
    col = len(fields) - 1
    column = [f[col] for f in above if len(f) > col]
    shapes = {_number_shape(value) for value in column}
    if len(shapes) == 1 and _cut_short(_number_shape(fields[col]), next(iter(shapes))):
        field = names[col] if names is not None and col < len(names) else f"column {col + 1}"
        raise ParseError(path, f"the last number {fields[col][:40]!r} is written shorter than this column is on "
                         f"every line above (e.g. {column[-1][:40]!r}), and the file ends without a newline: "
                         "it looks cut short (truncated)", line=number, field=field)


def _cut_short(last: tuple[int, bool, int], column: tuple[int, bool, int]) -> bool:
    """Whether a number of shape ``last`` is what a cut leaves of one written as ``column`` (fewer
    decimals, a lost exponent, fewer exponent digits); a longer number is not a cut."""
    (decimals, has_exponent, exponent_digits), (want_decimals, want_exponent, want_digits) = last, column
    if want_exponent:
        return not has_exponent or decimals < want_decimals or exponent_digits < want_digits
    return not has_exponent and decimals < want_decimals


def _number_shape(text: str) -> tuple[int, bool, int]:
    """(decimals, has an exponent, exponent digits) of a number as written: what a fixed-format
    writer keeps the same on every line."""
    mantissa, _, exponent = text.lower().partition("e")
    decimals = len(mantissa.partition(".")[2]) if "." in mantissa else 0
    return decimals, "e" in text.lower(), len(exponent.lstrip("+-"))


# -- the fastest reader: polars, for clean tables ------------------------------------------------
def fast_numeric_columns(data: bytes, ncols: int, int_cols: Sequence[int], float_cols: Sequence[int], *,
                         skip_lines: int = 0, delimiter: str = ",") -> dict[int, np.ndarray] | None:
    """Columns of a *clean* delimited table read with polars' multi-threaded CSV reader, or None.

    About 2.5x faster than numpy's tokenizer on RobotCar's 20 MB ``ins.csv`` (docs/benchmarks.md);
    the values are the same (both parse decimal text to the nearest float64, integers exactly).
    Nothing here reports errors: None means "not known to be clean" (polars missing, a field that
    is not a number, a ragged or short line, a missing value, NaN or infinity in a float column,
    an integer column that does not increase), and the caller then takes its numpy path, which
    names the file, line and field of whatever is wrong, exactly as before.

    Args:
        data: the text (no BOM), ``skip_lines`` header lines first.
        ncols: fields per line; the last column must be among those read (a short line then
            leaves it missing and is caught).
        int_cols: columns read as exact int64 (the first must increase strictly); float_cols:
            as float64. Other columns are not read, as with numpy's 1-byte text fields.
    Returns:
        column index -> (N,) read-only array, or None.
    """
    wanted = sorted({*int_cols, *float_cols})
    if not wanted or wanted[-1] != ncols - 1:
        return None
    try:
        import polars as pl
    except ImportError:  # an optional speed-up: numpy reads the same tables
        return None
    try:
        # Types are inferred (polars' column names differ between versions, so none are named here)
        # and checked below: the int columns must come out Int64, the float ones Float64 or Int64.
        frame = pl.read_csv(data, has_header=False, skip_rows=skip_lines, separator=delimiter, quote_char=None,
                            columns=wanted)
    except Exception:  # any parse failure: numpy's path finds and names it
        return None
    if frame.height == 0 or frame.width != len(wanted) or any(s.null_count() for s in frame.iter_columns()):
        return None
    out = {}
    for i, series in zip(wanted, frame.iter_columns(), strict=True):
        if (i in int_cols and series.dtype != pl.Int64) or series.dtype not in (pl.Int64, pl.Float64):
            return None
        values = series.to_numpy() if i in int_cols else series.cast(pl.Float64).to_numpy()
        if i in float_cols and not np.isfinite(values).all():
            return None
        values.flags.writeable = False
        out[i] = values
    if int_cols and not (np.diff(out[int_cols[0]]) > 0).all():
        return None
    # polars ignores fields beyond the last column read; a short line leaves the last column
    # missing (refused above), so exactly ncols fields on every line <=> this many delimiters.
    if _count_byte(data, ord(delimiter), _body_start(data, skip_lines)) != frame.height * (ncols - 1):
        return None
    return out


def _body_start(data: bytes, skip_lines: int) -> int:
    """Offset of the first byte after ``skip_lines`` lines."""
    start = 0
    for _ in range(skip_lines):
        end = data.find(b"\n", start)
        start = len(data) if end < 0 else end + 1
    return start


def _count_byte(data: bytes, byte: int, start: int, chunk: int = 1 << 18) -> int:
    """Occurrences of ``byte`` in ``data[start:]``, compared in cache-sized chunks (no 20 MB temporaries)."""
    view = np.frombuffer(data, np.uint8)
    return sum(int(np.count_nonzero(view[i:i + chunk] == byte)) for i in range(start, len(view), chunk))


# -- integers to text, fast ----------------------------------------------------------------------
def decimal_names(values: np.ndarray, prefixes: Sequence[str], suffix: str) -> list[np.ndarray] | None:
    """For each prefix, the (N,) str array ``f"{prefix}{v}{suffix}"`` of the (N,) int64 ``values``
    (read-only), or None unless all values have the same number of digits, 1 to 16.

    The code points are written straight into each array's buffer: the digits once (int64 split
    into 8-digit halves, int32 division into 4-digit groups, one ``np.take`` from a table of
    "0000".."9999"), then per prefix one broadcast row and one block copy. The values equal
    ``np.strings.add(prefix, np.strings.add(values.astype(str), suffix))``, and the dtype is the
    narrowest, ``U{len(prefix) + digits + len(suffix)}``; it takes a fraction of the time
    (RobotCar: three cameras of 35,514 ``<dir>/<µs>.png`` names, docs/benchmarks.md).
    """
    v = np.asarray(values, np.int64)
    if not len(v) or v.min() < 1:
        return None
    width = len(str(int(v[0])))
    if width > 16 or v.min() < 10 ** (width - 1) or v.max() >= 10**width:
        return None
    hi = v // 10**8  # floor_divide by a constant is several times faster in numpy than divmod
    groups = np.empty((len(v), 4), np.int32)
    for k, half in enumerate((hi.astype(np.int32), (v - hi * 10**8).astype(np.int32))):
        upper = half // 10_000
        groups[:, 2 * k] = upper
        groups[:, 2 * k + 1] = half - upper * 10_000
    # np.take rather than fancy indexing: the same gather, several times faster here.
    digits = np.take(_four_digits(), groups.reshape(-1), axis=0).reshape(len(v), 16)[:, 16 - width:]
    out = []
    for prefix in prefixes:
        p = len(prefix)
        codes = np.empty((len(v), p + width + len(suffix)), np.uint32)
        codes[:] = np.frombuffer((prefix + "0" * width + suffix).encode("utf-32-le"), "<u4")
        codes[:, p:p + width] = digits
        names = codes.view(f"<U{codes.shape[1]}").reshape(len(v))
        names.flags.writeable = False
        out.append(names)
    return out


_FOUR_DIGITS: list[np.ndarray] = []


def _four_digits() -> np.ndarray:
    """(10000, 4) uint32 code points of "0000".."9999", built on first use."""
    if not _FOUR_DIGITS:
        _FOUR_DIGITS.append((np.arange(10_000)[:, None] // np.array([1000, 100, 10, 1]) % 10
                             + ord("0")).astype(np.uint32))
    return _FOUR_DIGITS[0]
