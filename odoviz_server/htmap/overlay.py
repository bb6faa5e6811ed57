"""The HTMap overlay of a (sampled) trajectory: poses coloured by location, loops as segments.

HTMap runs on the *sampled* frames in sampling order (docs/htmap_reference.md §2), so image i of a result is
sampled pose i. Colours come from a fixed qualitative palette of :data:`PALETTE` (10 hues between 40° and
320°, leaving red to the loop segments, :data:`LOOP_RGB`), ordered so that neighbouring palette entries
lie at least 93° apart in hue, with alternating brightness. Location l prefers entry ``l mod 10``; a
greedy colouring in id order then moves a location off its preferred entry when a neighbour already
holds it. Neighbours are locations l and l + 1, and any two locations that follow each other along the
trajectory (a loop that jumps back to an old location included). So both kinds of neighbours always get
different colours, and the result depends on ``img2loc`` only (deterministic). When a location has 10 or
more neighbours, extra colours (darker, golden-angle hues) are used.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.evaluate import check_img2loc
from odoviz_server.htmap.loops import Loops

LOOP_RGB = (255, 0, 0)
_HUES_DEG = np.linspace(40.0, 320.0, 10)
_ORDER = [(3 * k) % 10 for k in range(10)]  # steps of 3 hues (~93°) between neighbours in the palette


def _rgb(h_deg: float, s: float, v: float) -> tuple[int, int, int]:
    r, g, b = colorsys.hsv_to_rgb(h_deg / 360.0, s, v)
    return round(r * 255), round(g * 255), round(b * 255)


#: (10, 3) uint8 palette, in the order locations use it.
PALETTE = np.array([_rgb(_HUES_DEG[k], 0.85, 0.95 if p % 2 == 0 else 0.72) for p, k in enumerate(_ORDER)],
                   np.uint8)
PALETTE_HUES_DEG = _HUES_DEG[_ORDER]


def extra_colour(index: int) -> tuple[int, int, int]:
    """Colour of palette index ``index >= len(PALETTE)``: golden-angle hues in [40°, 320°], darker."""
    h = 40.0 + ((index - len(PALETTE)) * 0.6180339887 % 1.0) * 280.0
    return _rgb(h, 0.65, 0.5 if index % 2 else 0.62)


def location_colour_indices(img2loc: np.ndarray) -> np.ndarray:
    """(L,) int64 palette index per location id 0 … max(img2loc) (see the module docstring)."""
    locs = check_img2loc(img2loc)
    n_loc = int(locs.max()) + 1 if locs.size else 0
    a, b = locs[:-1], locs[1:]
    moved = a != b
    ids = np.arange(max(n_loc - 1, 0), dtype=np.int64)
    lo = np.concatenate([np.minimum(a[moved], b[moved]), ids])
    hi = np.concatenate([np.maximum(a[moved], b[moved]), ids + 1])
    width = max(n_loc, 1)
    edges = np.unique(hi * width + lo)  # sorted by the later location of each edge, then the earlier
    earlier = (edges % width).tolist()
    ptr = np.searchsorted(edges // width, np.arange(n_loc + 1)).tolist()
    k = len(PALETTE)
    colour: list[int] = []
    for loc in range(n_loc):
        used = {colour[e] for e in earlier[ptr[loc]:ptr[loc + 1]]}  # only earlier ids are coloured yet
        pick = next((c for d in range(k) if (c := (loc + d) % k) not in used), None)
        if pick is None:
            pick = next(c for c in range(k, k + len(used) + 1) if c not in used)
        colour.append(pick)
    return np.array(colour, np.int64)


def colour_table(indices: np.ndarray) -> np.ndarray:
    """(L,) palette indices → (L, 3) uint8 RGB."""
    idx = np.asarray(indices, np.int64)
    out = PALETTE[np.minimum(idx, len(PALETTE) - 1)].copy()
    for i in np.flatnonzero(idx >= len(PALETTE)):
        out[i] = extra_colour(int(idx[i]))
    return out


def location_colours(img2loc: np.ndarray) -> np.ndarray:
    """(N,) location ids → (N, 3) uint8 RGB per pose."""
    locs = check_img2loc(img2loc)
    return colour_table(location_colour_indices(locs))[locs]


def check_pose_count(n_images: int, n_poses: int, source: Path | str | None = None) -> None:
    """Raise unless the result's image count equals the trajectory's sampled pose count.

    Raises:
        ParseError naming ``source`` (the result file) when given, else ConfError; both give both numbers.
    """
    if n_images == n_poses:
        return
    reason = (f"the HTMap result has {n_images} images but the trajectory has {n_poses} sampled poses "
              "(HTMap must run on the sampled frames, in sampling order)")
    if source is not None:
        raise ParseError(source, reason)
    raise ConfError(reason)


@dataclass(frozen=True, eq=False)
class Overlay:
    """What the viewer draws.

    Attributes:
        colours_rgb: (N, 3) uint8 colour of each sampled pose, by location.
        locations: (N,) int32 location id of each sampled pose.
        segments: (M, 2) int64 (query i, match j) sampled-pose indices of each loop, drawn in :data:`LOOP_RGB`.
        segment_poses: (M, 2) int64 the same as positions in the full trajectory, when the sampling
            (``sample_index``) was given, else None.
    """

    colours_rgb: np.ndarray
    locations: np.ndarray
    segments: np.ndarray
    segment_poses: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("colours_rgb", "locations", "segments", "segment_poses"):
            a = getattr(self, name)
            if a is not None and a.flags.writeable:
                a = a.copy()
                a.flags.writeable = False
                object.__setattr__(self, name, a)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready lists."""
        return {"n_images": len(self.locations), "colours_rgb": self.colours_rgb.tolist(),
                "locations": self.locations.tolist(), "segments": self.segments.tolist(),
                "segment_poses": None if self.segment_poses is None else self.segment_poses.tolist(),
                "loop_rgb": list(LOOP_RGB)}


def loop_segments(loops: Loops) -> np.ndarray:
    """(M, 2) int64 (query i, match j) of every loop pair, in query order."""
    return np.column_stack([loops.query, loops.match]).astype(np.int64).reshape(-1, 2)


def build_overlay(img2loc: np.ndarray, loops: Loops, *, n_poses: int | None = None,
                  sample_index: np.ndarray | None = None, source: Path | str | None = None) -> Overlay:
    """The overlay of a result on a sampled trajectory.

    Args:
        img2loc: (N,) location id per image; ``loops`` must cover the same N images.
        n_poses: the trajectory's sampled pose count, checked against N.
        sample_index: (N,) int positions of the sampled poses in the full trajectory (sampling order),
            to give ``segment_poses``; its length is checked against N too.
        source: the result file, named in the error when the counts differ.
    """
    locs = check_img2loc(img2loc)
    if loops.n_images != len(locs):
        raise ConfError(f"img2loc has {len(locs)} images but the loops cover {loops.n_images}")
    if n_poses is not None:
        check_pose_count(len(locs), n_poses, source)
    seg = loop_segments(loops)
    poses = None
    if sample_index is not None:
        idx = np.asarray(sample_index)
        if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
            raise ConfError(f"sample_index must be a 1-D integer array, got {idx.dtype} {idx.shape}")
        check_pose_count(len(locs), len(idx), source)
        poses = idx.astype(np.int64)[seg]
    return Overlay(location_colours(locs), locs.astype(np.int32), seg, poses)
