"""Writers of the datasets' native text formats (see docs/datasets.md), byte for byte as the real files.

All writers take columnar arrays and write the whole file at once; numbers are formatted with
fixed ``%`` formats so the bytes are the same on every run and platform.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

INS_HEADER = ("timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
              "velocity_north,velocity_east,velocity_down,roll,pitch,yaw")
GPS_HEADER = ("timestamp,num_satellites,latitude,longitude,altitude,latitude_sigma,longitude_sigma,"
              "altitude_sigma,northing,easting,down,utm_zone")
VO_HEADER = "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw"


def _write(path: Path, lines: Sequence[str], newline: str = "\n") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", encoding="ascii", newline="") as f:
        f.write(newline.join(lines) + newline)


def write_ins_csv(path: Path, t_us: np.ndarray, status: np.ndarray, lla: np.ndarray, north_east_down: np.ndarray,
                  utm_zone: str, vel_ned: np.ndarray, rpy: np.ndarray) -> None:
    """RobotCar ``gps/ins.csv``.

    Args:
        t_us: (N,) int64 UNIX microseconds.
        status: (N,) str, e.g. ``INS_SOLUTION_GOOD``.
        lla: (N, 3) latitude, longitude (degrees), altitude (metres).
        north_east_down: (N, 3) UTM northing, easting (metres) and down = −altitude.
        utm_zone: e.g. ``"30U"``.
        vel_ned: (N, 3) velocity north, east, down, m/s.
        rpy: (N, 3) roll, pitch, yaw radians (yaw = heading from north in [0, 2π)).
    """
    fmt = "%d,%s,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f," + utm_zone + ",%.6f,%.6f,%.6f,%.6f,%.6f,%.6f"
    rows = zip(t_us.tolist(), status.tolist(), lla.tolist(), north_east_down.tolist(), vel_ned.tolist(),
               rpy.tolist(), strict=True)
    _write(path, [INS_HEADER] + [fmt % (t, s, *p, *n, *v, *a) for t, s, p, n, v, a in rows])


def write_gps_csv(path: Path, t_us: np.ndarray, num_satellites: np.ndarray, lla: np.ndarray, sigma_m: np.ndarray,
                  north_east_down: np.ndarray, utm_zone: str) -> None:
    """RobotCar ``gps/gps.csv``: (N,) µs, (N,) satellites, (N, 3) lat/lon/alt, (N, 3) lat/lon/alt sigmas
    (metres), (N, 3) UTM northing/easting/down."""
    fmt = "%d,%d,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f,%.6f," + utm_zone
    rows = zip(t_us.tolist(), num_satellites.tolist(), lla.tolist(), sigma_m.tolist(), north_east_down.tolist(),
               strict=True)
    _write(path, [GPS_HEADER] + [fmt % (t, n, *p, *s, *u) for t, n, p, s, u in rows])


def write_vo_csv(path: Path, source_us: np.ndarray, destination_us: np.ndarray, xyz_rpy: np.ndarray) -> None:
    """RobotCar ``vo/vo.csv``: per row the pose of the source (later) frame in the destination
    (earlier) frame, (N, 6) x, y, z metres and roll, pitch, yaw radians, R = Rz·Ry·Rx."""
    fmt = "%d,%d,%.9f,%.9f,%.9f,%.9f,%.9f,%.9f"
    rows = zip(source_us.tolist(), destination_us.tolist(), xyz_rpy.tolist(), strict=True)
    _write(path, [VO_HEADER] + [fmt % (s, d, *v) for s, d, v in rows])


def write_timestamps(path: Path, t_us: np.ndarray, chunk: np.ndarray) -> None:
    """RobotCar ``<camera>.timestamps``: lines ``<µs> <chunk>``."""
    _write(path, [f"{t} {c}" for t, c in zip(t_us.tolist(), chunk.tolist(), strict=True)])


def write_kitti_poses(path: Path, poses_3x4: np.ndarray) -> None:
    """KITTI ``poses/NN.txt``: (N, 3, 4) [R|t] row-major, 12 ``%e`` floats per line, single spaces."""
    _write(path, [" ".join(f"{v:e}" for v in row) for row in poses_3x4.reshape(-1, 12).tolist()])


def write_kitti_times(path: Path, t_s: np.ndarray) -> None:
    """KITTI ``sequences/NN/times.txt``: one ``%e`` seconds value per line."""
    _write(path, [f"{t:e}" for t in t_s.tolist()])


def write_new_college_coordinates(path: Path, names: Sequence[str], xy_m: np.ndarray) -> None:
    """New College ``ImageCollectionCoordinates.txt``: ``<name> <x> <y> `` with CRLF endings and a
    trailing space, as the real file; rows whose x is NaN are written ``NaN NaN``."""
    lines = []
    for name, (x, y) in zip(names, xy_m.tolist(), strict=True):
        lines.append(f"{name} NaN NaN " if np.isnan(x) else f"{name} {x:.6f} {y:.6f} ")
    _write(path, lines, newline="\r\n")


@dataclass(frozen=True)
class NvmModel:
    """One NVM_V3 model.

    Attributes:
        names: (C,) image names.
        focal_px: (C,) focal lengths, pixels.
        q_wxyz: (C, 4) world-to-camera rotations.
        centres_m: (C, 3) camera centres in the world frame.
        xyz_m: (P, 3) points; rgb (P, 3) uint8 colours.
        measurements: per point a list of (image index, feature index, u, v), u and v in pixels
            relative to the image centre.
    """

    names: Sequence[str]
    focal_px: np.ndarray
    q_wxyz: np.ndarray
    centres_m: np.ndarray
    xyz_m: np.ndarray
    rgb: np.ndarray
    measurements: Sequence[Sequence[tuple[int, int, float, float]]]


def write_nvm(path: Path, model: NvmModel) -> None:
    """An ``NVM_V3`` file as VisualSFM writes it: a TAB after each image name, a trailing space on each
    line, the terminating model count ``0``, then VisualSFM's PLY notes."""
    lines = ["NVM_V3 ", "", str(len(model.names))]
    cams = zip(model.names, model.focal_px.tolist(), model.q_wxyz.tolist(), model.centres_m.tolist(), strict=True)
    for name, f, q, c in cams:
        lines.append(f"{name}\t{f:.8g} " + " ".join(f"{v:.12g}" for v in (*q, *c)) + " 0 0 ")
    lines += ["", str(len(model.xyz_m))]
    for xyz, rgb, meas in zip(model.xyz_m.tolist(), model.rgb.tolist(), model.measurements, strict=True):
        obs = " ".join(f"{i} {k} {u:.6g} {v:.6g}" for i, k, u, v in meas)
        lines.append(" ".join(f"{v:.12g}" for v in xyz) + " " + " ".join(str(v) for v in rgb)
                     + f" {len(meas)} {obs} ")
    lines += ["", "", "0", "",
              "#the last part of NVM file points to the PLY files",
              "#the first number is the number of associated PLY files",
              "#each following number gives a model-index that has PLY",
              "0"]
    _write(path, lines)
