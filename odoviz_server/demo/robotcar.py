"""Synthesise one Oxford RobotCar traversal: INS at 50 Hz, GPS at 5 Hz, stereo timestamps at ~16 Hz
with drops, VO between consecutive stereo frames, and the poses its images are rendered from.

Conventions (as the real files): INS/GPS positions are WGS84 and UTM zone 30U, NED; yaw is the
heading clockwise from north in [0, 2π); VO is in the vehicle frame (x forward, y right, z down) and
each row is the pose of the later (source) frame in the earlier (destination) frame. The demo puts
the INS and the stereo camera at the same point (real RobotCar extrinsics differ by ~1.7 m).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from odoviz_server.demo import scenes, writers
from odoviz_server.demo.motion import Drive, Poses, Stop, make_drive, sample_drive, smooth_noise
from odoviz_server.demo.scenes import Scene, Traversal
from odoviz_server.model.geo import enu_to_lla, lla_to_utm
from odoviz_server.model.rotations import euler_zyx_to_matrix

START_WAIT_S = 3.0  # the INS aligns while the car waits at the start
END_WAIT_S = 2.0
GPS_ALT_OFFSET_M = -47.4  # the real runs' GPS altitude sits ~47 m below the INS altitude


@dataclass(frozen=True)
class Run:
    """Everything one traversal writes, as arrays.

    Attributes:
        folder: the run's folder name ``YYYY-MM-DD-HH-MM-SS`` (UTC of the first INS record).
        ins: columns of ins.csv (see :func:`writers.write_ins_csv`).
        gps: columns of gps.csv.
        stereo_us: (M,) image timestamps; ``stereo_chunk`` (M,) their chunk numbers.
        stereo_poses: the true poses at the image timestamps (the images are rendered from these).
        vo_xyz_rpy: (M-1, 6) relative poses between consecutive images.
    """

    folder: str
    ins: dict[str, np.ndarray]
    gps: dict[str, np.ndarray]
    stereo_us: np.ndarray
    stereo_chunk: np.ndarray
    stereo_poses: Poses
    vo_xyz_rpy: np.ndarray


def run_folder_name(start_us: int) -> str:
    """``YYYY-MM-DD-HH-MM-SS`` of a UNIX µs timestamp, in UTC."""
    return datetime.fromtimestamp(start_us / 1e6, tz=UTC).strftime("%Y-%m-%d-%H-%M-%S")


def traversal_drive(scene: Scene, trav: Traversal) -> Drive:
    """The timed drive of one traversal: its own top speed and wait at the junction."""
    stops = [Stop(s.s_m, trav.stop_dwell_s) for s in scene.stops]
    a_lat = 1.5 if trav.condition.snow else 2.0  # slower round corners on snow
    return make_drive(scene.route, stops, trav.v_max, start_wait_s=START_WAIT_S, end_wait_s=END_WAIT_S,
                      a_lat=a_lat)


def synthesize_run(scene: Scene, trav: Traversal, rng: np.random.Generator) -> Run:
    """All the signals of traversal ``trav`` of ``scene``; randomness (sensor noise, frame drops) from ``rng``."""
    drive = traversal_drive(scene, trav)
    ins = _ins(drive, trav, rng)
    gps = _gps(drive, trav, rng)
    stereo_us = _stereo_times(trav.start_us, drive.duration_s, rng)
    t_s = (stereo_us - trav.start_us) / 1e6
    poses = sample_drive(drive, t_s, trav.lateral)
    elapsed_s = (stereo_us - stereo_us[0]) // 1_000_000
    return Run(folder=run_folder_name(trav.start_us), ins=ins, gps=gps, stereo_us=stereo_us,
               stereo_chunk=1 + elapsed_s // 150, stereo_poses=poses, vo_xyz_rpy=_vo(poses, rng))


def _attitude(poses: Poses) -> tuple[np.ndarray, np.ndarray]:
    """True roll and pitch (N,) radians: the body leans out of corners; pitch follows the ground."""
    pitch = np.arctan(scenes.terrain_slope(poses.xy_m, poses.heading_rad))
    roll = -0.006 * poses.lat_acc_mps2
    return roll, pitch


def _ins(drive: Drive, trav: Traversal, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """ins.csv columns at 50 Hz over the whole drive."""
    n = int(drive.duration_s * 1e6 // scenes.INS_PERIOD_US) + 1
    t_us = trav.start_us + np.arange(n, dtype=np.int64) * scenes.INS_PERIOD_US + rng.integers(0, 3, n)
    t_s = (t_us - trav.start_us) / 1e6
    poses = sample_drive(drive, t_s, trav.lateral)
    true_enu = np.column_stack([poses.xy_m, scenes.terrain_m(poses.xy_m)])
    # The INS solution wanders slowly about the truth (the altitude more than the position).
    err = np.column_stack([smooth_noise(rng, n, sd, 500) for sd in (0.12, 0.12, 0.6)])
    enu = true_enu + err
    lla = enu_to_lla(enu, scenes.OXFORD_ORIGIN_LLA)
    easting, northing, _ = lla_to_utm(lla[:, 0], lla[:, 1], scenes.UTM_EPSG_30N)
    vel = np.gradient(true_enu, t_s, axis=0) + np.column_stack([smooth_noise(rng, n, 0.01, 25) for _ in range(3)])
    roll, pitch = _attitude(poses)
    bias = trav.mount_rpy
    rpy = np.column_stack([
        roll + bias[0] + smooth_noise(rng, n, 0.002, 50),
        pitch + bias[1] + smooth_noise(rng, n, 0.002, 50),
        np.mod(poses.heading_rad + bias[2] + smooth_noise(rng, n, 0.002, 100), 2 * np.pi),
    ])
    status = np.full(n, "INS_SOLUTION_GOOD", dtype=object)
    status[t_s < START_WAIT_S] = "INS_ALIGNMENT_COMPLETE"
    status[(t_s >= trav.bad_gps_s[0]) & (t_s < trav.bad_gps_s[1])] = "INS_BAD_GPS_AGREEMENT"
    return {"t_us": t_us, "status": status, "lla": lla, "ned": np.column_stack([northing, easting, -lla[:, 2]]),
            "vel_ned": np.column_stack([vel[:, 1], vel[:, 0], -vel[:, 2]]), "rpy": rpy}


def _gps(drive: Drive, trav: Traversal, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """gps.csv columns at 5 Hz: noisier than the INS, with a position jump where the INS disagrees."""
    n = int((drive.duration_s * 1e6 - 20_000) // scenes.GPS_PERIOD_US) + 1
    k = np.arange(n, dtype=np.int64)
    t_us = trav.start_us + 20_000 + k * scenes.GPS_PERIOD_US + k // 2  # the receiver clock drifts 5 µs/s
    t_s = (t_us - trav.start_us) / 1e6
    poses = sample_drive(drive, t_s, trav.lateral)
    bad = (t_s >= trav.bad_gps_s[0]) & (t_s < trav.bad_gps_s[1])
    err = np.column_stack([smooth_noise(rng, n, 1.2, 25) + rng.normal(0, 0.25, n) for _ in range(2)])
    err[bad] += [3.5, -2.5]
    up = scenes.terrain_m(poses.xy_m) + GPS_ALT_OFFSET_M + smooth_noise(rng, n, 2.0, 50)
    lla = enu_to_lla(np.column_stack([poses.xy_m + err, up]), scenes.OXFORD_ORIGIN_LLA)
    easting, northing, _ = lla_to_utm(lla[:, 0], lla[:, 1], scenes.UTM_EPSG_30N)
    sats = np.clip(np.round(8 + smooth_noise(rng, n, 1.5, 60)), 4, 12).astype(np.int64)
    sats[bad] = np.minimum(sats[bad], 5)
    scale = (1.0 + 0.08 * (9 - sats))[:, None]
    sigma = np.abs(np.array([2.9, 1.8, 4.5]) * scale + np.column_stack([smooth_noise(rng, n, 0.2, 40)] * 3))
    return {"t_us": t_us, "sats": sats, "lla": lla, "sigma": sigma,
            "ned": np.column_stack([northing, easting, -lla[:, 2]])}


def _stereo_times(start_us: int, duration_s: float, rng: np.random.Generator) -> np.ndarray:
    """(M,) int64 stereo timestamps: ~16 Hz from 0.5 s after the INS starts to 0.5 s before it ends,
    with a few µs of jitter and about 2 % of the frames dropped (never the first or last)."""
    first = start_us + 500_000 + int(rng.integers(0, scenes.STEREO_PERIOD_US))
    n = int((duration_s - 1.0) * 1e6 // scenes.STEREO_PERIOD_US)
    t = first + np.arange(n, dtype=np.int64) * scenes.STEREO_PERIOD_US + rng.integers(-3, 4, n)
    keep = rng.random(n) >= scenes.STEREO_DROP_RATE
    keep[[0, -1]] = True
    return t[keep]


def _vo(poses: Poses, rng: np.random.Generator) -> np.ndarray:
    """(M-1, 6) relative poses between consecutive frames, x y z roll pitch yaw, with small VO errors."""
    roll, pitch = _attitude(poses)
    rot = euler_zyx_to_matrix(roll, pitch, poses.heading_rad)           # vehicle (FRD) to NED
    ned = np.column_stack([poses.xy_m[:, 1], poses.xy_m[:, 0], -scenes.terrain_m(poses.xy_m)])
    rel_rot = np.einsum("kji,kjl->kil", rot[:-1], rot[1:])               # R_k^T · R_{k+1}
    rel_t = np.einsum("kji,kj->ki", rot[:-1], np.diff(ned, axis=0))      # R_k^T · (p_{k+1} − p_k)
    m = len(rel_t)
    rel_t = rel_t * (1 + rng.normal(0, 0.004, (m, 1))) + rng.normal(0, 0.002, (m, 3))
    rpy = np.column_stack([np.arctan2(rel_rot[:, 2, 1], rel_rot[:, 2, 2]),
                           -np.arcsin(np.clip(rel_rot[:, 2, 0], -1, 1)),
                           np.arctan2(rel_rot[:, 1, 0], rel_rot[:, 0, 0])])
    rpy += rng.normal(0, [1e-4, 1e-4, 1.5e-4], (m, 3))
    return np.column_stack([rel_t, rpy])


def write_run(root: Path, run: Run) -> Path:
    """Write the run's text files under ``root/<folder>/``; return that folder (images are separate)."""
    d = root / run.folder
    ins, gps = run.ins, run.gps
    writers.write_ins_csv(d / "gps" / "ins.csv", ins["t_us"], ins["status"], ins["lla"], ins["ned"],
                          scenes.UTM_ZONE_TEXT, ins["vel_ned"], ins["rpy"])
    writers.write_gps_csv(d / "gps" / "gps.csv", gps["t_us"], gps["sats"], gps["lla"], gps["sigma"], gps["ned"],
                          scenes.UTM_ZONE_TEXT)
    writers.write_vo_csv(d / "vo" / "vo.csv", run.stereo_us[1:], run.stereo_us[:-1], run.vo_xyz_rpy)
    writers.write_timestamps(d / "stereo.timestamps", run.stereo_us, run.stereo_chunk)
    return d
