"""Pure geometry of the 3D view (docs/methods.md §5): view offsets, time on z, re-centring, colours,
decimation, picking and the follow camera. numpy only: no viser, no I/O.

Frames:
    * *data frame*: a trajectory's ``positions_xyz_m`` (ENU for GPS datasets, the dataset's own
      frame otherwise; see ``Trajectory.meta.frame``).
    * *view frame*: the data frame after :func:`apply_offsets`; the viewer treats its z as up.
    * *scene frame*: the view frame after :func:`lift` and re-centring on a local ``origin``
      (:func:`scene_positions`): small float32 numbers, as viser needs (docs/viser_notes.md §3).
"""

from __future__ import annotations

import colorsys
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.model.parser_base import Offsets
from odoviz_server.model.trajectory import Trajectory

AXES = ("x", "y", "z")
LIFT_MODES = ("time", "index", "flat", "altitude")
#: Rotation edits in the GUI snap to multiples of this (docs/methods.md §5).
SNAP_DEG = 45.0

Vec3 = tuple[float, float, float]
Flags3 = tuple[bool, bool, bool]


# -- offsets -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ViewOffsets:
    """How the data frame is placed in the view frame; see :func:`apply_offsets` for the order.

    Attributes:
        position_m: (x, y, z) translation added last, metres of the view frame.
        rotation_deg: (x, y, z) rotation angles about the view axes, degrees.
        invert_position: per axis, negate that coordinate of the data (after the swap).
        invert_rotation: per axis, negate that rotation angle (after the rotation swap).
        swap_position: two axis numbers (0 = x, 1 = y, 2 = z) whose coordinates are exchanged, or None.
        swap_rotation: two axis numbers whose rotation angles are exchanged, or None.
        scale: uniform scale (> 0) applied after the rotation, before the translation.
    Raises:
        ConfError: on construction, for a wrong length, a non-finite number, a bad axis pair or a
            scale that is not > 0.
    """

    position_m: Vec3 = (0.0, 0.0, 0.0)
    rotation_deg: Vec3 = (0.0, 0.0, 0.0)
    invert_position: Flags3 = (False, False, False)
    invert_rotation: Flags3 = (False, False, False)
    swap_position: tuple[int, int] | None = None
    swap_rotation: tuple[int, int] | None = None
    scale: float = 1.0

    def __post_init__(self) -> None:
        put = object.__setattr__
        put(self, "position_m", _vec3(self.position_m, "position_m"))
        put(self, "rotation_deg", _vec3(self.rotation_deg, "rotation_deg"))
        put(self, "invert_position", _flags3(self.invert_position, "invert_position"))
        put(self, "invert_rotation", _flags3(self.invert_rotation, "invert_rotation"))
        put(self, "swap_position", _axis_pair(self.swap_position, "swap_position"))
        put(self, "swap_rotation", _axis_pair(self.swap_rotation, "swap_rotation"))
        if not _is_number(self.scale) or not self.scale > 0:
            raise ConfError(f"offsets: scale must be a finite number > 0, got {self.scale!r}")
        put(self, "scale", float(self.scale))

    @classmethod
    def from_parser(cls, offsets: Offsets) -> ViewOffsets:
        """The viewer's form of a parser's :class:`~odoviz_server.model.parser_base.Offsets` (axis names -> numbers)."""
        return cls(position_m=offsets.position_m, rotation_deg=offsets.rotation_deg,
                   invert_position=offsets.invert_position, invert_rotation=offsets.invert_rotation,
                   swap_position=_axis_pair(offsets.swap_position, "swap_position"),
                   swap_rotation=_axis_pair(offsets.swap_rotation, "swap_rotation"), scale=offsets.scale)

    def snapped(self) -> ViewOffsets:
        """A copy whose rotation angles are rounded to the nearest multiple of 45°."""
        a, b, c = (SNAP_DEG * round(v / SNAP_DEG) + 0.0 for v in self.rotation_deg)  # + 0.0: no -0.0
        return dataclasses.replace(self, rotation_deg=(a, b, c))

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict: lists for the triples, ``[i, j]`` axis numbers or None for the swaps."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ViewOffsets:
        """The inverse of :meth:`to_dict`; missing keys take their defaults, swaps may name axes
        (``["y", "z"]``). Raises ConfError for unknown keys or bad values."""
        if not isinstance(data, Mapping):
            raise ConfError(f"offsets must be an object, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfError(f"offsets: unknown key(s) {', '.join(map(str, unknown))} (known: {', '.join(sorted(known))})")
        return cls(**data)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool) and math.isfinite(v)


def _vec3(v: Any, name: str) -> Vec3:
    if not isinstance(v, Sequence | np.ndarray) or len(v) != 3 or not all(_is_number(c) for c in v):
        raise ConfError(f"offsets: {name} must be 3 finite numbers, got {v!r}")
    return float(v[0]), float(v[1]), float(v[2])


def _flags3(v: Any, name: str) -> Flags3:
    if not isinstance(v, Sequence | np.ndarray) or len(v) != 3 or not all(isinstance(c, bool | np.bool_) for c in v):
        raise ConfError(f"offsets: {name} must be 3 booleans, got {v!r}")
    return bool(v[0]), bool(v[1]), bool(v[2])


def _axis_pair(v: Any, name: str) -> tuple[int, int] | None:
    if v is None:
        return None
    axes = [AXES.index(a) if isinstance(a, str) and a in AXES else a for a in v] if isinstance(v, list | tuple) else []
    ok = len(axes) == 2 and all(isinstance(a, int) and not isinstance(a, bool) and 0 <= a <= 2 for a in axes)
    if not ok or axes[0] == axes[1]:
        raise ConfError(f"offsets: {name} must be None or two different axes (0-2 or 'x'/'y'/'z'), got {v!r}")
    return axes[0], axes[1]


def _jsonable(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def _swapped(values: np.ndarray, pair: tuple[int, int] | None) -> np.ndarray:
    """``values`` (..., 3) with the columns of ``pair`` exchanged (a copy)."""
    out = np.array(values, np.float64)
    if pair is not None:
        i, j = pair
        out[..., [i, j]] = out[..., [j, i]]
    return out


def _cos_sin(deg: float) -> tuple[float, float]:
    """cos and sin of ``deg`` degrees, exact at multiples of 90° (so -180° about y is an exact flip)."""
    quarter = deg / 90.0
    if quarter == round(quarter):
        return ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))[int(round(quarter)) % 4]
    rad = math.radians(deg)
    return math.cos(rad), math.sin(rad)


def rotation_matrix(offsets: ViewOffsets) -> np.ndarray:
    """(3, 3) rotation of :func:`apply_offsets` step 3: R = Rz(c)·Ry(b)·Rx(a), i.e. about the fixed
    x axis first, then y, then z, by the angles (a, b, c) after ``swap_rotation`` and ``invert_rotation``."""
    angles = _swapped(np.array(offsets.rotation_deg), offsets.swap_rotation)
    a, b, c = (-v if inv else v for v, inv in zip(angles, offsets.invert_rotation, strict=True))
    (ca, sa), (cb, sb), (cc, sc) = _cos_sin(a), _cos_sin(b), _cos_sin(c)
    rx = np.array([[1, 0, 0], [0, ca, -sa], [0, sa, ca]])
    ry = np.array([[cb, 0, sb], [0, 1, 0], [-sb, 0, cb]])
    rz = np.array([[cc, -sc, 0], [sc, cc, 0], [0, 0, 1]])
    return rz @ ry @ rx


def offsets_matrix(offsets: ViewOffsets) -> np.ndarray:
    """(3, 3) linear part L of :func:`apply_offsets` (view = L·data + position_m): scale · R · S · P
    with P the swap permutation and S the inversion signs. det(L) < 0 when it mirrors (one swap or
    an odd number of inversions), in which case orientations cannot be carried over as rotations."""
    perm = _swapped(np.eye(3), offsets.swap_position)
    signs = np.diag([-1.0 if inv else 1.0 for inv in offsets.invert_position])
    return offsets.scale * rotation_matrix(offsets) @ signs @ perm


def apply_offsets(xyz: np.ndarray, offsets: ViewOffsets) -> np.ndarray:
    """Data-frame points to the view frame, in this order:

    1. swap the two coordinates named by ``swap_position``;
    2. negate the coordinates flagged in ``invert_position``;
    3. rotate by :func:`rotation_matrix` (angles swapped by ``swap_rotation``, negated by
       ``invert_rotation``, applied about x, then y, then z);
    4. multiply by ``scale``;
    5. add ``position_m``.

    E.g. RobotCar's default (swap y/z, invert y) maps (1, 2, 3) to (1, -3, 2); KITTI's (-180° about y)
    maps (1, 2, 3) to (-1, 2, -3).

    Args:
        xyz: (N, 3) points, metres; NaN rows stay NaN.
    Returns:
        (N, 3) float64 points in the view frame.
    """
    out = np.asarray(xyz, np.float64).reshape(-1, 3) @ offsets_matrix(offsets).T
    out += np.array(offsets.position_m)  # in place: one (N, 3) array allocated, not two
    return out


# -- time on z and the scene frame -----------------------------------------------------------------
def lift(xyz: np.ndarray, times_s: np.ndarray, indices: np.ndarray, mode: str, rate: float,
         t0_s: float | None = None) -> np.ndarray:
    """View-frame points with z replaced so that traversals separate vertically (docs/methods.md §5).

    Modes: ``"time"``: z = (t - t0)·rate (rate in m/s; t0 = ``t0_s`` or the first finite time),
    ``"index"``: z = index·rate (m per pose), ``"flat"``: z = 0, ``"altitude"``: z unchanged.

    Args:
        xyz: (N, 3) view-frame points. times_s: (N,) seconds. indices: (N,) pose indices.
    Returns:
        (N, 3) float64, a new array.
    Raises:
        ConfError: unknown mode or a non-finite rate.
    """
    _check_lift(mode, rate)
    return _lift_in_place(np.array(xyz, np.float64).reshape(-1, 3), times_s, indices, mode, rate, t0_s)


def _check_lift(mode: str, rate: float) -> None:
    if mode not in LIFT_MODES:
        raise ConfError(f"lift mode must be one of {', '.join(LIFT_MODES)}, got {mode!r}")
    if not _is_number(rate):
        raise ConfError(f"lift rate must be a finite number, got {rate!r}")


def _lift_in_place(out: np.ndarray, times_s: np.ndarray, indices: np.ndarray, mode: str, rate: float,
                   t0_s: float | None) -> np.ndarray:
    """:func:`lift` writing into ``out`` (N, 3) float64, which it returns."""
    if mode == "time":
        times = np.asarray(times_s, np.float64)
        finite = np.isfinite(times)
        start = t0_s if t0_s is not None else (float(times[finite.argmax()]) if finite.any() else 0.0)
        out[:, 2] = (times - start) * rate
    elif mode == "index":
        out[:, 2] = np.asarray(indices, np.float64) * rate
    elif mode == "flat":
        out[:, 2] = 0.0
    return out


def scene_positions(trajectory: Trajectory, offsets: ViewOffsets, mode: str, rate: float,
                    origin: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scene-frame positions of a trajectory's poses: :func:`apply_offsets`, :func:`lift`, minus ``origin``.

    Invalid poses (``trajectory.valid`` False) and poses with a non-finite coordinate come out as
    NaN rows; drop them (``np.isfinite(p).all(1)``) before handing arrays to viser, whose three.js
    client would compute NaN bounding spheres.

    Args:
        origin: (3,) view-frame point that becomes the scene origin; share one between trajectories
            shown together. None: the mean x and y of the valid lifted poses, and for z their mean in
            ``"altitude"`` mode but 0 in the others (their z is already local: time-lifted tracks start
            on the ground grid). No valid pose: (0, 0, 0).
    Returns:
        (positions (N, 3) float32, origin (3,) float64). The subtraction is done in float64.
    """
    _check_lift(mode, rate)
    # One (N, 3) float64 buffer transformed in place: 1M poses take ~0.1 s, not ~0.5 s of page faults.
    local = _lift_in_place(apply_offsets(trajectory.positions_xyz_m, offsets), trajectory.timestamps_s,
                           trajectory.indices, mode, rate, None)
    good = np.asarray(trajectory.valid, bool) & np.isfinite(local).all(axis=1)
    centre = _mean_rows(local, good, zero_z=mode != "altitude") if origin is None \
        else np.asarray(origin, np.float64).reshape(3).copy()
    local -= centre
    local[~good] = np.nan
    return local.astype(np.float32), centre


def _mean_rows(xyz: np.ndarray, good: np.ndarray, zero_z: bool) -> np.ndarray:
    """(3,) mean of the rows ``good`` of ``xyz`` ((0, 0, 0) when none), z set to 0 if ``zero_z``;
    column sums of a masked copy, several times faster than boolean indexing of (N, 3)."""
    centre = np.zeros(3)
    count = int(good.sum())
    if count:
        for i in range(3):
            centre[i] = np.add.reduce(np.where(good, xyz[:, i], 0.0)) / count
    if zero_z:
        centre[2] = 0.0
    return centre


# -- colours ---------------------------------------------------------------------------------------
RGB = tuple[int, int, int]
#: Start hues (degrees) of the palettes after the first (red -> orange): far from it and each other.
_PALETTE_HUES = (210.0, 120.0, 285.0, 180.0, 330.0, 60.0, 250.0, 150.0)
#: Viridis at 0, 1/8, ..., 1 (the 9-step table of the viridis colour map), RGB.
VIRIDIS_ANCHORS = np.array([
    (68, 1, 84), (71, 45, 123), (59, 82, 139), (44, 114, 142), (33, 144, 140),
    (39, 173, 129), (93, 200, 99), (170, 220, 50), (253, 231, 37)], np.float64)


def gradient_colors(n: int, start_rgb: RGB = (255, 0, 0), end_rgb: RGB = (255, 165, 0)) -> np.ndarray:
    """(n, 3) uint8 colours going linearly from ``start_rgb`` (pose 0) to ``end_rgb`` (pose n-1)."""
    if n < 0:
        raise ConfError(f"gradient_colors: n must be >= 0, got {n}")
    t = np.linspace(0.0, 1.0, n)[:, None] if n > 1 else np.zeros((n, 1))
    start, end = np.array(start_rgb, np.float64), np.array(end_rgb, np.float64)
    return np.rint(start + t * (end - start)).clip(0, 255).astype(np.uint8)


def trajectory_palette(k: int) -> tuple[RGB, RGB]:
    """(start_rgb, end_rgb) of the k-th trajectory shown: k = 0 red -> orange (docs/methods.md §5), then
    blue, green, purple, cyan, pink, yellow, ... each a 35° hue sweep; past the table the hues repeat
    darker."""
    if k < 0:
        raise ConfError(f"trajectory_palette: k must be >= 0, got {k}")
    if k == 0:
        return (255, 0, 0), (255, 165, 0)
    hue = _PALETTE_HUES[(k - 1) % len(_PALETTE_HUES)]
    value = max(0.4, 1.0 - 0.2 * ((k - 1) // len(_PALETTE_HUES)))
    return _hsv(hue, value), _hsv(hue + 35.0, value)


def _hsv(hue_deg: float, value: float) -> RGB:
    r, g, b = colorsys.hsv_to_rgb((hue_deg % 360.0) / 360.0, 1.0, value)
    return round(r * 255), round(g * 255), round(b * 255)


def viridis_colors(values: np.ndarray, clip_percentile: float = 90.0) -> np.ndarray:
    """(N, 3) uint8 viridis colours of ``values`` (e.g. point depths), the range being from the
    minimum to the ``clip_percentile``-th percentile: values above it get the top colour, so a few
    far points do not squeeze the rest into one colour (docs/methods.md §5). NaN gets the bottom colour."""
    if not 0.0 < clip_percentile <= 100.0:
        raise ConfError(f"clip_percentile must be in (0, 100], got {clip_percentile}")
    v = np.asarray(values, np.float64).ravel()
    finite = v[np.isfinite(v)]
    if len(finite) == 0:
        return np.tile(VIRIDIS_ANCHORS[0].astype(np.uint8), (len(v), 1))
    lo, hi = float(finite.min()), float(np.percentile(finite, clip_percentile))
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    t = np.nan_to_num(t, nan=0.0) * (len(VIRIDIS_ANCHORS) - 1)
    i = np.minimum(t.astype(np.int64), len(VIRIDIS_ANCHORS) - 2)
    f = (t - i)[:, None]
    rgb = VIRIDIS_ANCHORS[i] * (1 - f) + VIRIDIS_ANCHORS[i + 1] * f
    return np.rint(rgb).astype(np.uint8)


# -- decimation, picking, camera ----------------------------------------------------------------------
def decimate(n: int, max_points: int, keep: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
    """Sorted unique int64 indices of at most ``max_points`` of ``n`` poses at a uniform stride,
    plus every index in ``keep`` (e.g. sampled or selected poses); the first and last pose are always in.

    The stride is ceil((n - 1) / (max_points - 1)); the last pose is added when the stride misses it,
    which never makes more than ``max_points`` (so the result has <= max_points + len(keep)).

    Raises:
        ConfError: ``max_points`` < 2, or a ``keep`` index outside [0, n).
    """
    if max_points < 2:
        raise ConfError(f"decimate: max_points must be >= 2, got {max_points}")
    kept = np.asarray([] if keep is None else keep, np.int64).ravel()
    if len(kept) and (kept.min() < 0 or kept.max() >= n):
        raise ConfError(f"decimate: keep indices must lie in [0, {n}), got {kept.min()}..{kept.max()}")
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    stride = -(-(n - 1) // (max_points - 1))
    return np.unique(np.concatenate([np.arange(0, n, stride), [n - 1], kept])).astype(np.int64)


def nearest_pose_to_ray(points: np.ndarray, origin: np.ndarray, direction: np.ndarray,
                        max_distance: float = math.inf) -> int | None:
    """Index of the point closest to a click ray (perpendicular distance), among the points in front
    of ``origin``; ties go to the point nearer the origin. None when no point is in front or the
    closest is farther than ``max_distance`` from the ray. NaN points are ignored.

    Args:
        points: (N, 3) scene-frame points. origin: (3,) ray origin. direction: (3,) ray direction
            (any length > 0), as viser's ``SceneClickEvent`` gives them.
    """
    d = np.asarray(direction, np.float64).reshape(3)
    norm = float(np.linalg.norm(d))
    if not norm > 0 or not math.isfinite(norm):
        raise ConfError(f"ray direction must be a finite non-zero vector, got {direction!r}")
    v = np.asarray(points, np.float64).reshape(-1, 3) - np.asarray(origin, np.float64).reshape(3)
    along = v @ (d / norm)
    # |v|² - along² (Pythagoras) avoids another (N, 3) temporary; exact enough in the local scene frame.
    perp = np.sqrt(np.maximum(np.einsum("ij,ij->i", v, v) - along * along, 0.0))
    ok = np.isfinite(perp) & (along > 0)
    if not ok.any():
        return None
    candidates = np.flatnonzero(ok)
    best = candidates[np.lexsort((along[candidates], perp[candidates]))[0]]
    return int(best) if perp[best] <= max_distance else None


def follow_camera(position: np.ndarray, heading_deg: float, distance: float,
                  height: float) -> tuple[np.ndarray, np.ndarray]:
    """Chase-camera placement for the animation: ``distance`` behind and ``height`` above the pose.

    Args:
        position: (3,) scene-frame pose position (z up).
        heading_deg: direction of travel in the scene's x-y plane, clockwise from +y (so 0 = +y,
            90 = +x; the same as a compass heading when x is east and y north).
    Returns:
        (camera_position (3,), look_at (3,)) float64; look_at is the pose itself.
    """
    p = np.asarray(position, np.float64).reshape(3)
    h = math.radians(heading_deg)
    forward = np.array([math.sin(h), math.cos(h), 0.0])
    return p - distance * forward + np.array([0.0, 0.0, height]), p.copy()


def track_headings_deg(points: np.ndarray) -> np.ndarray:
    """(N,) direction of travel in the x-y plane, degrees clockwise from +y in [0, 360), from each
    point to the next (the last repeats the one before); for :func:`follow_camera` in the scene frame,
    where offsets may have turned the data's compass headings. NaN where undefined (fewer than 2
    points, a NaN neighbour, or no motion)."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    if len(p) < 2:
        return np.full(len(p), np.nan)
    step = np.diff(p[:, :2], axis=0)
    step = np.vstack([step, step[-1:]])
    moving = np.hypot(step[:, 0], step[:, 1]) > 0
    return np.where(moving, np.mod(np.degrees(np.arctan2(step[:, 0], step[:, 1])), 360.0), np.nan)
