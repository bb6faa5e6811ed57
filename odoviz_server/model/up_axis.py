"""Which way is up in a trajectory's frame, and headings measured about that axis.

A frame's up axis is one of :data:`UP_AXES`, a sign and an axis of ``positions_xyz_m``: ``"+z"`` for
ENU and gravity-aligned frames, ``"-y"`` for camera frames (x right, y down, z forward, as KITTI's),
``"-z"`` for NED-like frames (x forward/north, y right/east, z down). The ground plane is spanned by the
other two axes (:func:`ground_axes_for`), whatever the sign.

Headings (degrees clockwise from "north", seen from above, in [0, 360)) are measured in the ground
plane from a right-handed (east, north, up) triple of frame axes and of a body axis taken as forward,
both fixed per up axis (:data:`HEADING_AXES`). For ``+z`` that is east = x, north = y and the body's
x forward (the ROS body convention), so heading = 90° − yaw as before; for ``-y``, east = x,
north = z and the body's z forward (a camera looks along z), as the KITTI parser measures them.
"""

from __future__ import annotations

import numpy as np

from odoviz_server.errors import ConfError
from odoviz_server.model.rotations import wxyz_to_matrix

#: The up axes a frame may declare: a sign and an axis (the sign says which way is up; the ground plane
#: is the other two axes either way).
UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")

#: Per up axis: (east, north, forward) as signed unit vectors, east and north in frame coordinates
#: (east × north = up), forward in body coordinates. Chosen so that a body aligned with the frame
#: looks along a horizontal axis: ``+z`` ROS-like body (x forward), ``-z`` NED/FRD (x forward, y east),
#: ``-y`` camera (z forward, x right), ``+y`` OpenGL-like (−z forward, x right); ``±x`` are rare and
#: take the frame's north as forward.
HEADING_AXES: dict[str, tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]] = {
    "+z": ((1, 0, 0), (0, 1, 0), (1, 0, 0)),
    "-z": ((0, 1, 0), (1, 0, 0), (1, 0, 0)),
    "-y": ((1, 0, 0), (0, 0, 1), (0, 0, 1)),
    "+y": ((1, 0, 0), (0, 0, -1), (0, 0, -1)),
    "+x": ((0, 1, 0), (0, 0, 1), (0, 0, 1)),
    "-x": ((0, 0, 1), (0, 1, 0), (0, 1, 0)),
}


#: Per up axis: the viewer rotation (degrees about x, y, z; one axis each) that turns it to the z-up
#: scene's +z, as KITTI's default offsets turn its camera frame (−90° about x takes −y to +z).
UP_ROTATIONS_DEG: dict[str, tuple[float, float, float]] = {
    "+z": (0.0, 0.0, 0.0), "-z": (180.0, 0.0, 0.0), "-y": (-90.0, 0.0, 0.0), "+y": (90.0, 0.0, 0.0),
    "+x": (0.0, -90.0, 0.0), "-x": (0.0, 90.0, 0.0),
}


def check_up_axis(up_axis: str) -> str:
    """``up_axis`` when it is one of :data:`UP_AXES`.

    Raises:
        ConfError: it is not.
    """
    if up_axis not in UP_AXES:
        raise ConfError(f"up axis must be one of {', '.join(UP_AXES)}, got {up_axis!r}")
    return up_axis


def ground_axes_for(up_axis: str) -> tuple[int, int]:
    """The (sorted) position axes spanning the ground plane of a frame whose up axis is ``up_axis``
    (one of :data:`UP_AXES`): ``"+z"`` -> ``(0, 1)`` (x-y), ``"-y"`` -> ``(0, 2)`` (x-z).

    Raises:
        ConfError: ``up_axis`` is not one of :data:`UP_AXES`.
    """
    up = "xyz".index(check_up_axis(up_axis)[1])
    first, second = (a for a in range(3) if a != up)
    return first, second


def headings_deg_about(wxyz: np.ndarray, up_axis: str) -> np.ndarray:
    """(N,) headings in degrees [0, 360), clockwise from north seen from above, of the forward axis of
    (N, 4) body-to-frame unit quaternions (w, x, y, z), in a frame whose up axis is ``up_axis``
    (east, north and forward from :data:`HEADING_AXES`). Where the forward axis points straight up or
    down the heading is undefined and comes out 0 (not NaN, which would stop heading sampling)."""
    east, north, forward = (np.asarray(v, np.float64) for v in HEADING_AXES[check_up_axis(up_axis)])
    f = wxyz_to_matrix(np.asarray(wxyz, np.float64).reshape(-1, 4)) @ forward  # (N, 3) in the frame
    out = np.mod(np.degrees(np.arctan2(f @ east, f @ north)), 360.0)
    return np.where(out >= 360.0, 0.0, out)  # mod of a tiny negative angle rounds to 360.0
