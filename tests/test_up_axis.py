"""The up axis travels with the loaded trajectory (issue 13): a TUM estimate written in a camera frame
(y down) and loaded with ``up_axis = -y`` samples, matches and is cut into locations exactly as the
same motion written z-up; headings turn about the declared up axis."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.locations import discretise
from odoviz_server.curation.matching import MatchParams, match_poses
from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.model.geo import heading_difference_deg
from odoviz_server.model.rotations import matrix_to_wxyz
from odoviz_server.model.trajectory import Trajectory, TrajectoryMeta
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.model.up_axis import HEADING_AXES, UP_AXES, headings_deg_about
from odoviz_server.parsers.kitti import KittiParser
from odoviz_server.parsers.tum import TumParser
from odoviz_server.registry import Registry
from odoviz_server.viewer.geometry import apply_offsets
from odoviz_server.viewer.layers import view_offsets

#: ENU world (x east, y north, z up) -> camera world (x right, y down, z forward): (x, y, z) -> (x, -z, y).
ENU_TO_CAMERA = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: A camera body (x right, y down, z forward) in a ROS body (x forward, y left, z up): its columns.
CAMERA_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def drive() -> tuple[np.ndarray, np.ndarray]:
    """A drive in ENU: (N, 3) positions and (N,) yaw (radians, counter-clockwise from east) of 0.5 m
    steps, straight, a 90° left turn in 9° steps, straight, a 45° right turn, straight, climbing 5 cm
    a step (so that the 3D and ground-plane lengths differ)."""
    turns = [0.0] * 40 + [9.0] * 10 + [0.0] * 40 + [-9.0] * 5 + [0.0] * 30
    yaw = np.radians(30.0 + np.cumsum([0.0, *turns]))
    step = np.column_stack([0.5 * np.cos(yaw[:-1]), 0.5 * np.sin(yaw[:-1]), np.full(len(turns), 0.05)])
    return np.vstack([np.zeros(3), np.cumsum(step, axis=0)]), yaw


def yaw_matrices(yaw: np.ndarray) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    m = np.zeros((len(yaw), 3, 3))
    m[:, 0, 0], m[:, 0, 1], m[:, 1, 0], m[:, 1, 1], m[:, 2, 2] = c, -s, s, c, 1.0
    return m


def write_tum(path: Path, positions: np.ndarray, rotations: np.ndarray) -> Path:
    wxyz = matrix_to_wxyz(rotations)
    rows = [f"{0.1 * i!r} {p[0]!r} {p[1]!r} {p[2]!r} {q[1]!r} {q[2]!r} {q[3]!r} {q[0]!r}"
            for i, (p, q) in enumerate(zip(positions.tolist(), wxyz.tolist(), strict=True))]
    path.write_text("# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n")
    return path


@pytest.fixture
def files(tmp_path: Path) -> dict[str, Path]:
    """The same drive as a z-up file (ROS bodies) and as a camera-frame estimate (camera bodies), plus
    both shifted 1 m north (targets to match against)."""
    positions, yaw = drive()
    body = yaw_matrices(yaw)
    camera_rot = ENU_TO_CAMERA @ body @ CAMERA_IN_BODY
    north = np.array([0.0, 1.0, 0.0])
    return {
        "z_up": write_tum(tmp_path / "z_up.txt", positions, body),
        "camera": write_tum(tmp_path / "camera.txt", positions @ ENU_TO_CAMERA.T, camera_rot),
        "z_up_north": write_tum(tmp_path / "z_up_north.txt", positions + north, body),
        "camera_north": write_tum(tmp_path / "camera_north.txt", (positions + north) @ ENU_TO_CAMERA.T, camera_rot),
    }


@pytest.fixture
def store(registry: Registry, tmp_path: Path) -> TrajectoryStore:
    return TrajectoryStore(registry, tmp_path / "cache")


def open_tum(store: TrajectoryStore, path: Path, up: str | None = None) -> Traversal:
    return Traversal.of(store.open(path, "tum", None if up is None else {"up_axis": up}))


def test_the_loaded_trajectory_carries_the_confs_up_axis(store: TrajectoryStore, files: dict[str, Path]) -> None:
    z_up, camera = open_tum(store, files["z_up"]), open_tum(store, files["camera"], "-y")
    assert (z_up.trajectory.meta.up_axis, z_up.trajectory.meta.ground_axes) == ("+z", (0, 1))
    assert (camera.trajectory.meta.up_axis, camera.trajectory.meta.ground_axes) == ("-y", (0, 2))
    # The class still declares +z: consumers must read the trajectory, not the parser.
    assert camera.parser.ground_axes == (0, 1)


def test_camera_frame_estimate_samples_as_the_z_up_motion(store: TrajectoryStore, files: dict[str, Path]) -> None:
    z_up, camera = open_tum(store, files["z_up"]), open_tum(store, files["camera"], "-y")
    # Same headings (the camera looks along the direction of travel), about the right axis.
    diff = heading_difference_deg(z_up.trajectory.headings_deg, camera.trajectory.headings_deg)
    assert np.abs(diff).max() < 1e-9
    np.testing.assert_allclose(np.diff(np.unwrap(np.radians(camera.trajectory.headings_deg)))[40:50],
                               np.radians(-9.0), atol=1e-12)  # a left turn lowers the heading by 9° a step
    for every_m, every_deg in [(1.0, math.inf), (2.0, 20.0), (math.inf, 15.0), (7.0, 40.0)]:
        want = curation.sample(z_up, every_m, every_deg).indices
        assert curation.sample(camera, every_m, every_deg).indices.tolist() == want.tolist()
    # Read with the default up axis (+z) the same file is measured in a vertical plane and about the
    # wrong axis: the sampling differs, so the test above would catch the up axis being ignored.
    wrong = open_tum(store, files["camera"])
    assert curation.sample(wrong, 2.0, 20.0).indices.tolist() != curation.sample(z_up, 2.0, 20.0).indices.tolist()


def test_matching_and_locations_use_the_trajectorys_plane(store: TrajectoryStore, files: dict[str, Path]) -> None:
    z_up, camera = open_tum(store, files["z_up"]), open_tum(store, files["camera"], "-y")
    z_target, cam_target = open_tum(store, files["z_up_north"]), open_tum(store, files["camera_north"], "-y")
    queries = curation.sample(z_up, 2.0, 20.0).indices
    params = MatchParams(radius_m=5.0)
    want = curation.match(z_up, queries, [z_target], params)[0]
    got = curation.match(camera, queries, [cam_target], params)[0]
    assert got.matches.tolist() == want.matches.tolist()
    np.testing.assert_allclose(got.delta_m, want.delta_m, atol=1e-9)
    assert np.nanmin(got.delta_m) > 0.0  # the 1 m shift is measured in the ground plane
    # Called without ground_axes, the matcher takes them from the reference trajectory too.
    direct = match_poses(camera.trajectory, queries, cam_target.trajectory, params)
    assert direct.matches.tolist() == want.matches.tolist()
    np.testing.assert_array_equal(discretise(camera.trajectory, 1.0, 15.0), discretise(z_up.trajectory, 1.0, 15.0))
    with pytest.raises(ConfError, match="ground plane"):
        curation.match(camera, queries, [z_target], params)


@pytest.mark.parametrize("up", UP_AXES)
def test_headings_turn_about_the_up_axis(up: str) -> None:
    east, north, forward = (np.array(v, float) for v in HEADING_AXES[up])
    up_vec = np.cross(east, north)
    assert up_vec.tolist() == [float(up[0] + "1") * (i == "xyz".index(up[1])) for i in range(3)]
    theta = np.radians(np.arange(0.0, 360.0, 30.0))
    # Body-to-frame rotations about the up vector by θ (counter-clockwise seen from above).
    turn = np.column_stack([np.cos(theta / 2), np.sin(theta / 2)[:, None] * up_vec])
    headings = headings_deg_about(turn, up)
    assert headings[0] == pytest.approx(np.degrees(math.atan2(forward @ east, forward @ north)) % 360.0)
    assert np.abs(heading_difference_deg(headings[0] - np.degrees(theta), headings)).max() < 1e-9
    # Pitching about the body's horizontal axis across the forward one leaves the heading alone.
    side = np.cross(forward, up_vec)
    pitch = np.array([math.cos(0.2), *(math.sin(0.2) * side)])
    assert headings_deg_about(pitch[None], up)[0] == pytest.approx(headings[0])


def test_camera_frame_headings_agree_with_kitti(shared_data: Path) -> None:
    traj = KittiParser().load(shared_data / "kitti_odometry" / "KITTI_00_gt.txt", KittiParser.resolve_conf({}))
    assert (traj.meta.up_axis, traj.meta.ground_axes) == ("-y", (0, 2))
    ours = headings_deg_about(traj.orientations_wxyz, "-y")
    # The same convention; the parser reads the (not exactly orthonormal) matrices, we their quaternions.
    assert np.abs(heading_difference_deg(traj.headings_deg, ours)).max() < 1e-4
    assert ((ours >= 0.0) & (ours < 360.0)).all()


def test_parsers_declaring_only_ground_axes_keep_them(tmp_path: Path, files: dict[str, Path]) -> None:
    legacy = type("Legacy", (TumParser,), {"name": "legacy_axes_test", "ground_axes": (0, 2)})
    traj = legacy().load(files["z_up"], legacy.resolve_conf({}))
    assert traj.meta.ground_axes == (0, 2)
    assert TumParser().load(files["camera"], {"up_axis": "-y"}).meta.ground_axes == (0, 2)


def test_the_disk_cache_keeps_the_up_axis(registry: Registry, tmp_path: Path, files: dict[str, Path]) -> None:
    TrajectoryStore(registry, tmp_path / "c").open(files["camera"], "tum", {"up_axis": "-y"})
    again = TrajectoryStore(registry, tmp_path / "c").open(files["camera"], "tum", {"up_axis": "-y"})
    assert again.from_cache  # read back from disk, not parsed again
    meta = again.trajectory.meta
    assert (meta.up_axis, meta.ground_axes, meta.orientation_frame) == ("-y", (0, 2), "frame")


@pytest.mark.parametrize("changes, word", [({"up_axis": "down"}, "up axis"), ({"ground_axes": (1, 1)}, "ground_axes"),
                                           ({"ground_axes": (0, 3)}, "ground_axes"),
                                           ({"orientation_frame": "enu?"}, "orientation_frame")])
def test_meta_fields_are_checked(changes: dict, word: str) -> None:
    with pytest.raises((OdovizError, ConfError), match=word):
        TrajectoryMeta(dataset="t", parser="t", parser_version="1", **changes)


def test_hand_built_trajectories_default_to_z_up() -> None:
    t = Trajectory(timestamps_s=np.arange(3.0), positions_xyz_m=np.zeros((3, 3)),
                   meta=TrajectoryMeta(dataset="t", parser="t", parser_version="1"))
    assert (t.meta.up_axis, t.meta.ground_axes, t.select(np.array([0, 2])).meta.ground_axes) == ("+z", (0, 1), (0, 1))


@pytest.mark.parametrize("up", UP_AXES)
def test_the_viewer_turns_each_up_axis_to_the_scenes_z(up: str) -> None:
    offsets = view_offsets(TumParser, {"up_axis": up})
    up_vec = np.cross(*(np.array(v, float) for v in HEADING_AXES[up][:2]))
    np.testing.assert_allclose(apply_offsets(up_vec[None], offsets)[0], [0.0, 0.0, 1.0], atol=1e-12)
    assert TumParser.default_offsets_of({"up_axis": "-y"}) == KittiParser.default_offsets


def test_a_camera_frame_estimate_is_shown_as_its_z_up_motion(store: TrajectoryStore, files: dict[str, Path]) -> None:
    z_up, camera = open_tum(store, files["z_up"]), store.open(files["camera"], "tum", {"up_axis": "-y"})
    shown = apply_offsets(camera.trajectory.positions_xyz_m, view_offsets(camera.parser, camera.conf))
    np.testing.assert_allclose(shown, z_up.trajectory.positions_xyz_m, atol=1e-9)
    assert list(camera.summary["defaults"]["offsets"]["rotation_deg"]) == [-90.0, 0.0, 0.0]
