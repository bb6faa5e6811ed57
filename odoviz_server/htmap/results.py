"""HTMap's result files (docs/htmap_reference.md §2): readers and byte-exact writers, never building N×N.

Files are ``htmap_<kind>_<inliers>.txt``. Lines end in ``\\n``; a missing newline after the last line
is accepted (editors strip it) and a ``\\r`` before ``\\n`` is dropped, but writers always write ``\\n``.
Numbers are written like C++ ``ostream`` defaults: integers in decimal, doubles with ``'%g'``.

Loops files come in three forms, told apart by content (:func:`read_loops`):

* **dense**: N lines of N fields, each ``0\\t`` or ``1\\t`` (about 2·N² bytes, streamed in chunks);
* **sparse**: per line, ``j\\t`` for each loop j of that image (``\\n`` alone when none);
* **processed**: per line, the loops joined by ``\\t`` without a trailing tab (empty when none).

Image 0 can never close a loop (loops point back, j < i), so in the sparse and processed forms the
first line is always empty, while a dense line never is: **a non-empty first line means dense**.
The other two differ by the trailing tab; a file of empty lines only (no loop at all) reads the same
either way and takes its form from its name. Every token is parsed as an integer (never with
numpy's ``astype(bool)``, which flags ``'0'`` as True on NumPy ≥ 2: the "converter trap" of
docs/htmap_reference.md §2).
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, NoReturn

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap.loops import Loops
from odoviz_server.io.atomic import atomic_file
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles

KINDS = ("img2loc", "loops", "loops_processed", "lc", "dtimes", "prior", "likelihood", "posterior")
FILE_RE = re.compile(r"^htmap_(img2loc|loops_processed|loops|lc|dtimes|prior|likelihood|posterior)_(\d+)\.txt$")
EMPTY_KINDS = ("prior", "likelihood", "posterior")  # written as 0 bytes by the C++ (writers commented out)
TIMES_FIELDS = {"lc": (0, 4, 5), "dtimes": (3,)}
_CHUNK_BYTES = 16 << 20  # dense rows are read and written in chunks of about this size


def _lines(f: BinaryIO) -> Iterator[tuple[int, bytes]]:
    """(1-based number, content without ``\\n`` / ``\\r\\n``) of every line; a last line without
    newline counts."""
    for number, line in enumerate(f, start=1):
        yield number, line.rstrip(b"\n").removesuffix(b"\r")


_INT = re.compile(rb"-?[0-9]+")


def _int(path: Path, token: bytes, number: int, what: str) -> int:
    """A plain decimal integer as HTMap writes it (Python's ``int`` alone would also take ``' 3'``,
    ``'+3'`` and ``'3_0'``)."""
    if not _INT.fullmatch(token):
        raise ParseError(path, f"not an integer: {token[:40].decode('utf-8', 'replace')!r}", line=number,
                         field=what)
    return int(token)


def _check_count(path: Path, lines: int, expected: int | None) -> None:
    if lines == 0:
        raise ParseError(path, "file is empty")
    if expected is not None and lines != expected:
        raise ParseError(path, f"{lines} lines (one per image), but the trajectory has {expected} sampled poses")


def read_img2loc(path: Path, expected_images: int | None = None, files: ConfinedFiles = UNCONFINED) -> np.ndarray:
    """``htmap_img2loc_N.txt`` (``i\\tloc`` per line, i = 0, 1, … in order) → (N,) int32 location ids.

    Raises:
        ParseError: empty file, a line without exactly two tab-separated integers, an image index out of
            order, a negative location, or a line count other than ``expected_images``.
    """
    path = Path(path)
    locs: list[int] = []
    with files.open_bytes(path) as f:
        for number, line in _lines(f):
            parts = line.split(b"\t")
            if len(parts) != 2:
                raise ParseError(path, f"expected 'image<TAB>location', found {len(parts)} fields", line=number)
            image, loc = _int(path, parts[0], number, "image"), _int(path, parts[1], number, "location")
            if image != number - 1:
                raise ParseError(path, f"expected image {number - 1}, found {image} (lines must be in image "
                                 "order from 0)", line=number, field="image")
            if loc < 0:
                raise ParseError(path, f"negative location {loc}", line=number, field="location")
            locs.append(loc)
    _check_count(path, len(locs), expected_images)
    return np.array(locs, np.int32)


def read_loops(path: Path, expected_images: int | None = None,
               files: ConfinedFiles = UNCONFINED) -> tuple[Loops, str]:
    """Any ``htmap_loops_*`` file → (loops, form), form ∈ {'dense', 'sparse', 'processed'}.

    The form is detected from the content (module docstring). A dense file is streamed in chunks of
    about 16 MB, so a 21,815-image one (0.95 GB) never sits in memory whole.

    Raises:
        ParseError naming the line: non-integer tokens, a dense line of the wrong length or with a
        token other than 0/1, a loop j >= i or j < 0, mixed sparse/processed lines, an empty file, or a
        line count other than ``expected_images`` (or, for dense, than its own row length).
    """
    path = Path(path)
    with files.open_bytes(path) as f:
        first = f.readline()
        f.seek(0)
        if first.strip(b"\r\n"):
            loops = _read_dense(path, f, first)
            form = "dense"
        else:
            loops, form = _read_ragged(path, f)
    _check_count(path, loops.n_images, expected_images)
    return loops, form


def _read_ragged(path: Path, f: BinaryIO) -> tuple[Loops, str]:
    counts: list[int] = []
    flat: list[int] = []
    trailing: bool | None = None  # True = sparse (j\t per loop), False = processed (tab-joined)
    for number, line in _lines(f):
        if not line:
            counts.append(0)
            continue
        has_tab = line.endswith(b"\t")
        if trailing is None:
            trailing = has_tab
        elif has_tab != trailing:
            raise ParseError(path, "mixes sparse lines ('j<TAB>' per loop) with processed ones (tab-joined, no "
                             "trailing tab)", line=number)
        tokens = line[:-1].split(b"\t") if has_tab else line.split(b"\t")
        for token in tokens:
            j = _int(path, token, number, "loop")
            if not 0 <= j < number - 1:
                raise ParseError(path, f"image {number - 1} loops to {j}; loops must point back (0 <= j < i)",
                                 line=number, field="loop")
            flat.append(j)
        counts.append(len(tokens))
    if trailing is None:  # only empty lines: no loop at all, the name tells the form
        trailing = "processed" not in path.name
    loops = Loops(np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]), np.array(flat, np.int64))
    return loops, "sparse" if trailing else "processed"


def _read_dense(path: Path, f: BinaryIO, first: bytes) -> Loops:
    """Stream fixed-size rows of ``2n + 1`` bytes (``+ 1`` with CRLF), checked byte-wise in numpy; a chunk
    that fails is re-read line by line to name the first bad line exactly."""
    newline = b"\r\n" if first.endswith(b"\r\n") else b"\n"
    n = first.count(b"\t")
    rec = 2 * n + len(newline)
    per_chunk = max(1, _CHUNK_BYTES // max(rec, 1))
    queries, matches = [], []
    row = 0
    while buf := f.read(per_chunk * rec):
        if len(buf) % rec == rec - len(newline) and not buf.endswith(b"\n"):
            buf += newline  # the last line lacks its newline
        k = len(buf) // rec
        a = np.frombuffer(buf, np.uint8).reshape(k, rec) if n and len(buf) % rec == 0 else None
        if a is None or not ((a[:, 1:2 * n:2] == 9).all() and ((a[:, 0:2 * n:2] | 1) == 49).all()
                             and (a[:, 2 * n:] == np.frombuffer(newline, np.uint8)).all()):
            _dense_error(path, buf + f.readline(), n, row)  # complete the line the chunk cut
        r, c = np.nonzero(a[:, 0:2 * n:2] == 49)  # ord('1')
        r += row
        back = c >= r
        if back.any():
            k0 = int(np.argmax(back))
            raise ParseError(path, f"image {r[k0]} loops to {c[k0]}; loops must point back (0 <= j < i)",
                             line=int(r[k0]) + 1, field="loop")
        queries.append(r)
        matches.append(c)
        row += k
    if row != n:
        raise ParseError(path, f"dense loop matrix: rows have {n} fields but the file has {row} lines")
    return Loops.from_pairs(np.concatenate(queries), np.concatenate(matches), n)


def _dense_error(path: Path, buf: bytes, n: int, row: int) -> NoReturn:
    """Raise the ParseError for the first bad dense line in ``buf`` (whose first line is row ``row``)."""
    lines = buf.split(b"\n")
    for k, line in enumerate(lines[:-1] if buf.endswith(b"\n") else lines):
        number = row + k + 1
        line = line.removesuffix(b"\r")
        if not line:
            raise ParseError(path, "empty line in a dense loop matrix (a dense line has a 0/1 field per image)",
                             line=number)
        if not line.endswith(b"\t"):
            raise ParseError(path, "dense loop line must end with a tab (each field is '0<TAB>' or "
                             "'1<TAB>'); a non-empty first line marks the dense form", line=number)
        tokens = line[:-1].split(b"\t")
        for token in tokens:
            if token not in (b"0", b"1"):
                _int(path, token, number, "loop flag")
                raise ParseError(path, f"dense loop field must be 0 or 1, found {token.decode()!r}", line=number,
                                 field="loop flag")
        if len(tokens) != n:
            raise ParseError(path, f"dense loop line has {len(tokens)} fields, expected {n} (the first line's)",
                             line=number)
    raise ParseError(path, "malformed dense loop matrix", line=row + 1)


def read_times(path: Path, kind: str, expected_images: int | None = None,
               files: ConfinedFiles = UNCONFINED) -> list[tuple[float, ...]]:
    """``htmap_lc_N.txt`` or ``htmap_dtimes_N.txt`` → one tuple of seconds per line.

    ``lc`` lines hold 0, 4 or 5 fields (filter empty / small / full) and, after a batch sweep, k·N
    lines (docs/htmap_reference.md §1.9 B4), so the count must be a multiple of ``expected_images``;
    ``dtimes`` lines hold 3 fields, in thread-completion order rather than image order (B5). Every field ends in a tab.
    """
    if kind not in TIMES_FIELDS:
        raise ConfError(f"times kind must be one of {sorted(TIMES_FIELDS)}, got {kind!r}")
    path = Path(path)
    rows: list[tuple[float, ...]] = []
    with files.open_bytes(path) as f:
        for number, line in _lines(f):
            if line and not line.endswith(b"\t"):
                raise ParseError(path, "each time must be followed by a tab", line=number)
            tokens = line[:-1].split(b"\t") if line else []
            if len(tokens) not in TIMES_FIELDS[kind]:
                raise ParseError(path, f"expected {' or '.join(map(str, TIMES_FIELDS[kind]))} fields, found "
                                 f"{len(tokens)}", line=number)
            try:
                rows.append(tuple(float(t) for t in tokens))
            except ValueError:
                raise ParseError(path, f"not a number in {line[:60].decode('utf-8', 'replace')!r}",
                                 line=number) from None
    if not rows:
        raise ParseError(path, "file is empty")
    if expected_images is not None and (len(rows) % expected_images if kind == "lc" else len(rows) != expected_images):
        raise ParseError(path, f"{len(rows)} lines, but the trajectory has {expected_images} sampled poses")
    return rows


@dataclass(frozen=True)
class ResultSet:
    """The files of one run in a folder: ``files[kind]`` for the kinds present (see :data:`KINDS`)."""

    inliers: int
    files: dict[str, Path] = field(default_factory=dict)

    @property
    def loops_file(self) -> Path | None:
        """The loops file :func:`load_result` reads: processed if present, else the dense/sparse one."""
        return self.files.get("loops_processed") or self.files.get("loops")

    @property
    def loadable(self) -> bool:
        return "img2loc" in self.files and self.loops_file is not None


def find_result_sets(folder: Path, files: ConfinedFiles | None = None) -> dict[int, ResultSet]:
    """Group ``folder``'s ``htmap_<kind>_<N>.txt`` files by N (ascending); other files are ignored.

    Args:
        files: the opener (default: one confined to ``folder`` itself; pass the data root's so that
            result files linked from elsewhere in the data root are accepted).
    Raises:
        NotFoundError: not a folder. PathError: a result file is a symlink leading outside ``files``.
    """
    folder = Path(folder)
    files = folder_files(folder, files)
    if not files.is_dir(folder):
        raise NotFoundError(f"not a folder: {folder}")
    found: dict[int, dict[str, Path]] = {}
    for p in files.iterdir(folder):
        m = FILE_RE.match(p.name)
        if m and files.is_file(p):
            found.setdefault(int(m.group(2)), {})[m.group(1)] = p
    return {n: ResultSet(n, found[n]) for n in sorted(found)}


def folder_files(folder: Path, files: ConfinedFiles | None) -> ConfinedFiles:
    """``files``, or when None an opener confined to ``folder`` (the strictest that still reads it)."""
    return files if files is not None else ConfinedFiles(folder, label=f"the folder {Path(folder).name}/")


@dataclass(frozen=True, eq=False)
class HTMapResult:
    """One loaded run: ``img2loc`` (N,) int32 read-only, ``loops``, the inliers N of the file names, the
    files read and the loops file's form."""

    img2loc: np.ndarray
    loops: Loops
    inliers: int
    files: tuple[Path, ...]
    loops_form: str

    @property
    def n_images(self) -> int:
        return len(self.img2loc)


def load_result(folder: Path, inliers: int | None = None, expected_images: int | None = None,
                files: ConfinedFiles | None = None) -> HTMapResult:
    """Load ``img2loc`` and the loops (processed preferred over dense/sparse) of one run in ``folder``.

    Args:
        inliers: which run (the N of the names); may be left out when the folder holds only one.
        expected_images: the trajectory's sampled pose count, checked against both files.
        files: the opener (see :func:`find_result_sets`).
    """
    files = folder_files(folder, files)
    sets = {n: s for n, s in find_result_sets(folder, files).items() if s.loadable}
    if not sets:
        raise NotFoundError(f"{folder}: no htmap_img2loc_N.txt with an htmap_loops[_processed]_N.txt")
    if inliers is None and len(sets) > 1:
        raise ConfError(f"{folder} holds several runs (inliers {sorted(sets)}): choose one")
    if inliers is not None and inliers not in sets:
        raise NotFoundError(f"{folder}: no loadable run with inliers {inliers} (found {sorted(sets)})")
    chosen = sets[inliers if inliers is not None else next(iter(sets))]
    img_file = chosen.files["img2loc"]
    loops_file = chosen.files.get("loops_processed") or chosen.files["loops"]
    img2loc = read_img2loc(img_file, expected_images, files)
    img2loc.flags.writeable = False
    loops, form = read_loops(loops_file, files=files)
    if loops.n_images != len(img2loc):
        raise ParseError(loops_file, f"{loops.n_images} images, but {img_file.name} has {len(img2loc)}")
    return HTMapResult(img2loc, loops, chosen.inliers, (img_file, loops_file), form)


def result_path(folder: Path, kind: str, inliers: int) -> Path:
    if kind not in KINDS:
        raise ConfError(f"unknown HTMap result kind {kind!r} (known: {', '.join(KINDS)})")
    return Path(folder) / f"htmap_{kind}_{int(inliers)}.txt"


def write_img2loc(path: Path, img2loc: np.ndarray) -> None:
    """``f"{i}\\t{loc}\\n"`` per image, atomically."""
    body = "".join(f"{i}\t{loc}\n" for i, loc in enumerate(np.asarray(img2loc).tolist()))
    with atomic_file(Path(path)) as f:
        f.write(body.encode())


def write_loops(path: Path, loops: Loops, form: str) -> None:
    """Write ``loops`` as ``form`` ('dense', 'sparse' or 'processed'), atomically; dense rows are built
    in chunks of about 16 MB from a ``0\\t`` template, never as an N×N matrix."""
    if form not in ("dense", "sparse", "processed"):
        raise ConfError(f"loops form must be 'dense', 'sparse' or 'processed', got {form!r}")
    with atomic_file(Path(path)) as f:
        if form != "dense":
            end = "\t" if form == "sparse" else ""
            f.write("".join("\t".join(map(str, r)) + (end if r else "") + "\n" for r in loops.rows()).encode())
            return
        n = loops.n_images
        template = np.frombuffer(b"0\t" * n + b"\n", np.uint8)
        per_chunk = max(1, _CHUNK_BYTES // len(template))
        query = loops.query
        for start in range(0, n, per_chunk):
            stop = min(n, start + per_chunk)
            block = np.tile(template, (stop - start, 1))
            a, b = loops.indptr[start], loops.indptr[stop]
            block[query[a:b] - start, 2 * loops.indices[a:b]] = 49  # ord('1')
            f.write(block.tobytes())


def write_times(path: Path, rows: Sequence[Sequence[float]]) -> None:
    """One line per row, each time as ``'%g'`` followed by a tab (C++ ``ostream`` defaults), atomically."""
    with atomic_file(Path(path)) as f:
        f.write("".join("".join(f"{t:g}\t" for t in r) + "\n" for r in rows).encode())


def write_results(folder: Path, inliers: int, img2loc: np.ndarray, loops: Loops, *, loops_format: str = "sparse",
                  also_processed: bool = True, lc_times: Sequence[Sequence[float]] | None = None,
                  dtimes: Sequence[Sequence[float]] | None = None, empty_matrices: bool = True) -> dict[str, Path]:
    """Write a run the way HTMap's ``Statistics::writeResults`` does (plus the fork's processed file).

    Args:
        folder: the results folder (created if missing); files are ``htmap_<kind>_<inliers>.txt``.
        img2loc: (N,) location id per image; ``loops`` must cover the same N images.
        loops_format: 'dense' (upstream until 2020, the OdoViz example) or 'sparse' (current masters).
        also_processed: also write ``htmap_loops_processed_<inliers>.txt`` (what the viewer reads).
        lc_times, dtimes: timing rows, written when given.
        empty_matrices: write the 0-byte prior/likelihood/posterior files, as the C++ does.
    Returns:
        kind → path of every file written.
    """
    if loops_format not in ("dense", "sparse"):
        raise ConfError(f"loops_format must be 'dense' or 'sparse', got {loops_format!r}")
    if len(img2loc) != loops.n_images:
        raise ConfError(f"img2loc has {len(img2loc)} images but the loops cover {loops.n_images}")
    out = {kind: result_path(folder, kind, inliers) for kind in KINDS}
    write_img2loc(out["img2loc"], img2loc)
    write_loops(out["loops"], loops, loops_format)
    written = ["img2loc", "loops"]
    if also_processed:
        write_loops(out["loops_processed"], loops, "processed")
        written.append("loops_processed")
    for kind, rows in (("lc", lc_times), ("dtimes", dtimes)):
        if rows is not None:
            write_times(out[kind], rows)
            written.append(kind)
    if empty_matrices:
        for kind in EMPTY_KINDS:
            with atomic_file(out[kind]):
                pass
            written.append(kind)
    return {kind: out[kind] for kind in written}
