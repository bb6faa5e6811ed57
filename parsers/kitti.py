"""KITTI Odometry ground truth: ``poses/NN.txt``, one 3×4 pose [R|t] per line (12 floats, row-major).

Each pose is camera 0 in the frame of the first camera pose (x right, y down, z forward), so the
ground plane is x–z and −y is up. Timestamps come from the sequence's ``times.txt`` (seconds, one
per line), named by conf ``times_file`` or found beside the poses in any of the layouts listed in
:func:`times_candidates` (the official one, evo's ``KITTI_NN_gt_times.txt`` beside an estimate,
an estimator's results folder below the dataset); without one, pose ``i`` is given
``i × frame_period_s`` and a note says so. The same format holds ground truth and the estimates of
odometry methods: a file is called ground truth only where its name or folder says so
(:func:`is_ground_truth`), an estimate otherwise. Images are
``sequences/NN/image_0 … image_3/NNNNNN.png`` (image_2 is the left colour camera), exposed as the
cameras ``cam_0`` … ``cam_3``.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.textio import (
    line_of_row,
    load_table,
    require_complete_last_line,
    require_finite,
    require_increasing,
)
from odoviz_server.model.parser_base import Offsets, Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.rotations import matrix_to_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

COLUMNS = ("r11", "r12", "r13", "tx", "r21", "r22", "r23", "ty", "r31", "r32", "r33", "tz")
CAMERAS = ("cam_0", "cam_1", "cam_2", "cam_3")
#: Largest |R·Rᵀ − I| entry accepted: the files print 7 significant digits, so real rotations deviate
#: by ~1e-7; anything near 1e-3 is not a rotation (e.g. a TUM or other 12-column table).
ROTATION_TOLERANCE = 1e-3


class KittiParser(Parser):
    """KITTI Odometry poses (``poses/NN.txt``) with the sequence's ``times.txt``."""

    name = "kitti"
    version = "2"
    description = "KITTI Odometry poses/NN.txt: 12 floats per line, the 3x4 pose [R|t] of camera 0, row-major"
    dataset = "KITTI Odometry"
    path_keywords = ("kitti",)
    file_patterns = ("poses/*.txt", "*_gt.txt")
    cameras = CAMERAS
    #: frame_period_s: time between poses used only when no times file is found (KITTI records at 10 Hz);
    #: times_file: the sequence's times file, relative to the poses file's folder ("" = look for it).
    default_conf = {"frame_period_s": 0.1, "times_file": ""}
    # The original tool rotated −180° about Y (docs/methods.md §5) for Three.js's y-up world; in the
    # z-up viewer, −90° about x takes the camera frame (y down, z forward) to ground x–y, up = −y.
    default_offsets = Offsets(rotation_deg=(-90.0, 0.0, 0.0))
    default_sampling = SamplingDefaults(every_m=10.0)
    #: KITTI's camera frame has y down: the ground plane is x–z, where summary.py measures path length.
    up_axis = "-y"
    ground_axes = (0, 2)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        rows = _numeric_head_rows(head)
        if not rows or any(len(r) != 12 for r in rows):
            return 0.0
        # A 3x4 [R|t] has its 9 rotation entries in [-1, 1]; other 12-number tables rarely do.
        rotation_like = all(abs(r[i]) <= 1.0 + 1e-6 for r in rows for i in (0, 1, 2, 4, 5, 6, 8, 9, 10))
        return 0.8 if rotation_like else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        period = conf["frame_period_s"]
        if not period > 0:
            raise ConfError(f"parser 'kitti': frame_period_s must be > 0, got {period}")
        data = self.files.read_text_bytes(path)
        require_complete_last_line(path, data, names=COLUMNS)  # a cut last number would load as a wrong pose
        table = load_table(path, data, 12, range(12), names=COLUMNS)
        require_finite(path, data, table, "pose")
        matrices = table.reshape(-1, 3, 4)
        _require_rotations(path, data, matrices[:, :, :3])
        progress(0.6, "poses read")
        times, times_file, notes = self._timestamps(path, len(table), period, conf["times_file"])
        rotations = matrices[:, :, :3]
        names = np.array([f"{i:06d}.png" for i in range(len(table))])
        sources = (str(path),) if times_file is None else (str(path), str(times_file))
        return Trajectory(
            timestamps_s=times,
            positions_xyz_m=matrices[:, :, 3],
            orientations_wxyz=matrix_to_wxyz(rotations),
            headings_deg=headings_from_rotations(rotations),
            # One shared read-only array: every camera has an image of the same number per pose.
            images={cam: names for cam in CAMERAS},
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=sources,
                                frame=f"KITTI {sequence_id(path)}: camera 0 of the first pose (x right, y down, z forward)",
                                pose_source=pose_source(path), notes=tuple(notes)),
        )

    def _timestamps(self, path: Path, n: int, period: float,
                    named: str = "") -> tuple[np.ndarray, Path | None, list[str]]:
        """(n,) seconds from the times file ``named`` (conf ``times_file``) or found beside ``path``,
        or ``index × period`` with a note."""
        if named:
            times_file: Path | None = path.parent / named
            if not self.files.is_file(path.parent / named):
                raise NotFoundError(f"{path.name}: conf times_file {named!r}: no such file beside it "
                                    f"({self.files.shown(path.parent / named)})")
        else:
            times_file = find_times_file(path, self.files)
        if times_file is None:
            return np.arange(n) * period, None, [f"no times file found: timestamps are index x {period} s"]
        data = self.files.read_text_bytes(times_file)
        require_complete_last_line(times_file, data, names=("time_s",))
        times = load_table(times_file, data, 1, [0], names=("time_s",))[:, 0]
        require_finite(times_file, data, times, "time_s")
        if len(times) != n:
            line = line_of_row(data, n) if len(times) > n else data.count(b"\n") + 1
            raise ParseError(times_file, f"has {len(times)} timestamps but {path.name} has {n} poses", line=line)
        require_increasing(times_file, data, times, "time_s")
        return times, times_file, []

    @classmethod
    def companions(cls, path: Path, conf: Mapping[str, Any]) -> Sequence[Path]:
        """The times file conf names, else every place one may be (the first existing one is used)."""
        if conf.get("times_file"):
            return [path.parent / conf["times_file"]]
        return times_candidates(path)

    @classmethod
    def companion_folder(cls, path: Path) -> Path:
        """The dataset folder (``poses/`` and ``sequences/`` are both in it), or the folder above an
        estimator's results where the sequence's times file lies (the CLI may read that far)."""
        root = kitti_root(path)
        for candidate in times_candidates(path):
            if candidate.is_file():  # only chooses how far the CLI's opener reaches; it checks links itself
                return root if candidate.is_relative_to(root) else _common_folder(candidate, path)
        return root

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        if camera not in CAMERAS or not trajectory.meta.source_files:
            return None
        poses = Path(trajectory.meta.source_files[0])
        return kitti_root(poses) / "sequences" / sequence_id(poses) / f"image_{camera[-1]}"


def headings_from_rotations(rotations: np.ndarray) -> np.ndarray:
    """(N,) headings in degrees [0, 360) of the forward (z) axis of (N, 3, 3) camera-to-world rotations.

    Projected on the x–z ground plane with the first pose's forward (+z) as "north" and its right
    (+x) as "east", so turning right (clockwise seen from above, where −y is up) increases it.
    """
    forward = rotations[:, :, 2]
    return np.mod(np.degrees(np.arctan2(forward[:, 0], forward[:, 2])), 360.0)


def sequence_id(poses: Path) -> str:
    """The sequence number of a poses file: ``00`` for ``poses/00.txt`` or ``KITTI_00_gt.txt``."""
    if poses.stem.isdigit():
        return poses.stem
    match = re.search(r"(?<!\d)(\d{2})(?!\d)", poses.stem)
    return match.group(1) if match else poses.stem


def kitti_root(poses: Path) -> Path:
    """The dataset folder holding ``poses/`` and ``sequences/`` (the poses file's folder otherwise)."""
    return poses.parent.parent if poses.parent.name == "poses" else poses.parent


def times_candidates(poses: Path) -> list[Path]:
    """Where the times file of ``poses`` may be, in the order tried: ``sequences/NN/times.txt``
    (the official layout), ``time/NN.txt`` and ``times/NN.txt`` beside ``poses/``; siblings
    ``<name>_times.txt``, ``NN_times.txt``, ``times.txt``, and for an estimate named like
    ``KITTI_00_ORB.txt`` the ground truth's ``KITTI_00_gt_times.txt`` / ``KITTI_00_times.txt``
    (evo's layout); then, for an estimator's results (``results/<method>/data/NN.txt``, ...), the
    ``sequences/NN/times.txt`` or ``dataset/sequences/NN/times.txt`` of each of the four folders
    above the file."""
    root, seq = kitti_root(poses), sequence_id(poses)
    candidates = [root / "sequences" / seq / "times.txt", root / "time" / f"{seq}.txt",
                  root / "times" / f"{seq}.txt", poses.with_name(f"{poses.stem}_times.txt"),
                  poses.with_name(f"{seq}_times.txt"), poses.with_name("times.txt")]
    match = re.search(r"(?<!\d)\d{2}(?!\d)", poses.stem)
    if match and match.end() < len(poses.stem):
        prefix = poses.stem[:match.end()]
        candidates += [poses.with_name(f"{prefix}_gt_times.txt"), poses.with_name(f"{prefix}_times.txt")]
    for folder in list(poses.parents)[:4]:
        candidates += [folder / "sequences" / seq / "times.txt", folder / "dataset" / "sequences" / seq / "times.txt"]
    unique = list(dict.fromkeys(candidates))
    return [c for c in unique if c != poses]


#: Words of a file or folder name that say it holds ground truth.
GROUND_TRUTH_WORDS = ("gt", "groundtruth", "ground_truth", "ground-truth", "truth")


def is_ground_truth(poses: Path) -> bool:
    """Whether the name or location of ``poses`` says ground truth: a word of :data:`GROUND_TRUTH_WORDS`
    in its name or a folder's (``KITTI_00_gt.txt``, ``groundtruth/00.txt``), or the official layout
    ``poses/NN.txt`` (the dataset's ground truth, a two-digit name in a folder called ``poses``).
    Anything else (``KITTI_00_ORB.txt``, ``results/<method>/data/00.txt``) is an estimate."""
    if poses.parent.name == "poses" and re.fullmatch(r"\d{2}", poses.stem):
        return True
    names = [poses.stem, *(p.name for p in list(poses.parents)[:3])]
    words = {w for name in names for w in re.split(r"[_.\-\s]+", name.lower()) if w}
    joined = {name.lower() for name in names}
    return any(w in words or w in joined for w in GROUND_TRUTH_WORDS)


def pose_source(poses: Path) -> str:
    """The summary's ``pose_source`` of a KITTI-format file (see :func:`is_ground_truth`)."""
    if is_ground_truth(poses):
        return "ground-truth poses, one per image"
    return "estimated poses (an odometry result; its name and folder do not say ground truth), one per image"


def _common_folder(a: Path, b: Path) -> Path:
    """The deepest folder holding both paths."""
    parts = []
    for x, y in zip(a.parts, b.parts, strict=False):
        if x != y:
            break
        parts.append(x)
    return Path(*parts) if parts else Path(a.anchor or "/")


def find_times_file(poses: Path, files: ConfinedFiles = UNCONFINED) -> Path | None:
    """The first existing times file of ``poses`` among :func:`times_candidates`, or None.

    Raises:
        PathError: a candidate is a symlink leading outside what ``files`` allows.
    """
    return next((c for c in times_candidates(poses) if files.is_file(c)), None)


def _require_rotations(path: Path, data: bytes, rotations: np.ndarray) -> None:
    """Raise ParseError at the first (3, 3) block of ``rotations`` (N, 3, 3) that is not a rotation."""
    gram = rotations @ np.transpose(rotations, (0, 2, 1))
    error = np.abs(gram - np.eye(3)).max(axis=(1, 2))
    det = np.einsum("ij,ij->i", np.cross(rotations[:, 0], rotations[:, 1]), rotations[:, 2])
    bad = (error > ROTATION_TOLERANCE) | (det < 0)
    if bad.any():
        row = int(np.argmax(bad))
        raise ParseError(path, f"the 3x3 part is not a rotation matrix (|R·Rᵀ − I| = {error[row]:.3g})",
                         line=line_of_row(data, row), field="R")


def _numeric_head_rows(head: str, limit: int = 20) -> list[list[float]]:
    """Up to ``limit`` complete non-blank lines of ``head`` as float rows; [] if any is not numeric."""
    lines = head.splitlines()
    if lines and not head.endswith(("\n", "\r")) and len(lines) > 1:
        lines = lines[:-1]  # the head may end mid-line
    try:
        return [[float(v) for v in ln.split()] for ln in lines if ln.strip()][:limit]
    except ValueError:
        return []


def register(registry: Registry) -> None:
    registry.add_parser(KittiParser)
