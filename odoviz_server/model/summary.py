"""The summary of a loaded trajectory shown by ``odoviz info`` and the API's load answer."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict
from typing import Any

import numpy as np

from odoviz_server.model.parser_base import Parser
from odoviz_server.model.trajectory import Trajectory


def path_lengths_m(positions_xyz_m: np.ndarray, ground_axes: tuple[int, int]) -> tuple[float, float]:
    """(3D length, ground-plane length) in metres of the polyline through (N, 3) positions.

    The ground-plane length uses only the two ``ground_axes``; steps touching a NaN position count 0.
    """
    if len(positions_xyz_m) < 2:
        return 0.0, 0.0
    step = np.diff(np.asarray(positions_xyz_m, np.float64), axis=0)
    length_3d = np.nan_to_num(np.linalg.norm(step, axis=1), nan=0.0).sum()
    length_ground = np.nan_to_num(np.linalg.norm(step[:, list(ground_axes)], axis=1), nan=0.0).sum()
    return float(length_3d), float(length_ground)


def summarize(trajectory: Trajectory, parser: type[Parser], conf: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """JSON-able facts about ``trajectory``: pose count, time span, path lengths, bounding box, ...

    Path lengths are measured on the valid poses' positions: ``path_length_3d_m`` in 3D (what evo
    reports) and ``path_length_ground_m`` in the ground plane of the frame's up axis (the parser's
    declaration, or the conf's ``up_axis`` for formats whose frame is unknown), named in
    ``ground_plane``. ``path_length_m`` is the ground-plane length under its older name. Positions
    rather than GPS are measured: parsers put GPS into metric frames (ENU or UTM), which keeps
    the file's precision where latitude/longitude are printed with few decimals.
    """
    t = trajectory
    ok = t.valid
    positions = t.positions_xyz_m[ok]
    length_3d, length_ground = path_lengths_m(positions, parser.ground_axes_of(conf))
    times = t.timestamps_s
    return {
        "parser": parser.name,
        "parser_version": parser.version,
        "dataset": t.meta.dataset,
        "poses": len(t),
        "valid_poses": int(ok.sum()),
        "pose_source": t.meta.pose_source,
        "time_start_s": float(times[0]) if len(t) else None,
        "time_end_s": float(times[-1]) if len(t) else None,
        "duration_s": float(times[-1] - times[0]) if len(t) else 0.0,
        "path_length_3d_m": length_3d,
        "path_length_ground_m": length_ground,
        "ground_plane": parser.ground_plane_of(conf),
        "path_length_m": length_ground,
        "bbox_min_m": positions.min(axis=0).tolist() if len(positions) else None,
        "bbox_max_m": positions.max(axis=0).tolist() if len(positions) else None,
        "frame": t.meta.frame,
        "origin_lla": list(t.meta.origin_lla) if t.meta.origin_lla else None,
        "cameras": t.cameras,
        "has_gps": t.has_gps,
        "has_orientation": t.orientations_wxyz is not None,
        "has_heading": t.headings_deg is not None,
        "point_cloud_points": len(t.point_cloud) if t.point_cloud is not None else 0,
        "source_files": list(t.meta.source_files),
        "notes": list(t.meta.notes),
        "defaults": {
            "sampling": parser.default_sampling.to_dict(),
            "offsets": asdict(parser.default_offsets_of(conf)),
        },
        "has_nan_positions": bool(np.isnan(t.positions_xyz_m).any()),
    }
