"""What the info panel says about a selected pose (docs/methods.md §5): a GFM table in markdown.

Pure functions of a loaded trajectory and a pose position, so they are tested without a browser.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime

from odoviz_server.errors import ConfError
from odoviz_server.model.trajectory_store import LoadedTrajectory
from odoviz_server.viewer.links import osm_url, street_view_url

NONE = "—"
#: Timestamps below this are relative times (KITTI, New College), not UNIX seconds.
UNIX_2000_S = 946_684_800.0


def pose_details(loaded: LoadedTrajectory, index: int) -> list[tuple[str, str]]:
    """(field, text) rows for pose position ``index`` (0-based into the trajectory): Index, Timestamp,
    Lat, Lon, Alt, Heading, Position, Image name; absent values are "—"."""
    t = loaded.trajectory
    rows = [("Index", f"{index} (source {int(t.indices[index])})"), ("Timestamp", _timestamp(t.timestamps_s[index]))]
    if t.gps_lla is not None:
        lat, lon, alt = (float(v) for v in t.gps_lla[index])
        rows += [("Lat", f"{lat:.7f}°"), ("Lon", f"{lon:.7f}°"), ("Alt", f"{alt:.2f} m")]
    else:
        rows += [("Lat", NONE), ("Lon", NONE), ("Alt", NONE)]
    heading = NONE if t.headings_deg is None else f"{float(t.headings_deg[index]):.1f}°"
    x, y, z = (float(v) for v in t.positions_xyz_m[index])
    rows += [("Heading", heading), ("Position", f"({x:.2f}, {y:.2f}, {z:.2f}) m")]
    rows.append(("Image name", image_name(loaded, index) or NONE))
    if not bool(t.valid[index]):
        rows.append(("Valid", "no"))
    return rows


def image_name(loaded: LoadedTrajectory, index: int) -> str:
    """The first camera's image name of pose ``index`` ("" when it has none)."""
    for names in loaded.trajectory.images.values():
        return str(names[index])
    return ""


def pose_links(loaded: LoadedTrajectory, index: int) -> str:
    """Markdown links to the pose on OpenStreetMap and in street view ("" without GPS)."""
    t = loaded.trajectory
    if t.gps_lla is None:
        return ""
    lat, lon = float(t.gps_lla[index, 0]), float(t.gps_lla[index, 1])
    heading = 0.0 if t.headings_deg is None else float(t.headings_deg[index])
    try:
        osm, street = osm_url(lat, lon), street_view_url(lat, lon, heading if math.isfinite(heading) else 0.0)
    except ConfError:  # NaN or out-of-range GPS on this pose
        return ""
    return f"[OpenStreetMap]({osm}) · [Street view]({street})"


def details_markdown(loaded: LoadedTrajectory, index: int, label: str) -> str:
    """The info panel's markdown: the trajectory's label, the table of :func:`pose_details`, links."""
    lines = [f"**{label}**", "", *([lengths, ""] if (lengths := lengths_line(loaded.summary)) else []),
             "| | |", "|---|---|"]
    lines += [f"| {key} | {value} |" for key, value in pose_details(loaded, index)]
    links = pose_links(loaded, index)
    return "\n".join(lines + (["", links] if links else []))


def lengths_line(summary: dict[str, object]) -> str:
    """The trajectory's 3D and ground-plane path lengths, e.g. ``Length: 3D 3725.1 m · ground plane
    x-z (up -y) 3722.3 m`` ("" for a summary without them)."""
    length_3d, ground, plane = (summary.get(k) for k in ("path_length_3d_m", "path_length_ground_m", "ground_plane"))
    if not isinstance(length_3d, float | int) or not isinstance(ground, float | int):
        return ""
    return f"Length: 3D {length_3d:.1f} m · ground plane {plane} {ground:.1f} m"


def _timestamp(seconds: float) -> str:
    if seconds >= UNIX_2000_S:
        when = datetime.fromtimestamp(seconds, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
        return f"{seconds:.6f} s ({when} UTC)"
    return f"{seconds:.6f} s"
