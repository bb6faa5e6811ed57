"""NVM_V3 bundler files (VisualSFM, CMU Seasons, Aachen Day-Night): cameras as poses, points as a cloud.

Layout (fields split on any whitespace; blank lines ignored)::

    NVM_V3 [options]
    <camera count>
    <image> <focal> <qw> <qx> <qy> <qz> <cx> <cy> <cz> <radial distortion> 0      (per camera)
    <point count>
    <x> <y> <z> <r> <g> <b> <n> (<image index> <feature index> <u> <v>) × n       (per point)
    ... more models (camera count, cameras, point count, points) ...
    0                                                                            (ends the models)
    anything (PLY notes, comments): ignored

The quaternion is the world-to-camera rotation and ``c`` the camera centre, so a pose's position is
``c`` and its orientation the inverse rotation (camera to world). NVM has no times: timestamps are
the camera index (seconds), and no ground plane or north: headings are None. Conf ``model`` picks
one model (0-based) or all (``-1``, concatenated, each in its own unaligned frame).

Images: the camera's name is relative to an image folder, the first that exists of
``<d>/images/<file stem>`` then ``<d>/images`` for ``d`` = the file's folder and up to three
folders above it (CMU Seasons keeps ``images/<slice>/…`` three levels above ``<slice>.nvm``);
otherwise the file's own folder.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.io.confined import UNCONFINED, ConfinedFiles
from odoviz_server.io.textio import data_lines, is_number
from odoviz_server.model.parser_base import Offsets, Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.trajectory import PointCloud, Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

HEADER = "NVM_V3"
CAMERA_FIELDS = 11
#: Quaternions are normalised; one this far from unit length is a corrupt line, not rounding.
QUATERNION_TOLERANCE = 1e-2


@dataclass
class NvmModel:
    """One model: its cameras and points, as read (shapes in the field comments)."""

    names: list[str] = field(default_factory=list)
    cameras: list[list[float]] = field(default_factory=list)  # (C, 9): focal, qw qx qy qz, cx cy cz, radial
    xyz: list[list[float]] = field(default_factory=list)  # (P, 3)
    rgb: list[list[int]] = field(default_factory=list)  # (P, 3)


class NvmParser(Parser):
    """NVM_V3 models: one pose per camera, the 3D points as the trajectory's point cloud."""

    name = "nvm"
    version = "1"
    description = "NVM_V3 bundler file (VisualSFM, CMU Seasons): cameras as poses, 3D points as a point cloud"
    dataset = "CMU Seasons / NVM_V3"
    path_keywords = ("cmu_seasons", "nvm")
    file_patterns = ("*.nvm",)
    cameras = ("image",)
    #: model: which model to load (0-based), -1 for all; load_points: read the 3D points too.
    default_conf = {"model": 0, "load_points": True}
    # The original tool's CMU view (docs/methods.md §5: swap and invert axes) targeted Three.js's y-up
    # world. NVM frames are arbitrary; with no real CMU Seasons file here the model frame is taken
    # as z-up (ground x–y) and shown as it is; the offsets panel turns other frames upright.
    default_offsets = Offsets()
    # SfM cameras are already key frames (CMU Seasons: a car-mounted pair every metre or so) and
    # VisualSFM models may be unscaled, so keep nearly all of them; no heading, so no angle rule.
    default_sampling = SamplingDefaults(every_m=1.0)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        first = next((ln.split() for ln in head.splitlines() if ln.strip()), [])
        return 0.9 if first and first[0] == HEADER else 0.0

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        conf = self.resolve_conf(conf)
        which, load_points = conf["model"], conf["load_points"]
        if which < -1:
            raise ConfError(f"parser 'nvm': model must be a model index >= 0, or -1 for all; got {which}")
        models = read_models(path, which, load_points, self.files)
        if which >= len(models):
            raise ConfError(f"parser 'nvm': model {which} asked for, but {path.name} has {len(models)} model(s)")
        chosen = models if which == -1 else [models[which]]
        progress(0.9, "models read")
        return self._trajectory(path, chosen, which, len(models), load_points)

    def _trajectory(self, path: Path, models: list[NvmModel], which: int, total: int,
                    load_points: bool) -> Trajectory:
        """The chosen models' cameras as poses (camera index as time) with their points."""
        cams = np.array([c for m in models for c in m.cameras], dtype=np.float64).reshape(-1, 9)
        world_to_camera = cams[:, 1:5] / np.linalg.norm(cams[:, 1:5], axis=1, keepdims=True)
        # Camera-to-world is the inverse rotation: the conjugate of the unit quaternion (w ≥ 0 kept).
        camera_to_world = world_to_camera * np.array([1.0, -1.0, -1.0, -1.0])
        camera_to_world *= np.where(camera_to_world[:, :1] < 0, -1.0, 1.0)
        cloud = None
        if load_points:
            xyz = np.array([p for m in models for p in m.xyz], dtype=np.float64).reshape(-1, 3)
            rgb = np.array([c for m in models for c in m.rgb], dtype=np.uint8).reshape(-1, 3)
            cloud = PointCloud(xyz_m=xyz, rgb=rgb)
        label = "all models" if which == -1 else f"model {which}"
        notes = [f"{total} model(s) in the file; loaded {label}",
                 "NVM has no timestamps: timestamps are the camera index (seconds)"]
        if which == -1 and total > 1:
            notes.append("each model has its own frame: models are not aligned with each other")
        return Trajectory(
            timestamps_s=np.arange(len(cams), dtype=np.float64),
            positions_xyz_m=cams[:, 5:8],
            orientations_wxyz=camera_to_world,
            images={"image": np.array([n for m in models for n in m.names], dtype=np.str_)},
            point_cloud=cloud,
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame=f"NVM {label} world frame",
                                pose_source="SfM cameras, one per image", notes=tuple(notes)),
        )

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        if camera != "image" or not trajectory.meta.source_files:
            return None
        nvm = Path(trajectory.meta.source_files[0])
        for folder in [nvm.parent, *nvm.parent.parents][:4]:
            for candidate in (folder / "images" / nvm.stem, folder / "images"):
                # Folders above the data root do not exist for self.files; a planted link is refused.
                if self.files.is_dir(candidate):
                    return candidate
        return nvm.parent


def read_models(path: Path, which: int = -1, load_points: bool = True,
                files: ConfinedFiles = UNCONFINED) -> list[NvmModel]:
    """Every model of the NVM file ``path`` (read through ``files``); cameras and points are filled in
    only for model ``which`` (-1 = all); the other models' camera lines are checked, their points only
    counted.

    Raises:
        ParseError naming the line of a wrong header, count, camera or point line.
    """
    lines = _Lines(path, files.read_text(path))
    number, fields = lines.next("the NVM_V3 header")
    if fields[0] != HEADER:
        hint = " (NVM_V3_R9T rotation matrices are not supported)" if fields[0].startswith(HEADER) else ""
        raise ParseError(path, f"first line must start with {HEADER}, found {fields[0][:40]!r}{hint}", line=number)
    models: list[NvmModel] = []
    while True:
        count = lines.count("camera count", allow_end=bool(models))
        if count is None or count == 0:
            break
        wanted = which in (-1, len(models))
        model = NvmModel()
        for _ in range(count):
            # Camera lines are few: check them in every model, keep them only in the wanted ones.
            number, fields = lines.next("a camera line")
            _add_camera(path, number, fields, model if wanted else NvmModel())
        for _ in range(lines.count("point count") or 0):
            number, fields = lines.next("a point line")
            if wanted and load_points:
                _add_point(path, number, fields, len(model.names), model)
        models.append(model)
    if not models:
        raise ParseError(path, "the file holds no model (camera count 0 right after the header)")
    return models


def _add_camera(path: Path, number: int, fields: list[str], model: NvmModel) -> None:
    """Append one camera line ``<image> <focal> <qw qx qy qz> <cx cy cz> <radial> 0`` to ``model``."""
    if len(fields) != CAMERA_FIELDS:
        raise ParseError(path, f"a camera line has {CAMERA_FIELDS} fields, found {len(fields)}", line=number)
    values = _floats(path, number, fields[1:10], "camera")
    norm = float(np.linalg.norm(values[1:5]))
    if abs(norm - 1.0) > QUATERNION_TOLERANCE:
        raise ParseError(path, f"quaternion is not unit length (|q| = {norm:.4g})", line=number, field="qw qx qy qz")
    model.names.append(fields[0])
    model.cameras.append(values)


def _add_point(path: Path, number: int, fields: list[str], cameras: int, model: NvmModel) -> None:
    """Append one point line ``x y z r g b n (img feat u v)×n`` to ``model``."""
    if len(fields) < 7:
        raise ParseError(path, f"a point line has at least 7 fields, found {len(fields)}", line=number)
    xyz = _floats(path, number, fields[:3], "point xyz")
    rgb = _ints(path, number, fields[3:7], "point rgb and measurement count")
    if any(not 0 <= c <= 255 for c in rgb[:3]):
        raise ParseError(path, f"colour {rgb[:3]} is outside 0..255", line=number, field="rgb")
    if len(fields) != 7 + 4 * rgb[3]:
        raise ParseError(path, f"{rgb[3]} measurements need {7 + 4 * rgb[3]} fields, found {len(fields)}",
                         line=number)
    images = _ints(path, number, fields[7::4], "measurement image index")
    if any(not 0 <= i < cameras for i in images):
        raise ParseError(path, f"a measurement refers to image {max(images)}, the model has {cameras} cameras",
                         line=number, field="measurement image index")
    _floats(path, number, [f for k, f in enumerate(fields[7:]) if k % 4], "measurement")
    model.xyz.append(xyz)
    model.rgb.append(rgb[:3])


def _floats(path: Path, number: int, fields: list[str], what: str) -> list[float]:
    """``fields`` as finite floats, or ParseError at line ``number``."""
    try:
        values = [float(f) for f in fields]
    except ValueError:
        bad = next(f for f in fields if not is_number(f))
        raise ParseError(path, f"not a number: {bad[:40]!r}", line=number, field=what) from None
    if not np.all(np.isfinite(values)):
        raise ParseError(path, "not a finite number (NaN or inf)", line=number, field=what)
    return values


def _ints(path: Path, number: int, fields: list[str], what: str) -> list[int]:
    """``fields`` as integers, or ParseError at line ``number``."""
    values = [_int_or_none(f) for f in fields]
    if None in values:
        bad = fields[values.index(None)]
        raise ParseError(path, f"not an integer: {bad[:40]!r}", line=number, field=what)
    return [v for v in values if v is not None]


def _int_or_none(text: str) -> int | None:
    """``text`` as a plain ASCII integer (no underscores, no other scripts' digits), else None."""
    digits = text[1:] if text[:1] in "+-" else text
    return int(text) if digits.isascii() and digits.isdigit() else None


class _Lines:
    """The non-blank lines of a file as (line number, fields), with errors naming the line."""

    def __init__(self, path: Path, text: str) -> None:
        self.path = path
        self._lines: Iterator[tuple[int, str]] = data_lines(text)
        self._last = 0

    def next(self, what: str) -> tuple[int, list[str]]:
        """The next line; ParseError "unexpected end" when there is none."""
        item = next(self._lines, None)
        if item is None:
            raise ParseError(self.path, f"unexpected end of file: expected {what}", line=self._last + 1)
        self._last = item[0]
        return item[0], item[1].split()

    def count(self, what: str, allow_end: bool = False) -> int | None:
        """The next line as a single non-negative integer; None at the end of file if ``allow_end``."""
        item = next(self._lines, None)
        if item is None:
            if allow_end:
                return None
            raise ParseError(self.path, f"unexpected end of file: expected the {what}", line=self._last + 1)
        self._last, fields = item[0], item[1].split()
        if len(fields) != 1 or _int_or_none(fields[0]) is None or fields[0].startswith("-"):
            raise ParseError(self.path, f"expected the {what} (one integer), found {item[1][:40]!r}",
                             line=item[0], field=what)
        return int(fields[0])


def register(registry: Registry) -> None:
    registry.add_parser(NvmParser)
