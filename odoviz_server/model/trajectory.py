"""The one trajectory type every parser returns: immutable, columnar, numpy.

Conventions (in the names, as evo does):
    * ``timestamps_s``      (N,) float64, seconds (UNIX time where the source has it).
    * ``timestamps_us``     (N,) int64, exact microseconds where the source has them, else None.
    * ``positions_xyz_m``   (N, 3) float64, metres in ``meta.frame`` (e.g. ENU about ``meta.origin_lla``).
    * ``orientations_wxyz`` (N, 4) float64 unit quaternions, body-to-frame rotation, or None.
    * ``headings_deg``      (N,) float64, degrees clockwise from north (0 = north) in [0, 360), or None.
    * ``gps_lla``           (N, 3) float64 latitude, longitude (degrees) and altitude (metres), or None.
    * ``images``            camera variant -> (N,) str array of image names (relative to the run), "" = none.
    * ``valid``             (N,) bool: False where the pose has no usable position (e.g. New College NaN rows)
                            or lies outside the INS span it was interpolated from.
    * ``indices``           (N,) int64: the pose's index in its source (row, frame or camera number).

Operations return new objects; arrays are read-only so several users can share one trajectory.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Hashable
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.model.up_axis import check_up_axis, ground_axes_for

T = TypeVar("T")

#: Values of ``TrajectoryMeta.orientation_frame``.
ORIENTATION_FRAMES = ("frame", "ned")


@dataclass(frozen=True)
class PointCloud:
    """A point cloud: ``xyz_m`` (M, 3) float64 in the trajectory's frame, ``rgb`` (M, 3) uint8."""

    xyz_m: np.ndarray
    rgb: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "xyz_m", _frozen(self.xyz_m, np.float64, (-1, 3), "point_cloud.xyz_m"))
        object.__setattr__(self, "rgb", _frozen(self.rgb, np.uint8, (len(self.xyz_m), 3), "point_cloud.rgb"))

    def __len__(self) -> int:
        return len(self.xyz_m)


@dataclass(frozen=True)
class TrajectoryMeta:
    """Where a trajectory came from and how to read its coordinates.

    Attributes:
        dataset: human name of the dataset, e.g. ``"Oxford RobotCar"``.
        parser: registered parser name; ``parser_version`` its version string.
        source_files: files read, relative to the data root where possible.
        frame: description of the position frame, e.g. ``"ENU about origin_lla"`` or ``"KITTI camera 0"``.
        origin_lla: (lat, lon, alt) of the local frame's origin, when positions come from GPS.
        pose_source: what one pose is: ``"image timestamps"`` or ``"INS/GPS records"`` etc.
        notes: free-form facts worth showing (e.g. how many image timestamps fell outside the INS span).
        up_axis: the frame's up axis, one of ``up_axis.UP_AXES`` (``"+z"`` ENU, ``"-y"`` camera frame).
            The parser's declaration, or the conf's for formats whose frame the file does not state
            (``Parser.up_axis_for``); ``Parser.load`` sets it on every trajectory it returns.
        ground_axes: the two (sorted) position axes spanning the ground plane, which sampling,
            matching, locations and ground-plane lengths measure in: the axes other than the up
            axis unless given (a parser that declared only ``ground_axes``).
        orientation_frame: what ``orientations_wxyz`` rotate into: ``"frame"`` (the positions'
            frame, the default) or ``"ned"`` (local north-east-down about ``origin_lla``, true north,
            beside ENU or UTM positions: RobotCar INS, St Lucia). ``frame`` says it for people;
            code reads this field.
    """

    dataset: str
    parser: str
    parser_version: str
    source_files: tuple[str, ...] = ()
    frame: str = "local"
    origin_lla: tuple[float, float, float] | None = None
    pose_source: str = "records"
    notes: tuple[str, ...] = ()
    up_axis: str = "+z"
    # None means "the axes other than up_axis"; __post_init__ fills it in, so readers see a tuple.
    ground_axes: tuple[int, int] = None  # type: ignore[assignment]
    orientation_frame: str = "frame"

    def __post_init__(self) -> None:
        up = check_up_axis(self.up_axis)
        axes = ground_axes_for(up) if self.ground_axes is None else tuple(int(a) for a in self.ground_axes)
        if len(axes) != 2 or len(set(axes)) != 2 or not set(axes) <= {0, 1, 2}:
            raise OdovizError(f"trajectory meta: ground_axes must be two different axes of 0, 1, 2, got {axes}")
        object.__setattr__(self, "ground_axes", tuple(sorted(axes)))  # JSON (the disk cache) gives a list
        if self.orientation_frame not in ORIENTATION_FRAMES:
            raise OdovizError(f"trajectory meta: orientation_frame must be one of {', '.join(ORIENTATION_FRAMES)}, "
                              f"got {self.orientation_frame!r}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class Trajectory:
    """An immutable, columnar sequence of N poses. See the module docstring for shapes and units."""

    timestamps_s: np.ndarray
    positions_xyz_m: np.ndarray
    meta: TrajectoryMeta
    timestamps_us: np.ndarray | None = None
    orientations_wxyz: np.ndarray | None = None
    headings_deg: np.ndarray | None = None
    gps_lla: np.ndarray | None = None
    images: dict[str, np.ndarray] = field(default_factory=dict)
    # None means "all valid" / "0..N-1"; __post_init__ always fills them in, so readers see arrays.
    valid: np.ndarray = None  # type: ignore[assignment]
    indices: np.ndarray = None  # type: ignore[assignment]
    point_cloud: PointCloud | None = None

    def __post_init__(self) -> None:
        n = len(np.asarray(self.timestamps_s))
        put = object.__setattr__
        put(self, "timestamps_s", _frozen(self.timestamps_s, np.float64, (n,), "timestamps_s"))
        put(self, "positions_xyz_m", _frozen(self.positions_xyz_m, np.float64, (n, 3), "positions_xyz_m"))
        put(self, "timestamps_us", _optional(self.timestamps_us, np.int64, (n,), "timestamps_us"))
        put(self, "orientations_wxyz", _optional(self.orientations_wxyz, np.float64, (n, 4), "orientations_wxyz"))
        put(self, "headings_deg", _optional(self.headings_deg, np.float64, (n,), "headings_deg"))
        put(self, "gps_lla", _optional(self.gps_lla, np.float64, (n, 3), "gps_lla"))
        put(self, "images", {cam: _frozen(names, np.str_, (n,), f"images[{cam}]")
                             for cam, names in self.images.items()})
        valid = np.ones(n, bool) if self.valid is None else self.valid
        put(self, "valid", _frozen(valid, np.bool_, (n,), "valid"))
        indices = np.arange(n) if self.indices is None else self.indices
        put(self, "indices", _frozen(indices, np.int64, (n,), "indices"))
        put(self, "_derived", {})  # see derived(); not a field: replace() and select() start empty

    def derived(self, key: Hashable, compute: Callable[[], T]) -> T:
        """``compute()``, called once per trajectory object and ``key``, then kept with it.

        For values that depend only on the (immutable) poses, such as sampling's per-step
        distance and heading sums, so that every user of one loaded trajectory (the viewer's slider,
        the API, the CLI, jobs) shares one computation. Two threads asking at once may both
        compute; one result is kept. The value must not be modified by its users.
        """
        cache: dict[Hashable, Any] = self._derived  # type: ignore[attr-defined]
        try:
            return cache[key]
        except KeyError:
            return cache.setdefault(key, compute())

    def __len__(self) -> int:
        return len(self.timestamps_s)

    @property
    def cameras(self) -> list[str]:
        """Names of the camera variants that have image names."""
        return list(self.images)

    @property
    def has_gps(self) -> bool:
        return self.gps_lla is not None

    def select(self, which: np.ndarray) -> Trajectory:
        """A new trajectory holding only the poses ``which`` (an index array or a boolean mask)."""
        which = np.asarray(which)
        if which.dtype != np.bool_:
            which = which.astype(np.int64)

        def take(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[which]

        return dataclasses.replace(
            self,
            timestamps_s=self.timestamps_s[which],
            positions_xyz_m=self.positions_xyz_m[which],
            timestamps_us=take(self.timestamps_us),
            orientations_wxyz=take(self.orientations_wxyz),
            headings_deg=take(self.headings_deg),
            gps_lla=take(self.gps_lla),
            images={cam: names[which] for cam, names in self.images.items()},
            valid=self.valid[which],
            indices=self.indices[which],
        )

    def replace(self, **changes: Any) -> Trajectory:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


def check_positions(values: Any, n: int, what: str) -> np.ndarray:
    """``values`` as (K,) int64 pose positions in [0, n) (0-based indices into a trajectory of n poses).

    Raises:
        ConfError naming ``what`` when they are not a 1-D array of integers in range.
    """
    arr = np.asarray(values)
    if arr.ndim != 1 or (arr.size and arr.dtype.kind not in "iu"):
        raise ConfError(f"{what} must be a 1-D array of integer pose positions, got {arr.dtype} {arr.shape}")
    arr = arr.astype(np.int64)
    if arr.size and (arr.min() < 0 or arr.max() >= n):
        raise ConfError(f"{what} must lie in [0, {n}), got {int(arr.min())}..{int(arr.max())}")
    return arr


def _frozen(a: Any, dtype: Any, shape: tuple[int, ...], name: str) -> np.ndarray:
    """``a`` as a read-only array of ``dtype`` and ``shape`` (-1 = any); raises on a mismatch."""
    arr = np.asarray(a)
    if dtype is np.str_:
        if arr.dtype.kind != "U":
            arr = arr.astype(np.str_)
    elif arr.dtype != dtype:
        arr = arr.astype(dtype)
    if arr.ndim != len(shape) or any(want not in (-1, got) for want, got in zip(shape, arr.shape, strict=False)):
        raise OdovizError(f"trajectory field {name}: expected shape {shape}, got {arr.shape}")
    if arr.flags.writeable:
        # Copy, so that no caller keeps a writable handle on data other users share.
        arr = arr.copy()
        arr.flags.writeable = False
    return arr


def _optional(a: Any, dtype: Any, shape: tuple[int, ...], name: str) -> np.ndarray | None:
    return None if a is None else _frozen(a, dtype, shape, name)
