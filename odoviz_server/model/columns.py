"""Columnar pose JSON for the browser and the CLI: one array per field, not one object per pose.

``{"n": N, "fields": {"position": [[x, y, z], ...], "timestamp_us": [...], "image.<camera>": [...]}}``
is a fraction of the size of a list of pose objects and serialises in milliseconds with orjson.
Numeric columns stay numpy arrays (orjson's ``OPT_SERIALIZE_NUMPY`` writes them natively, NaN and
infinity as ``null``); use :func:`to_json` to get the bytes.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import orjson

from odoviz_server.errors import ConfError
from odoviz_server.model.trajectory import Trajectory

IMAGE_PREFIX = "image."

#: Field name -> how to get it from a trajectory (None where the trajectory lacks it), in output order.
_COLUMNS: dict[str, Callable[[Trajectory], np.ndarray | None]] = {
    "index": lambda t: t.indices,
    "timestamp_s": lambda t: t.timestamps_s,
    "timestamp_us": lambda t: t.timestamps_us,
    "position": lambda t: t.positions_xyz_m,
    "orientation_wxyz": lambda t: t.orientations_wxyz,
    "heading_deg": lambda t: t.headings_deg,
    "gps_lla": lambda t: t.gps_lla,
    "valid": lambda t: t.valid,
}


def field_names(trajectory: Trajectory) -> list[str]:
    """Every field :func:`pose_columns` knows for ``trajectory`` (its image columns included)."""
    return [*_COLUMNS, *(IMAGE_PREFIX + cam for cam in trajectory.cameras)]


def pose_columns(trajectory: Trajectory, fields: list[str] | None = None) -> dict[str, Any]:
    """The poses of ``trajectory`` as columns.

    Args:
        trajectory: the poses.
        fields: which columns, in any order; None = all. A known field the trajectory lacks (e.g.
            ``gps_lla`` for KITTI) comes back as None rather than an error, so one request fits all.
    Returns:
        ``{"n": N, "fields": {name: column}}``; numeric columns are C-contiguous numpy arrays
        ((N,) or (N, k), units as in :class:`Trajectory`), image columns lists of N names.
    Raises:
        ConfError: for an unknown field name, listing the valid ones.
    """
    known = field_names(trajectory)
    wanted = known if fields is None else list(dict.fromkeys(fields))
    unknown = [f for f in wanted if f not in known]
    if unknown:
        raise ConfError(f"unknown pose field(s) {', '.join(map(repr, unknown))}; valid: {', '.join(known)}")
    return {"n": len(trajectory), "fields": {name: _column(trajectory, name) for name in wanted}}


def to_json(columns: dict[str, Any]) -> bytes:
    """``columns`` (from :func:`pose_columns`) as JSON bytes; NaN becomes null."""
    return orjson.dumps(columns, option=orjson.OPT_SERIALIZE_NUMPY)


def _column(trajectory: Trajectory, name: str) -> np.ndarray | list[str] | None:
    if name.startswith(IMAGE_PREFIX):
        # orjson does not serialise numpy unicode arrays; a list of str is as fast to write.
        return trajectory.images[name[len(IMAGE_PREFIX):]].tolist()
    values = _COLUMNS[name](trajectory)
    return None if values is None else np.ascontiguousarray(values)
