"""New College and City Centre ``ImageCollectionCoordinates.txt``: ``<image name> <x> <y>`` per line (metres).

The images were taken every ~1.5 m by a pan-tilt camera that alternately looked right and left, so
consecutive lines alternate between the two sides (the first line is the right one, as in the
original OdoViz; conf ``first_camera`` flips that). One pose per line; three cameras:

* ``pan_tilt``: every pose's own image (the default view);
* ``right`` / ``left``: the image only on the poses taken looking that way ("" on the others).

The file has no timestamps: pose ``i`` gets ``i`` seconds (a note says so). Rows ``NaN NaN`` are
images without a position fix: they are kept with ``valid = False`` (and NaN positions) rather than
dropped. Images live in ``Images/`` beside the file.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.io.textio import data_lines, is_number, line_of_row, load_table
from odoviz_server.model.parser_base import Parser, Progress, SamplingDefaults, no_progress
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.registry import Registry

COLUMNS = ("image", "x", "y")
CAMERAS = ("pan_tilt", "left", "right")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".bmp")


class NewCollegeParser(Parser):
    """New College / City Centre image coordinates (``ImageCollectionCoordinates.txt``)."""

    name = "new_college"
    version = "1"
    description = "New College / City Centre ImageCollectionCoordinates.txt: '<image> <x> <y>' per line, metres"
    dataset = "New College / City Centre"
    path_keywords = ("new_college", "city_centre")
    file_patterns = ("ImageCollectionCoordinates.txt",)
    cameras = CAMERAS
    #: first_camera: the side ("right" or "left") the first line's image looks at; lines alternate.
    default_conf = {"first_camera": "right"}
    default_sampling = SamplingDefaults(every_m=4.0)

    @classmethod
    def sniff(cls, path: Path, head: str) -> float:
        lines = head.splitlines()
        if len(lines) > 1 and not head.endswith(("\n", "\r")):
            lines = lines[:-1]  # the head may end mid-line
        rows = [ln.split() for ln in lines if ln.strip()][:20]
        if not rows or not all(len(r) == 3 and _is_name(r[0]) and is_number(r[1]) and is_number(r[2])
                               for r in rows):
            return 0.0
        return 0.8 if all(r[0].lower().endswith(IMAGE_SUFFIXES) for r in rows) else 0.5

    def load(self, path: Path, conf: Mapping[str, Any], progress: Progress = no_progress) -> Trajectory:
        first = self.resolve_conf(conf)["first_camera"]
        if first not in ("left", "right"):
            raise ConfError(f"parser 'new_college': first_camera must be 'left' or 'right', got {first!r}")
        data = self.files.read_text_bytes(path)
        xy = load_table(path, data, 3, [1, 2], names=COLUMNS)
        names = np.array([line.split()[0] for _, line in data_lines(data)])
        no_fix = _no_fix_rows(path, data, xy)
        n = len(xy)
        positions = np.column_stack([xy, np.where(no_fix, np.nan, 0.0)])
        sides = np.where(np.arange(n) % 2 == 0, first, "left" if first == "right" else "right")
        images = {"pan_tilt": names, **{side: np.where(sides == side, names, "") for side in ("left", "right")}}
        notes = ["no timestamps in the file: timestamps are the pose index (seconds)"]
        if no_fix.any():
            notes.append(f"{int(no_fix.sum())} images have no position (NaN NaN): kept, flagged invalid")
        return Trajectory(
            timestamps_s=np.arange(n, dtype=np.float64),
            positions_xyz_m=positions,
            images=images,
            valid=~no_fix,
            meta=TrajectoryMeta(dataset=self.dataset, parser=self.name, parser_version=self.version,
                                source_files=(str(path),), frame="New College local metric frame (x, y), z = 0",
                                pose_source="one pose per image", notes=tuple(notes)),
        )

    def image_root(self, trajectory: Trajectory, camera: str) -> Path | None:
        if camera not in CAMERAS or not trajectory.meta.source_files:
            return None
        return Path(trajectory.meta.source_files[0]).parent / "Images"


def _no_fix_rows(path: Path, data: bytes, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: rows whose x and y are both NaN (no fix). Raises ParseError on a half-NaN row or inf."""
    nan = np.isnan(xy)
    bad = (nan[:, 0] != nan[:, 1]) | np.isinf(xy).any(axis=1)
    if bad.any():
        row = int(np.argmax(bad))
        raise ParseError(path, "x and y must both be numbers, or both NaN (no fix)", line=line_of_row(data, row),
                         field="x, y")
    return nan[:, 0]


def _is_name(text: str) -> bool:
    """An image name: not itself a number (tells this format from 3-column numeric tables)."""
    return not is_number(text)


def register(registry: Registry) -> None:
    registry.add_parser(NewCollegeParser)
