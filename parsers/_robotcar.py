"""Shared logic of the Oxford RobotCar parsers (INS, GPS, VO): table reading, image timestamps,
interpolation of INS/GPS records at image times, origin handling, conf checks and image paths.

The leading underscore keeps the registry from loading this module as a plugin.

Layout of a run (docs/datasets.md): ``<run>/gps/ins.csv``, ``<run>/gps/gps.csv``, ``<run>/vo/vo.csv``,
``<run>/stereo.timestamps`` and ``<run>/mono_*.timestamps`` (lines ``<µs> <chunk>``), images under
``<run>/stereo/{centre,left,right}/<µs>.png`` and ``<run>/mono_{left,right,rear}/<µs>.png`` (Bayer raw;
a pre-rectified ``.jpg`` of the same name is used where it exists instead).
"""

from __future__ import annotations

import io
import math
import re
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.textio import data_lines, line_of_row, require_increasing
from odoviz_server.model.geo import lla_to_enu
from odoviz_server.model.interpolate import Bracket, bracket, heading_at, lerp, next_rows
from odoviz_server.model.parser_base import Offsets, Parser, Progress, SamplingDefaults
from odoviz_server.model.rotations import euler_zyx_to_wxyz, euler_zyx_to_wxyz_rows, slerp_rows
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta

DATASET = "Oxford RobotCar"
PATH_KEYWORDS = ("oxford_robotcar", "robotcar")
#: Camera variant -> image folder relative to the run.
CAMERA_DIRS: dict[str, str] = {
    "stereo_centre": "stereo/centre", "stereo_left": "stereo/left", "stereo_right": "stereo/right",
    "mono_left": "mono_left", "mono_right": "mono_right", "mono_rear": "mono_rear",
}
CAMERAS = tuple(CAMERA_DIRS)
STEREO = ("stereo_centre", "stereo_left", "stereo_right")
#: The original tool swapped Y/Z and inverted Y (docs/methods.md §5) to bring the file's axes into
#: Three.js's y-up world; these parsers already give ENU and the viewer is z-up: nothing to do.
DEFAULT_OFFSETS = Offsets()
#: docs/methods.md §2: the original tool's RobotCar defaults.
DEFAULT_SAMPLING = SamplingDefaults(every_m=12.0, every_deg=15.0)
POSES_AT = ("auto", "images", "records")
#: Conf of the parsers whose poses are INS/GPS records or interpolated at a camera's images.
RECORDS_CONF: dict[str, Any] = {"camera": "stereo_centre", "poses_at": "auto", "origin_lla": None}
NED_BODY = ("orientations: vehicle body (x forward, y right, z down) to local NED, "
            "R = Rz(yaw)·Ry(pitch)·Rx(roll) of the file's roll, pitch, yaw")
_DIGITS = re.compile(r"^\d+$")


# -- tables ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Table:
    """A parsed RobotCar CSV, one row per data line: ``columns`` maps a column index to its (N,)
    values, int64 for the integer columns (µs timestamps, exact) and float64 for the others (strided
    views into one parsed block, not copies); ``data`` is the file's bytes (to name lines in errors)."""

    path: Path
    data: bytes
    columns: dict[int, np.ndarray]

    def stack(self, cols: Sequence[int]) -> np.ndarray:
        """(N, len(cols)) array of the columns ``cols``."""
        return np.column_stack([self.columns[c] for c in cols])


def check_header(path: Path, data: bytes, header: Sequence[str]) -> None:
    """Raise ParseError (line 1) unless the first line is exactly ``header`` joined by commas
    (surrounding whitespace and a CR are allowed)."""
    end = data.find(b"\n")
    first = (data if end < 0 else data[:end]).decode("utf-8", errors="replace").strip()
    want = ",".join(header)
    if first != want:
        raise ParseError(path, f"expected the header {want!r}, found {first[:120]!r}", line=1)


def read_table(path: Path, header: Sequence[str], int_cols: Sequence[int], float_cols: Sequence[int],
               delimiter: str | None = ",", names: Sequence[str] = (), files: ConfinedFiles = UNCONFINED) -> Table:
    """Read a RobotCar table whose first line is ``header`` (pass ``()`` for a headerless file).

    Fast path: numpy's C tokenizer with a structured dtype, which parses the integer columns as exact
    int64, checks every line's field count, and reads the unused (text) columns as one byte each.
    Unused columns are therefore not checked as numbers. On any failure the text is walked in Python
    to name the first bad line, field and reason.

    ``names`` names the columns in errors when there is no header; the file is read through ``files``.

    Raises:
        PathError: from ``files`` (the file leads outside the data root).
        ParseError: empty or binary file, wrong header, wrong field count, a non-integer timestamp,
            a non-numeric, NaN or infinite value, or timestamps that do not increase.
    """
    data = files.read_text_bytes(path)
    skip = 1 if header else 0
    names = tuple(header) or tuple(names)
    if header:
        check_header(path, data, header)
    ncols = len(header) if header else max([*int_cols, *float_cols]) + 1
    dtype = np.dtype([(f"c{i}", "i8" if i in int_cols else "f8" if i in float_cols else "S1")
                      for i in range(ncols)])
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            # BytesIO shares the bytes (no copy); skiprows rather than slicing off the header (a copy).
            rows = np.loadtxt(io.BytesIO(data), delimiter=delimiter, dtype=dtype, comments=None, ndmin=1,
                              skiprows=skip)
    except ValueError as e:
        _raise_first_bad_line(path, data, skip, ncols, int_cols, float_cols, delimiter, names, str(e))
    if len(rows) == 0:
        raise ParseError(path, "no data lines")
    columns = {i: rows[f"c{i}"] for i in (*int_cols, *float_cols)}
    for i in float_cols:
        _require_finite(path, data, columns[i], _name(names, i), skip)
    require_increasing(path, data, columns[int_cols[0]], _name(names, int_cols[0]), skip_lines=skip)
    return Table(path, data, columns)


def _name(header: Sequence[str], col: int) -> str:
    return header[col] if col < len(header) else f"column {col + 1}"


def _require_finite(path: Path, data: bytes, values: np.ndarray, name: str, skip: int) -> None:
    """Raise ParseError naming the line of the first NaN or infinite value of the column ``values``."""
    finite = np.isfinite(values)
    if not finite.all():
        row = int(np.argmin(finite))
        raise ParseError(path, f"not a finite number: {values[row]}", line=line_of_row(data, row, skip),
                         field=name)


def _raise_first_bad_line(path: Path, data: bytes, skip: int, ncols: int, int_cols: Sequence[int],
                          float_cols: Sequence[int], delimiter: str | None, header: Sequence[str],
                          numpy_reason: str) -> None:
    """The slow path of :func:`read_table`: find and report the first malformed line."""
    seen = False
    for number, line in data_lines(data):
        if number <= skip:
            continue
        seen = True
        fields = line.split(delimiter) if delimiter else line.split()
        if len(fields) != ncols:
            raise ParseError(path, f"expected {ncols} fields, found {len(fields)}", line=number)
        for col in int_cols:
            if not _DIGITS.match(fields[col].strip()):
                raise ParseError(path, f"not an integer timestamp in µs: {fields[col][:40]!r}", line=number,
                                 field=_name(header, col))
        for col in float_cols:
            try:
                float(fields[col])
            except ValueError:
                raise ParseError(path, f"not a number: {fields[col][:40]!r}", line=number,
                                 field=_name(header, col)) from None
    if not seen:
        raise ParseError(path, "no data lines")
    raise ParseError(path, f"could not parse the table ({numpy_reason})")


# -- image timestamps --------------------------------------------------------------------------
@dataclass(frozen=True)
class ImageTimes:
    """Image timestamps of one camera: ``timestamps_us`` (M,) int64, increasing, and where they came from."""

    timestamps_us: np.ndarray
    source: str


def run_dir(path: Path, folder: str) -> Path:
    """The run folder of a file ``<run>/<folder>/<file>`` (or the file's folder if it lies elsewhere)."""
    return path.parent.parent if path.parent.name == folder else path.parent


def timestamps_file(run: Path, camera: str) -> Path:
    """``<run>/stereo.timestamps`` for the stereo cameras, ``<run>/<camera>.timestamps`` for mono ones."""
    return run / ("stereo.timestamps" if camera in STEREO else f"{camera}.timestamps")


def read_timestamps_file(path: Path, files: ConfinedFiles = UNCONFINED) -> np.ndarray:
    """(M,) int64 µs timestamps of a ``<µs> <chunk>`` file, checked to increase.

    A file of plain ``<digits> <digits>\n`` lines with timestamps of one width (RobotCar's:
    16 digits) is read by :func:`_fixed_width_stamps`; any other goes through ``read_table``,
    which accepts any whitespace and names the line and field of what is wrong.
    """
    data = files.read_text_bytes(path)
    stamps = _fixed_width_stamps(data)
    if stamps is None:
        return read_table(path, (), int_cols=(0, 1), float_cols=(), delimiter=None,
                          names=("timestamp", "chunk"), files=files).columns[0]
    require_increasing(path, data, stamps, "timestamp", skip_lines=0)
    return stamps


def _fixed_width_stamps(data: bytes) -> np.ndarray | None:
    """(M,) int64 first fields of ``data`` when every line is ``<d…d> <d…d>\n`` (one space, ASCII
    digits only, the last line ended too, both fields of 1 to 18 digits so that int64 holds them)
    and the first fields all have one width; else None. The same values numpy's tokenizer reads,
    from a few whole-buffer passes instead of per-field parsing (about 10× less CPU)."""
    b = np.frombuffer(data, np.uint8)
    if not len(b) or b[-1] != 10:
        return None
    newlines = np.flatnonzero(b == 10)
    spaces = np.flatnonzero(b == 32)
    digits = len(b) - len(newlines) - len(spaces)
    if len(spaces) != len(newlines) or np.count_nonzero((b - np.uint8(48)) < 10) != digits:
        return None
    starts = np.empty_like(newlines)
    starts[0], starts[1:] = 0, newlines[:-1] + 1
    first, second = spaces - starts, newlines - spaces - 1
    # One space per line, in it, with 1-18 digits either side (spaces and newlines interleave).
    if not ((first >= 1) & (first <= 18) & (second >= 1) & (second <= 18)).all():
        return None
    width = int(first[0])
    if (first != width).any():
        return None
    # The first fields as `width`-byte strings gathered from a view of the buffer (one memcpy each;
    # a sliding-window view's rows went element by element, 2.5x slower), then their digits.
    fields = np.ndarray((len(b) - width + 1,), f"S{width}", data, 0, (1,))[starts]
    codes = fields.view(np.uint8).reshape(len(starts), width) - np.uint8(48)
    return codes.astype(np.int64) @ 10 ** np.arange(width - 1, -1, -1, dtype=np.int64)


def list_image_folder(folder: Path, files: ConfinedFiles = UNCONFINED) -> np.ndarray:
    """(M,) int64 sorted timestamps of the ``<µs>.png`` / ``<µs>.jpg`` files in ``folder`` (only the
    names are read: a folder that leads outside the data root is refused by ``files``)."""
    stems = {p.stem for p in files.iterdir(folder) if p.suffix.lower() in (".png", ".jpg") and _DIGITS.match(p.stem)}
    return np.array(sorted(int(s) for s in stems), dtype=np.int64)


def find_image_times(run: Path, camera: str, files: ConfinedFiles = UNCONFINED) -> ImageTimes | None:
    """Image timestamps of ``camera``: from its timestamps file, else from its image folder, else None.

    Raises:
        PathError: the timestamps file or the image folder leads outside what ``files`` allows.
    """
    ts_file = timestamps_file(run, camera)
    if files.is_file(ts_file):
        return ImageTimes(read_timestamps_file(ts_file, files), ts_file.name)
    folder = run / CAMERA_DIRS[camera]
    if files.is_dir(folder):
        times = list_image_folder(folder, files)
        if len(times):
            return ImageTimes(times, f"{CAMERA_DIRS[camera]}/ (file names)")
    return None


def image_names(timestamps_us: np.ndarray, camera: str) -> dict[str, np.ndarray]:
    """Image names relative to the run for each camera sharing ``camera``'s frames (the three stereo
    cameras are triggered together): camera -> (M,) str ``<dir>/<µs>.png``."""
    stems = np.strings.add(decimal_strings(timestamps_us), ".png")
    cams = STEREO if camera in STEREO else (camera,)
    return {cam: read_only(np.strings.add(CAMERA_DIRS[cam] + "/", stems)) for cam in cams}


def decimal_strings(values: np.ndarray) -> np.ndarray:
    """(M,) non-negative int64 as (M,) decimal str. When all have the same number of digits (RobotCar
    µs timestamps: 16) the digits are computed arithmetically, several times faster than astype(str)."""
    v = np.asarray(values, np.int64)
    if len(v) == 0 or v.min() < 1:
        return v.astype(np.str_)
    n = len(str(int(v[0])))
    if v.min() < 10 ** (n - 1) or v.max() >= 10**n:
        return v.astype(np.str_)
    powers = 10 ** np.arange(n - 1, -1, -1, dtype=np.int64)
    codes = (v[:, None] // powers % 10 + ord("0")).astype(np.uint32)
    return codes.view(f"<U{n}").ravel()


def read_only(a: np.ndarray) -> np.ndarray:
    """``a`` (a fresh array nobody else holds) marked read-only, so Trajectory need not copy it."""
    a.flags.writeable = False
    return a


# -- records and interpolation -------------------------------------------------------------------
@dataclass(frozen=True)
class Records:
    """INS or GPS records, one (R,) array per quantity (columns are kept apart so that only the rows
    an interpolation needs are ever gathered): ``timestamps_us`` int64; ``lla`` latitude, longitude
    (degrees), altitude (metres); ``headings_deg`` clockwise from north; ``rpy_rad`` roll, pitch,
    yaw in radians, or None (GPS)."""

    timestamps_us: np.ndarray
    lla: tuple[np.ndarray, np.ndarray, np.ndarray]
    headings_deg: np.ndarray
    rpy_rad: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def first_lla(self) -> tuple[float, float, float]:
        """(lat, lon, alt) of the first record."""
        lat, lon, alt = (float(c[0]) for c in self.lla)
        return lat, lon, alt


@dataclass(frozen=True)
class Poses:
    """Poses at some times: the per-pose fields of a :class:`Trajectory` (shapes as there)."""

    timestamps_us: np.ndarray
    lla: np.ndarray
    headings_deg: np.ndarray
    orientations_wxyz: np.ndarray | None
    valid: np.ndarray
    indices: np.ndarray
    #: Where the poses lie among the records (poses at times only), for callers that interpolate
    #: more record columns at the same times.
    bracket: Bracket | None = None


def poses_at_records(rec: Records) -> Poses:
    """The records themselves as poses."""
    q = None if rec.rpy_rad is None else euler_zyx_to_wxyz(*rec.rpy_rad)
    n = len(rec.timestamps_us)
    return Poses(rec.timestamps_us, np.column_stack(rec.lla), rec.headings_deg, q, np.ones(n, bool), np.arange(n))


def poses_at_times(rec: Records, times_us: np.ndarray) -> Poses:
    """Records interpolated at ``times_us`` (M,) (docs/methods.md §1): linear in position, slerp in
    orientation, wrap-safe in heading. Times outside the records' span take the nearest record and
    are flagged ``valid = False`` (never extrapolated)."""
    b = bracket(rec.timestamps_us, times_us)
    q = None if rec.rpy_rad is None else _slerp_rpy(rec.rpy_rad, b)
    lla = np.column_stack([lerp(c, b) for c in rec.lla])
    return Poses(times_us, lla, heading_at(rec.headings_deg, b), q, b.in_span.copy(), np.arange(len(times_us)), b)


def _slerp_rpy(rpy: tuple[np.ndarray, np.ndarray, np.ndarray], b: Bracket) -> np.ndarray:
    """Slerp of the (R,) roll/pitch/yaw orientations at the bracketed times; converts only the two
    records around each query to quaternions (cheaper than all R of them), both in one call on
    (4, 2Q) rows, and returns (Q, 4)."""
    q = len(b.lower)
    rows = np.concatenate([b.lower, next_rows(b, len(rpy[0]))])
    ends = euler_zyx_to_wxyz_rows(*(np.take(c, rows) for c in rpy))
    return np.ascontiguousarray(slerp_rows(ends[:, :q], ends[:, q:], b.fraction).T)


def resolve_origin(conf_origin: Sequence[float] | None, rec: Records) -> tuple[float, float, float]:
    """The ENU origin: ``conf["origin_lla"]`` if given, else the first record's (lat, lon, alt)."""
    if conf_origin is not None:
        lat, lon, alt = (float(v) for v in conf_origin)
        return lat, lon, alt
    return rec.first_lla()


def select_poses(path: Path, rec: Records, conf: Mapping[str, Any], kind: str,
                 progress: Progress, files: ConfinedFiles = UNCONFINED) -> tuple[Poses, str, list[str]]:
    """Poses at the images of ``conf["camera"]`` or at the records, as ``conf["poses_at"]`` says.

    Returns:
        (poses, pose_source, notes); pose_source is ``"image timestamps"`` or ``"<kind> records"``.
    Raises:
        NotFoundError: ``poses_at = "images"`` but the run has no timestamps file nor image folder.
    """
    camera, mode = conf["camera"], conf["poses_at"]
    run = run_dir(path, "gps")
    found = None if mode == "records" else find_image_times(run, camera, files)
    if found is None:
        if mode == "images":
            raise NotFoundError(f"{path}: no image timestamps for {camera}: neither "
                                f"{timestamps_file(run, camera)} nor {run / CAMERA_DIRS[camera]}/ exists")
        return poses_at_records(rec), f"{kind} records", []
    progress(0.5, f"interpolating {kind} at {len(found.timestamps_us)} image timestamps")
    poses = poses_at_times(rec, found.timestamps_us)
    outside = int((~poses.valid).sum())
    notes = [f"{len(poses.valid)} image timestamps of {camera} from {found.source}",
             f"{outside} image timestamps outside the {kind} span (flagged invalid, not extrapolated)"]
    return poses, "image timestamps", notes


def build_trajectory(parser: Parser, path: Path, conf: Mapping[str, Any], rec: Records, kind: str,
                     frame_extra: str, progress: Progress, notes: Sequence[str] = ()) -> Trajectory:
    """The :class:`Trajectory` of an INS or GPS file: poses chosen by :func:`select_poses`,
    positions in ENU metres about the origin, GPS kept, images named when poses are at images."""
    poses, source, more = select_poses(path, rec, conf, kind, progress, parser.files)
    origin = resolve_origin(conf["origin_lla"], rec)
    images = image_names(poses.timestamps_us, conf["camera"]) if source == "image timestamps" else {}
    meta = TrajectoryMeta(
        dataset=DATASET, parser=parser.name, parser_version=parser.version,
        source_files=(str(path),), origin_lla=origin, pose_source=source, notes=(*notes, *more),
        frame=f"positions: ENU metres (x east, y north, z up) about origin_lla; {frame_extra}")
    progress(1.0, f"{len(poses.valid)} poses")
    q = poses.orientations_wxyz
    return Trajectory(
        timestamps_s=read_only(poses.timestamps_us / 1e6),
        timestamps_us=read_only(np.ascontiguousarray(poses.timestamps_us)),
        positions_xyz_m=read_only(lla_to_enu(poses.lla, origin)), gps_lla=read_only(poses.lla),
        headings_deg=read_only(poses.headings_deg), orientations_wxyz=None if q is None else read_only(q),
        valid=read_only(poses.valid), indices=read_only(poses.indices), images=images, meta=meta)


# -- conf ----------------------------------------------------------------------------------------
def check_conf(parser: str, conf: dict[str, Any], cameras: Sequence[str]) -> dict[str, Any]:
    """Check the values of a resolved conf (the base class checked keys and types).

    Raises:
        ConfError: unknown camera or ``poses_at`` value, or an ``origin_lla`` that is not
            [lat, lon, alt] with finite numbers, |lat| <= 90 and |lon| <= 180.
    """
    if "camera" in conf and conf["camera"] not in cameras:
        raise ConfError(f"parser {parser!r}: camera must be one of {', '.join(cameras)}, got {conf['camera']!r}")
    if "poses_at" in conf and conf["poses_at"] not in POSES_AT:
        raise ConfError(f"parser {parser!r}: poses_at must be one of {', '.join(POSES_AT)}, "
                        f"got {conf['poses_at']!r}")
    if conf.get("origin_lla") is not None:
        conf["origin_lla"] = _check_origin(parser, conf["origin_lla"])
    return conf


def _check_origin(parser: str, value: Any) -> list[float]:
    ok = (isinstance(value, list | tuple) and len(value) == 3
          and all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) for v in value))
    if not ok or abs(value[0]) > 90 or abs(value[1]) > 180:
        raise ConfError(f"parser {parser!r}: origin_lla must be [lat, lon, alt] in degrees, degrees, "
                        f"metres, got {value!r}")
    return [float(v) for v in value]


# -- the shared parser base ------------------------------------------------------------------------
class RobotCarParser(Parser):
    """What the RobotCar parsers share: dataset facts, header sniffing, conf checks, image paths.

    Subclasses set ``name``, ``description``, ``file_patterns``, ``header`` and implement ``load``.
    """

    dataset = DATASET
    path_keywords = PATH_KEYWORDS
    cameras: ClassVar[tuple[str, ...]] = CAMERAS
    default_offsets = DEFAULT_OFFSETS
    default_sampling = DEFAULT_SAMPLING
    #: Bayer mosaic of each camera's raw PNGs (SDK: stereo GBRG, mono RGGB), read by ``odoviz_server.model.pose_images``.
    bayer_patterns: ClassVar[dict[str, str]] = {cam: "GBRG" if cam in STEREO else "RGGB" for cam in CAMERAS}
    #: The exact first line of the file.
    header: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        """1.0 when the first line is the header, 0.9 when the head is cut inside it, else 0."""
        lines = head.splitlines()
        first = lines[0].strip() if lines else ""
        want = ",".join(cls.header)
        if first == want:
            return 1.0
        return 0.9 if len(lines) == 1 and len(first) >= 20 and want.startswith(first) else 0.0

    @classmethod
    def resolve_conf(cls, conf: Mapping[str, Any] | None) -> dict[str, Any]:
        """Keys and types as in :meth:`Parser.resolve_conf`, then values (see :func:`check_conf`)."""
        return check_conf(cls.name, super().resolve_conf(conf), cls.cameras)

    @classmethod
    def companions(cls, path: Path, conf: Mapping[str, Any]) -> Sequence[Path]:
        """The image timestamps file and image folder of the chosen camera (where poses come from)."""
        if conf.get("poses_at") == "records" or "camera" not in conf:
            return ()
        run = run_dir(path, path.parent.name)
        return (timestamps_file(run, conf["camera"]), run / CAMERA_DIRS[conf["camera"]])

    @classmethod
    def companion_folder(cls, path: Path) -> Path:
        """The run folder (``gps/``, ``vo/``, the timestamps files and image folders are in it)."""
        return path.parent.parent if path.parent.name in ("gps", "vo") else path.parent

    @classmethod
    def raw_image_bayer(cls, parts: Sequence[str]) -> str | None:
        """A ``.png`` under a camera folder (``stereo/centre``, ``mono_left``, ...: ``CAMERA_DIRS``) is
        a raw mosaic with that camera's pattern (stereo GBRG, mono RGGB); a ``.jpg`` is read as it is."""
        if not parts or not parts[-1].lower().endswith(".png"):
            return None
        folders = tuple(parts[:-1])
        for camera, folder in CAMERA_DIRS.items():
            sub = tuple(folder.split("/"))
            if any(folders[i:i + len(sub)] == sub for i in range(len(folders) - len(sub) + 1)):
                return cls.bayer_patterns[camera]
        return None

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        """The run folder (image names are relative to it), from the first source file."""
        if not trajectory.meta.source_files:
            return None
        source = Path(trajectory.meta.source_files[0])
        return source.parent.parent if source.parent.name in ("gps", "vo") else source.parent

    def image_path(self, trajectory: Trajectory, index: int, camera: str) -> Path | None:
        """``<run>/<camera dir>/<µs>.png``, or the ``.jpg`` of the same name if only that exists."""
        path = super().image_path(trajectory, index, camera)
        if path is not None and not self.files.exists(path):
            jpg = path.with_suffix(".jpg")
            if self.files.exists(jpg):
                return jpg
        return path
