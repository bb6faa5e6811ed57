"""Finding and showing poses for the Selection folder: the drawn pose nearest a click ray, the
pose's image, and the tracks the mini-map draws."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.model.pose_images import default_camera, pose_image
from odoviz_server.viewer.geometry import nearest_pose_to_ray, track_headings_deg
from odoviz_server.viewer.layers import TrajectoryLayer

#: Largest side of the image shown in the selection panel, pixels.
IMAGE_MAX_SIZE = 480
#: A click selects the nearest drawn pose only within this angle of the click ray (radians).
PICK_MAX_ANGLE = 0.03

def nearest_drawn_pose(layers: list[TrajectoryLayer], origin: np.ndarray,
                       direction: np.ndarray) -> tuple[TrajectoryLayer, int] | None:
    """The (layer, pose position) of the drawn point nearest a click ray, within
    :data:`PICK_MAX_ANGLE` of it as seen from the ray's origin; None when nothing is that close."""
    unit = direction / (np.linalg.norm(direction) or 1.0)
    best: tuple[float, TrajectoryLayer, int] | None = None
    for layer in layers:
        points = layer.positions[layer.drawn].astype(np.float64)
        i = nearest_pose_to_ray(points, origin, unit)
        if i is None:
            continue
        v = points[i] - origin
        along = float(v @ unit)
        angle = float(np.linalg.norm(v - along * unit)) / max(along, 1e-9)
        if angle <= PICK_MAX_ANGLE and (best is None or angle < best[0]):
            best = (angle, layer, int(layer.drawn[i]))
    return None if best is None else (best[1], best[2])


def camera_picture(layer: TrajectoryLayer, pose: int, camera: str | None, data_root: Path) -> np.ndarray | None:
    """As :func:`pose_picture`, for ``camera`` (None: the default one)."""
    if default_camera(layer.loaded) is None:
        return None
    try:
        return pose_image(layer.loaded, pose, camera, IMAGE_MAX_SIZE, data_root=data_root)
    except OdovizError:
        return None


def gps_track(layer: TrajectoryLayer) -> np.ndarray:
    """(N, 2) (longitude, latitude) degrees of the trajectory, NaN for invalid poses."""
    t = layer.loaded.trajectory
    if t.gps_lla is None:
        return np.full((len(t), 2), np.nan)
    return np.where(t.valid[:, None], t.gps_lla[:, [1, 0]], np.nan)


def scene_track(layer: TrajectoryLayer) -> np.ndarray:
    """(N, 2) scene x, y metres (x east-ish, y north-ish after offsets), NaN for invalid poses."""
    return np.where(layer.loaded.trajectory.valid[:, None], layer.positions[:, :2].astype(np.float64), np.nan)


def scene_heading(layer: TrajectoryLayer, pose: int, sequence: np.ndarray | None = None) -> float | None:
    """Direction of travel at ``pose`` in the scene's x-y plane (clockwise from +y, degrees), towards
    the next pose of ``sequence`` (default: the next pose; the one before at the end); None when
    it does not move."""
    seq = np.arange(len(layer.positions)) if sequence is None else np.asarray(sequence)
    i = int(np.searchsorted(seq, pose))
    if len(seq) < 2:
        return None
    a, b = (int(seq[i - 1]), pose) if i >= len(seq) - 1 else (pose, int(seq[i + 1]))
    heading = float(track_headings_deg(layer.positions[[a, b]])[0])
    return heading if np.isfinite(heading) else None
