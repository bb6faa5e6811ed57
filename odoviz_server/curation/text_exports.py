"""Text exports the field's tools read: TUM, KITTI (with a times file) and CSV (docs/exports.md).

They are other renderings of the JSON export records of ``exports.py``: the record says which poses
(its pose positions and matches), the :class:`~odoviz_server.curation.exports.Traversal` objects give
the poses themselves. Poses are written in each trajectory's frame *as loaded* (``meta.frame``; for
GPS datasets ENU metres about ``meta.origin_lla``), never re-projected, so an export of a trajectory
and the trajectory shown by the server are the same numbers.

* **TUM** ``t x y z qx qy qz qw``: seconds, metres, the body-to-frame unit quaternion, single spaces,
  ``#`` header lines saying source, frame, origin and where the orientation came from (evo and our own
  TUM parser skip them).
* **KITTI**: the 12 values of the 3×4 body-to-frame ``[R|t]``, row-major, no header (the format has
  none); the times (seconds, one a line) go to a separate ``<stem>_times.txt``, the name our KITTI parser
  looks for beside a poses file.
* **CSV**: one header row; every field of the JSON record's rows, blank where a value is absent.

TUM and KITTI hold only poses with a position: invalid poses are left out (the TUM header says how
many). Where a trajectory has no orientations, an ENU (GPS) trajectory with headings gets the yaw-only
rotation of its heading and any other the identity; the TUM header says which.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server import __version__
from odoviz_server.curation.exports import Traversal, dumps
from odoviz_server.errors import ConfError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.model.rotations import quat_multiply, wxyz_to_matrix
from odoviz_server.model.trajectory import Trajectory

FORMATS: tuple[str, ...] = ("json", "tum", "kitti", "csv")
#: Formats each record kind can be written in (location classes are not poses: no TUM or KITTI).
KIND_FORMATS = {"sampled_poses": FORMATS, "correspondences": FORMATS, "location_classes": ("json", "csv")}
MEDIA_TYPES = {"json": "application/json", "tum": "text/plain; charset=utf-8",
               "kitti": "text/plain; charset=utf-8", "csv": "text/csv; charset=utf-8"}
SUFFIXES = {"json": ".json", "tum": ".tum", "kitti": ".txt", "csv": ".csv"}
#: The part of a KITTI times file's name after the poses file's stem (our KITTI parser finds it there).
TIMES_PART = "_times"
SIDES = ("reference", "target")
#: The rotation taking NED coordinates to ENU ((n, e, d) -> (e, n, -u)): 180° about (1, 1, 0)/√2.
NED_TO_ENU_WXYZ = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])

ORIENTATION_AS_LOADED = "as loaded (body-to-frame)"
ORIENTATION_NED_TO_ENU = "body-to-ENU (the source's body-to-NED rotation turned into the positions' ENU frame)"
ORIENTATION_FROM_HEADING = "yaw-only rotation about up from the heading (the source has no roll/pitch)"
ORIENTATION_IDENTITY = "identity (the source has no orientation)"


def check_format(kind: str, fmt: str) -> str:
    """``fmt`` when ``kind`` records can be written in it; ConfError naming the choices otherwise."""
    allowed = KIND_FORMATS.get(kind, ("json",))
    if fmt not in allowed:
        raise ConfError(f"format {fmt!r} does not apply to {kind} exports (choose {', '.join(allowed)})")
    return fmt


@dataclass(frozen=True)
class ExportFile:
    """One file of an export: its name is ``<stem><part><suffix>`` for a stem the caller chooses.

    Attributes:
        part: ``""`` for the main file, ``"_times"`` for a KITTI times file, ``"_t0_reference"`` …
            for the two sides of correspondences in TUM or KITTI.
        suffix: ``".tum"``, ``".txt"``, ``".csv"`` or ``".json"``.
        media_type: what an HTTP answer carrying it says.
        data: the bytes (UTF-8 text, ``\\n`` line ends).
    """

    part: str
    suffix: str
    media_type: str
    data: bytes

    def name(self, stem: str) -> str:
        return f"{stem}{self.part}{self.suffix}"


@dataclass(frozen=True)
class PoseRows:
    """The poses one TUM/KITTI file holds: (K,) times ``timestamps_s``, (K, 3) ``positions_xyz_m``,
    (K, 4) ``orientations_wxyz``; ``orientation`` says where the latter came from, ``dropped`` how many
    asked-for poses had no position and were left out."""

    timestamps_s: np.ndarray
    positions_xyz_m: np.ndarray
    orientations_wxyz: np.ndarray
    orientation: str
    dropped: int


def export_orientations(traj: Trajectory) -> tuple[np.ndarray, str]:
    """(N, 4) body-to-frame quaternions (w, x, y, z) for every pose of ``traj``, and their origin.

    ENU (GPS) frames have x east, y north, z up, so a heading h (clockwise from north) is a rotation
    of 90° − h about z that takes the body's forward x axis onto the direction of travel. Rotations
    given against true north (NED orientations, headings) are then turned by :func:`frame_yaw_rad`
    onto the positions' own axes (e.g. a UTM grid, whose north is not true north).
    Which orientations are body-to-NED is the parser's declaration ``meta.orientation_frame``
    (``"ned"``), not the ``meta.frame`` text, which is for people.
    """
    n = len(traj)
    if traj.orientations_wxyz is not None:
        if traj.meta.orientation_frame == "ned":
            # ENU positions with body-to-NED orientations (RobotCar INS, St Lucia): a TUM/KITTI pose
            # needs both in one frame. NED -> ENU swaps north and east and flips down.
            enu = quat_multiply(NED_TO_ENU_WXYZ, traj.orientations_wxyz)
            return quat_multiply(_yaw_wxyz(frame_yaw_rad(traj)), enu), ORIENTATION_NED_TO_ENU
        return np.asarray(traj.orientations_wxyz), ORIENTATION_AS_LOADED
    if traj.headings_deg is not None and traj.meta.origin_lla is not None:
        yaw = np.radians(90.0 - traj.headings_deg) + frame_yaw_rad(traj)
        return _yaw_wxyz(yaw) * np.ones((n, 1)), ORIENTATION_FROM_HEADING
    return np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)), ORIENTATION_IDENTITY


def frame_yaw_rad(traj: Trajectory) -> float:
    """The angle (radians, counter-clockwise about up) from true ENU about ``meta.origin_lla`` to the
    axes of ``positions_xyz_m``: 0 for ENU positions; for UTM grid positions the meridian convergence
    (where grid north lies east of true north, a true-north vector points left of grid north). Estimated from the data (least squares over the poses' ground-plane offsets from
    the origin, GPS against positions), so it holds whatever projection a parser used; 0 without GPS."""
    if traj.gps_lla is None or traj.meta.origin_lla is None:
        return 0.0
    from odoviz_server.model.geo import lla_to_enu

    ok = traj.valid & np.isfinite(traj.gps_lla).all(axis=1) & np.isfinite(traj.positions_xyz_m).all(axis=1)
    if not ok.any():
        return 0.0
    a = lla_to_enu(traj.gps_lla[ok], traj.meta.origin_lla)[:, :2]
    b = traj.positions_xyz_m[ok, :2]
    cross = float(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]))
    dot = float(np.sum(a * b))
    return float(np.arctan2(cross, dot)) if abs(cross) + abs(dot) > 0 else 0.0


def _yaw_wxyz(yaw_rad: np.ndarray | float) -> np.ndarray:
    """(..., 4) quaternions of rotations by ``yaw_rad`` about z."""
    half = np.asarray(yaw_rad, np.float64) / 2
    zero = np.zeros_like(half)
    return np.stack([np.cos(half), zero, zero, np.sin(half)], axis=-1)


def pose_rows(traj: Trajectory, positions: np.ndarray) -> PoseRows:
    """The poses at ``positions`` ((K,) int pose positions) that have a finite position, in order."""
    positions = np.asarray(positions, np.int64)
    keep = traj.valid[positions] & np.isfinite(traj.positions_xyz_m[positions]).all(axis=1)
    kept = positions[keep]
    wxyz, how = export_orientations(traj)
    return PoseRows(traj.timestamps_s[kept], traj.positions_xyz_m[kept], wxyz[kept], how,
                    int(len(positions) - len(kept)))


# -- TUM and KITTI text ------------------------------------------------------------------------------
def tum_text(rows: PoseRows, header: Sequence[str] = ()) -> str:
    """``#`` header lines, then ``t x y z qx qy qz qw`` per pose: µs-exact times (6 decimals),
    positions to 1 µm, quaternions to 1e-9."""
    lines = [f"# {h}" for h in header]
    q = rows.orientations_wxyz
    for t, (x, y, z), (qw, qx, qy, qz) in zip(rows.timestamps_s.tolist(), rows.positions_xyz_m.tolist(),
                                              q.tolist(), strict=True):
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} {z:.6f} {qx:.9f} {qy:.9f} {qz:.9f} {qw:.9f}")
    return "\n".join(lines) + "\n"


def kitti_text(rows: PoseRows) -> str:
    """12 values per pose, ``r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz`` (``%.12e``), no header."""
    matrices = np.concatenate([wxyz_to_matrix(rows.orientations_wxyz),
                               rows.positions_xyz_m[:, :, None]], axis=2).reshape(-1, 12)
    return "".join(" ".join(f"{v:.12e}" for v in row) + "\n" for row in matrices.tolist())


def times_text(rows: PoseRows) -> str:
    """One time (seconds, 6 decimals) per line, the KITTI ``times.txt`` layout."""
    return "".join(f"{t:.6f}\n" for t in rows.timestamps_s.tolist())


def tum_header(record: Mapping[str, Any], index: int, traversal: Traversal, rows: PoseRows,
               what: str) -> list[str]:
    """The header lines of a TUM export of traversal ``index`` of ``record`` (0 = reference): what it
    is, source, frame, origin, orientation, rows."""
    meta, kind = traversal.trajectory.meta, record["kind"]
    source = record["provenance"]["traversals"][index]["source"]
    lines = [f"odoviz-server {__version__} {kind} export, {what}: timestamp tx ty tz qx qy qz qw",
             f"source: {source} (parser {traversal.parser.name} {traversal.parser.version})",
             f"frame: {meta.frame}"]
    if meta.origin_lla is not None:
        lines.append("origin_lla: {} {} {}".format(*meta.origin_lla))
    lines.append(f"orientation: {rows.orientation}")
    lines.append(f"rows: {len(rows.timestamps_s)} poses ({rows.dropped} without a position left out)")
    return lines


def pose_files(record: Mapping[str, Any], index: int, traversal: Traversal, positions: np.ndarray, fmt: str,
               part: str, what: str) -> list[ExportFile]:
    """The TUM file, or the KITTI poses and times files, of ``positions`` of traversal ``index``."""
    rows = pose_rows(traversal.trajectory, positions)
    text = MEDIA_TYPES[fmt]
    if fmt == "tum":
        return [ExportFile(part, ".tum", text, tum_text(rows, tum_header(record, index, traversal, rows, what))
                           .encode())]
    return [ExportFile(part, ".txt", text, kitti_text(rows).encode()),
            ExportFile(part + TIMES_PART, ".txt", text, times_text(rows).encode())]


# -- CSV -----------------------------------------------------------------------------------------------
def _csv(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> bytes:
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(header)
    writer.writerows([["" if v is None else v for v in row] for row in rows])
    return out.getvalue().encode()


def _xyz(traj: Trajectory, i: int) -> list[float | None]:
    p = traj.positions_xyz_m[i].tolist()
    return [None if not np.isfinite(v) else v for v in p]


def sampled_csv(record: Mapping[str, Any], traversal: Traversal) -> bytes:
    """One row per sampled pose: the JSON record's fields, with the orientation (blank if none)."""
    traj, cameras = traversal.trajectory, list(record["cameras"])
    header = ["index", "source_index", "timestamp_s", "timestamp_us", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz",
              "lat", "lon", "alt", "heading_deg", "valid", *(f"image_{c}" for c in cameras)]
    rows = []
    for p in record["poses"]:
        i = p["index"]
        quat = traj.orientations_wxyz[i].tolist() if traj.orientations_wxyz is not None else [None] * 4
        gps = p["gps"] or {}
        rows.append([i, p["source_index"], p["timestamp_s"], p["timestamp_us"], *_xyz(traj, i), *quat,
                     gps.get("lat"), gps.get("lon"), gps.get("alt"), p["heading_deg"], int(p["valid"]),
                     *(p["images"].get(c) for c in cameras)])
    return _csv(header, rows)


CORRESPONDENCE_COLUMNS = ("query", "query_source_index", "query_timestamp_s", "query_x_m", "query_y_m",
                          "query_z_m", "query_image", "target", "match", "match_source_index",
                          "match_timestamp_s", "match_x_m", "match_y_m", "match_z_m", "delta_m", "delta_deg",
                          "beta_star", "loss", "match_image")


def correspondences_csv(record: Mapping[str, Any], reference: Traversal, targets: Sequence[Traversal]) -> bytes:
    """One row per query and target traversal; the match fields are blank where the query has no
    match there (``match`` is then -1)."""
    rows = []
    for q in record["queries"]:
        found = {m["target"]: m for m in q["matches"]}
        head = [q["query"], q["source_index"], q["timestamp_s"], *_xyz(reference.trajectory, q["query"]), q["image"]]
        for t, target in enumerate(targets):
            m = found.get(t)
            if m is None:
                rows.append([*head, t, -1, *[None] * 11])
                continue
            rows.append([*head, t, m["match"], m["source_index"], m["timestamp_s"],
                         *_xyz(target.trajectory, m["match"]), m["delta_m"], m["delta_deg"], m["beta_star"],
                         m["loss"], m["image"]])
    return _csv(CORRESPONDENCE_COLUMNS, rows)


def location_classes_csv(record: Mapping[str, Any]) -> bytes:
    """One row per item of every class: ``class, location, traversal, pose, image``."""
    rows = [[c["class"], i["location"], i["traversal"], i["pose"], i["image"]]
            for c in record["classes"] for i in c["items"]]
    return _csv(("class", "location", "traversal", "pose", "image"), rows)


# -- all files of a record ----------------------------------------------------------------------------
def matched_pairs(record: Mapping[str, Any], target: int) -> tuple[np.ndarray, np.ndarray]:
    """(M,) query positions in the reference and (M,) match positions in target ``target``, for the
    queries of a correspondences record that matched there, in query order."""
    pairs = [(q["query"], m["match"]) for q in record["queries"] for m in q["matches"] if m["target"] == target]
    arr = np.array(pairs, np.int64).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def export_files(record: Mapping[str, Any], traversals: Sequence[Traversal], fmt: str,
                 json_bytes: bytes | None = None) -> list[ExportFile]:
    """Every file of ``record`` in ``fmt`` (see the module docstring).

    Args:
        record: an export record of ``exports.py``.
        traversals: the record's traversals, reference first (``provenance.traversals`` order).
        fmt: one of :data:`FORMATS` that applies to the record's kind (ConfError otherwise).
        json_bytes: the JSON rendering when the caller has it (``exports.dumps(record)``).

    Returns:
        json/csv: one file. sampled_poses: the TUM file, or KITTI poses + times. correspondences: per
        target traversal t, the matched queries' reference poses (part ``_t{t}_reference``) and their
        matches' poses (``_t{t}_target``), row i of one being row i of the other.
    """
    kind = record["kind"]
    check_format(kind, fmt)
    if fmt == "json":
        return [ExportFile("", ".json", MEDIA_TYPES["json"], json_bytes if json_bytes is not None else dumps(record))]
    if fmt == "csv":
        if kind == "sampled_poses":
            data = sampled_csv(record, traversals[0])
        elif kind == "correspondences":
            data = correspondences_csv(record, traversals[0], traversals[1:])
        else:
            data = location_classes_csv(record)
        return [ExportFile("", ".csv", MEDIA_TYPES["csv"], data)]
    if kind == "sampled_poses":
        positions = np.array([p["index"] for p in record["poses"]], np.int64)
        return pose_files(record, 0, traversals[0], positions, fmt, "", "sampled poses")
    files: list[ExportFile] = []
    for t, target in enumerate(traversals[1:]):
        queries, matches = matched_pairs(record, t)
        files += pose_files(record, 0, traversals[0], queries, fmt, f"_t{t}_reference",
                            f"reference poses of the queries matched in target {t}")
        files += pose_files(record, t + 1, target, matches, fmt, f"_t{t}_target",
                            f"their matches in target {t} (row i matches row i of _t{t}_reference)")
    return files


def pick_file(files: Sequence[ExportFile], *, times: bool = False, target: int = 0,
              side: str = "target", pairs: bool = False) -> ExportFile:
    """The one file an HTTP answer carries: the main file (``times`` → the KITTI times file); for
    correspondence ``pairs``, side ``side`` of target ``target``. ConfError when there is none."""
    part = f"_t{target}_{side}" if pairs else ""
    if side not in SIDES:
        raise ConfError(f"side must be one of {', '.join(SIDES)}, got {side!r}")
    part += TIMES_PART if times else ""
    found = next((f for f in files if f.part == part), None)
    if found is None:
        raise ConfError(f"no such export file{' (times files are KITTI only)' if times else ''}: "
                        f"{'target ' + str(target) if pairs else part or 'main'} is not in this export")
    return found


def write_export_files(out: Path, record: Mapping[str, Any], traversals: Sequence[Traversal],
                       fmt: str) -> list[Path]:
    """Write every file of ``record`` in ``fmt`` (atomically) and return their paths.

    The main file is ``out`` itself; the others are named after it: ``<out stem><part><out suffix>``,
    except KITTI times files, always ``<poses stem>_times.txt`` (where our KITTI parser looks), e.g.
    ``m.txt`` → ``m_t0_reference.txt`` and ``m_t0_reference_times.txt``.
    """
    out = Path(out)
    written = []
    for f in export_files(record, traversals, fmt):
        if f.part == "":
            path = out
        else:
            suffix = f.suffix if f.part.endswith(TIMES_PART) else (out.suffix or f.suffix)
            path = out.with_name(out.stem + f.part + suffix)
        write_atomic(path, f.data)
        written.append(path)
    return written
