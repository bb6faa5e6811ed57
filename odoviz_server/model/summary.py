"""The summary of a loaded trajectory shown by ``odoviz info`` and the API's load answer."""

from __future__ import annotations

from typing import Any

import numpy as np

from odoviz_server.model.geo import path_length_m
from odoviz_server.model.parser_base import Parser
from odoviz_server.model.trajectory import Trajectory


def summarize(trajectory: Trajectory, parser: type[Parser]) -> dict[str, Any]:
    """JSON-able facts about ``trajectory``: pose count, time span, path length, bounding box, ...

    Path length is measured on valid poses only, ignoring altitude (haversine on GPS where the
    trajectory has it, the parser's ground plane otherwise).
    """
    t = trajectory
    ok = t.valid
    positions = t.positions_xyz_m[ok]
    gps = t.gps_lla[ok] if t.gps_lla is not None else None
    length = path_length_m(positions, gps, parser.ground_axes) if len(positions) > 1 else 0.0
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
        "path_length_m": length,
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
            "offsets": parser.info().default_offsets,
        },
        "has_nan_positions": bool(np.isnan(t.positions_xyz_m).any()),
    }
