"""KITTI Odometry parser: real sequence 00 and 04 excerpts, times-file discovery, images, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.rotations import euler_zyx_to_matrix, wxyz_to_matrix
from odoviz_server.model.summary import summarize
from odoviz_server.parsers.kitti import KittiParser

PARSER = KittiParser()
IDENTITY = "1 0 0 {x} 0 1 0 0 0 0 1 {z}"


def load(path: Path, **conf) -> object:
    return PARSER.load(path, KittiParser.resolve_conf(conf))


def write_poses(root: Path, lines: list[str], times: list[str] | None = None, seq: str = "00") -> Path:
    """``root/kitti/poses/<seq>.txt`` (and ``sequences/<seq>/times.txt``) with the given lines."""
    poses = root / "kitti" / "poses" / f"{seq}.txt"
    poses.parent.mkdir(parents=True, exist_ok=True)
    poses.write_text("\n".join(lines) + "\n")
    if times is not None:
        times_file = root / "kitti" / "sequences" / seq / "times.txt"
        times_file.parent.mkdir(parents=True, exist_ok=True)
        times_file.write_text("\n".join(times) + "\n")
    return poses


def straight(n: int) -> list[str]:
    return [IDENTITY.format(x=0, z=float(i)) for i in range(n)]


def expect_error(path: Path, line: int | None, file: Path | None = None, **conf) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path, **conf)
    err = info.value
    assert err.file == str(file or path)
    assert err.line == line
    assert str(file or path) in str(err) and (line is None or f":{line}:" in str(err))
    return err


# -- real data ---------------------------------------------------------------------------------------


def test_kitti_00_real_facts(shared_data):
    path = shared_data / "kitti_odometry" / "KITTI_00_gt.txt"
    traj = load(path)
    assert len(traj) == 4541
    summary = summarize(traj, KittiParser)
    assert 3650 < summary["path_length_m"] < 3750  # "about 3.7 km"; measured 3722 m on x-z
    # Times come from the sibling KITTI_00_gt_times.txt, not the 0.1 s fallback.
    assert traj.timestamps_s[1] == pytest.approx(0.1037359)
    assert traj.meta.source_files[1].endswith("KITTI_00_gt_times.txt") and not traj.meta.notes
    assert np.allclose(traj.orientations_wxyz[0], [1, 0, 0, 0], atol=1e-6)
    assert min(traj.headings_deg[0], 360.0 - traj.headings_deg[0]) < 1e-6
    # The last line's translation column (tx, ty, tz).
    assert traj.positions_xyz_m[-1].tolist() == [-5.583931, -3.562758, 96.96153]


def test_kitti_00_ground_plane_is_x_z(shared_data):
    traj = load(shared_data / "kitti_odometry" / "KITTI_00_gt.txt")
    # y (down) barely moves compared with x and z: the car drives on the x-z plane.
    spread = traj.positions_xyz_m.max(axis=0) - traj.positions_xyz_m.min(axis=0)
    assert spread[1] < 0.1 * min(spread[0], spread[2])
    assert KittiParser.ground_axes == (0, 2)


def test_kitti_04_excerpt_finds_time_folder(shared_data):
    traj = load(shared_data / "kitti_odometry" / "anecjong_seq04_first3" / "poses" / "04.txt")
    assert len(traj) == 3
    assert traj.timestamps_s.tolist() == pytest.approx([0.0, 0.1041284, 0.2082536])
    assert traj.meta.source_files[1].endswith("time/04.txt")


def test_detect_picks_kitti_for_real_files(shared_data, registry):
    assert registry.detect(shared_data / "kitti_odometry" / "KITTI_00_gt.txt").name == "kitti"
    assert registry.detect(shared_data / "kitti_odometry" / "anecjong_seq04_first3" / "poses" / "04.txt").name == "kitti"
    scores = dict(registry.scores(shared_data / "kitti_odometry" / "KITTI_00_gt_times.txt"))
    assert scores["kitti"] == 0.0


def test_sniffer_rejects_other_numeric_tables(shared_data):
    assert KittiParser.sniff(Path("x.txt"), "0 1 2 3 4 5 6 7\n8 9 10 11 12 13 14 15\n") == 0.0  # TUM-like
    assert KittiParser.sniff(Path("x.txt"), "0001.jpg 1.0 2.0\n") == 0.0  # New College
    # 12 numbers that are not a rotation (e.g. a GPS log with 12 fields) are not KITTI.
    assert KittiParser.sniff(Path("x.log"), "1250000000 5 -27.5 153.0 10 0 0 0 0 0 0 0.1\n" * 2) == 0.0
    head = (shared_data / "kitti_odometry" / "KITTI_00_gt.txt").read_text()[:4096]
    assert KittiParser.sniff(Path("00.txt"), head) > 0.5


# -- behaviour ---------------------------------------------------------------------------------------


def test_times_file_in_official_layout(tmp_path):
    poses = write_poses(tmp_path, straight(3), ["0.0", "0.5", "1.25"])
    traj = load(poses)
    assert traj.timestamps_s.tolist() == [0.0, 0.5, 1.25]
    assert traj.positions_xyz_m[:, 2].tolist() == [0.0, 1.0, 2.0]


def test_no_times_file_uses_index_and_notes_it(tmp_path):
    poses = write_poses(tmp_path, straight(4))
    traj = load(poses)
    assert traj.timestamps_s.tolist() == pytest.approx([0.0, 0.1, 0.2, 0.3])
    assert any("no times file" in note for note in traj.meta.notes)
    assert load(poses, frame_period_s=0.5).timestamps_s.tolist() == [0.0, 0.5, 1.0, 1.5]


@pytest.mark.parametrize("name", ["times.txt", "00_times.txt"])
def test_times_file_siblings(tmp_path, name):
    poses = write_poses(tmp_path, straight(2))
    (poses.parent / name).write_text("3.0\n4.0\n")
    assert load(poses).timestamps_s.tolist() == [3.0, 4.0]


def test_heading_follows_forward_axis_on_x_z_plane(tmp_path):
    # Camera turned 90° to its right: forward (z) now points along +x ("east") -> heading 90°.
    # That is a rotation about y (down) by +90°: columns are the camera axes in the world.
    yaw_right = "0 0 1 0 0 1 0 0 -1 0 0 0"
    yaw_left = "0 0 -1 0 0 1 0 0 1 0 0 0"
    traj = load(write_poses(tmp_path, [IDENTITY.format(x=0, z=0), yaw_right, yaw_left]))
    assert traj.headings_deg.tolist() == pytest.approx([0.0, 90.0, 270.0])


def test_image_paths_follow_the_sequence_layout(tmp_path, shared_data):
    poses = write_poses(tmp_path, straight(8))
    traj = load(poses)
    root = tmp_path / "kitti"
    assert PARSER.image_path(traj, 5, "cam_2") == root / "sequences" / "00" / "image_2" / "000005.png"
    assert PARSER.image_path(traj, 0, "cam_0") == root / "sequences" / "00" / "image_0" / "000000.png"
    assert PARSER.image_path(traj, 0, "stereo") is None
    real = load(shared_data / "kitti_odometry" / "KITTI_00_gt.txt")
    assert PARSER.image_path(real, 4540, "cam_3") == \
        shared_data / "kitti_odometry" / "sequences" / "00" / "image_3" / "004540.png"


def test_conf_is_validated(tmp_path):
    poses = write_poses(tmp_path, straight(2))
    with pytest.raises(ConfError, match="unknown conf key"):
        KittiParser.resolve_conf({"fps": 10})
    with pytest.raises(ConfError, match="must be > 0"):
        load(poses, frame_period_s=0.0)
    with pytest.raises(ConfError, match="must be float"):
        KittiParser.resolve_conf({"frame_period_s": "fast"})


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(*[st.floats(-math.pi, math.pi)] * 3, *[st.floats(-1e3, 1e3)] * 3),
                min_size=1, max_size=12))
def test_written_poses_read_back(tmp_path, poses):
    rpy = np.array([p[:3] for p in poses])
    rot = euler_zyx_to_matrix(rpy[:, 0], rpy[:, 1], rpy[:, 2])
    t = np.array([p[3:] for p in poses])
    lines = [" ".join(f"{v:.9e}" for v in np.column_stack([r, tt]).ravel()) for r, tt in zip(rot, t, strict=True)]
    traj = load(write_poses(tmp_path / "h", lines))
    assert np.allclose(traj.positions_xyz_m, t, atol=1e-6)
    assert np.allclose(wxyz_to_matrix(traj.orientations_wxyz), rot, atol=1e-7)


# -- bad input ---------------------------------------------------------------------------------------

GOOD = IDENTITY.format(x=0, z=0)


@pytest.mark.parametrize("lines,line", [
    (["r11 r12 r13 tx r21 r22 r23 ty r31 r32 r33 tz", GOOD], 1),  # a header KITTI does not have
    ([GOOD, "1 0 0 0 0 1 0 0 0 0 1"], 2),  # truncated: 11 fields
    ([GOOD, GOOD, GOOD + " 7"], 3),  # 13 fields
    ([GOOD, "1 0 0 0 0 1 0 zero 0 0 1 0"], 2),  # non-numeric
    ([GOOD, "1 0 0 nan 0 1 0 0 0 0 1 0"], 2),  # NaN
    ([GOOD, GOOD, "2 0 0 0 0 1 0 0 0 0 1 0"], 3),  # not a rotation
    ([GOOD, "-1 0 0 0 0 1 0 0 0 0 1 0"], 2),  # a reflection (det -1)
])
def test_bad_lines_name_file_and_line(tmp_path, lines, line):
    expect_error(write_poses(tmp_path, lines), line)


def test_empty_and_binary_files(tmp_path):
    poses = write_poses(tmp_path, [])
    poses.write_bytes(b"")
    expect_error(poses, None)
    poses.write_bytes(GOOD.encode() + b"\n\x00\x01\x02garbage\xff\n")
    expect_error(poses, 2)


def test_crlf_bom_and_trailing_whitespace_parse(tmp_path):
    plain = load(write_poses(tmp_path / "a", straight(3)))
    poses = write_poses(tmp_path / "b", straight(3))
    poses.write_bytes(b"\xef\xbb\xbf" + b"".join(f"{ln}  \t\r\n".encode() for ln in straight(3)))
    odd = load(poses)
    assert np.array_equal(odd.positions_xyz_m, plain.positions_xyz_m)


def test_times_file_problems(tmp_path):
    poses = write_poses(tmp_path, straight(3), ["0.0", "0.2", "0.1"])
    times = tmp_path / "kitti" / "sequences" / "00" / "times.txt"
    expect_error(poses, 3, file=times)  # non-monotonic
    times.write_text("0.0\n0.1\n")
    err = expect_error(poses, 3, file=times)  # one timestamp short: the missing line
    assert "2 timestamps" in err.reason
    times.write_text("0.0\n0.1\n0.2\n0.3\n")
    expect_error(poses, 4, file=times)  # one too many
    times.write_text("0.0\nsoon\n0.2\n")
    expect_error(poses, 2, file=times)


# -- estimates beside ground truth, times files of estimators' layouts ----------------------------


def test_estimate_beside_real_ground_truth_times(tmp_path, shared_data):
    """An estimate named as evo's (``KITTI_00_ORB.txt``) beside ``KITTI_00_gt_times.txt`` gets the real
    times (470.58 s), not index × 0.1 s (454.0 s), and is not called ground truth."""
    real = shared_data / "kitti_odometry"
    (tmp_path / "KITTI_00_gt_times.txt").symlink_to(real / "KITTI_00_gt_times.txt")
    estimate = tmp_path / "KITTI_00_ORB.txt"
    estimate.symlink_to(real / "KITTI_00_gt.txt")  # the same 4541 lines stand in for an estimate
    traj = load(estimate)
    assert traj.timestamps_s[-1] == pytest.approx(470.5816) and not traj.meta.notes
    assert traj.meta.source_files[1].endswith("KITTI_00_gt_times.txt")
    assert traj.meta.pose_source.startswith("estimated poses")
    assert "ground-truth" in load(real / "KITTI_00_gt.txt").meta.pose_source


@pytest.mark.parametrize("layout", ["results/orb_slam2/data/00.txt", "results/orb_slam2/00.txt"])
def test_times_file_of_an_estimators_results_folder(tmp_path, layout):
    """KITTI devkit results (``results/<method>/data/NN.txt``) below the dataset's ``sequences/NN/times.txt``
    (or ``dataset/sequences/...``), also through the CLI's opener (confined to companion_folder)."""
    from odoviz_server.io.confined import ConfinedFiles

    for n, top in enumerate(("", "dataset/")):
        base = tmp_path / str(n)
        times = base / f"{top}sequences" / "00" / "times.txt"
        times.parent.mkdir(parents=True, exist_ok=True)
        times.write_text("0.0\n0.25\n0.5\n")
        estimate = base / layout
        estimate.parent.mkdir(parents=True, exist_ok=True)
        estimate.write_text("\n".join(straight(3)) + "\n")
        files = ConfinedFiles.beside(estimate, KittiParser.companion_folder(estimate))
        traj = KittiParser(files).load(estimate, KittiParser.resolve_conf({}))
        assert traj.timestamps_s.tolist() == [0.0, 0.25, 0.5], (top, layout)
        assert traj.meta.source_files[1] == str(times)
        assert traj.meta.pose_source.startswith("estimated poses")


def test_conf_times_file_names_it(tmp_path):
    poses = write_poses(tmp_path, straight(3), ["0", "1", "2"])  # the official times.txt exists too ...
    (poses.parent / "my_times.txt").write_text("0.0\n0.5\n1.0\n")
    traj = load(poses, times_file="my_times.txt")  # ... but the conf's file wins
    assert traj.timestamps_s.tolist() == [0.0, 0.5, 1.0]
    assert KittiParser.companions(poses, {"times_file": "my_times.txt"}) == [poses.parent / "my_times.txt"]
    from odoviz_server.errors import NotFoundError
    with pytest.raises(NotFoundError, match="missing.txt"):
        load(poses, times_file="missing.txt")


def test_conf_times_file_goes_through_the_confined_opener(tmp_path):
    from odoviz_server.errors import NotFoundError, PathError
    from odoviz_server.io.confined import ConfinedFiles

    root = tmp_path / "root"
    poses = write_poses(root, straight(3))
    (tmp_path / "secret.txt").write_text("0\n1\n2\n")
    (poses.parent / "link.txt").symlink_to(tmp_path / "secret.txt")
    parser = KittiParser(ConfinedFiles(root))
    with pytest.raises(PathError, match="leads outside") as info:  # a planted link: refused, never read
        parser.load(poses, KittiParser.resolve_conf({"times_file": "link.txt"}))
    assert "0\n1" not in str(info.value)
    with pytest.raises(NotFoundError):  # lexically outside the root: it does not exist for the opener
        parser.load(poses, KittiParser.resolve_conf({"times_file": "../../../secret.txt"}))


@pytest.mark.parametrize("path, truth", [
    ("kitti/poses/00.txt", True),
    ("dataset/poses/07.txt", True),
    ("evo/KITTI_00_gt.txt", True),
    ("gt/00.txt", True),
    ("groundtruth/00.txt", True),
    ("evo/KITTI_00_ORB.txt", False),
    ("evo/KITTI_00_SPTAM.txt", False),
    ("results/orb_slam2/data/00.txt", False),
    ("orb/CameraTrajectory.txt", False),
])
def test_ground_truth_only_where_name_or_folder_says_so(path, truth):
    from odoviz_server.parsers.kitti import is_ground_truth, pose_source

    assert is_ground_truth(Path(path)) is truth
    assert pose_source(Path(path)).startswith("ground-truth" if truth else "estimated")


def test_summary_lengths_on_the_camera_frame_ground_plane(shared_data):
    traj = load(shared_data / "kitti_odometry" / "KITTI_00_gt.txt")
    summary = summarize(traj, KittiParser)
    assert summary["ground_plane"] == "x-z (up -y)" and KittiParser.up_axis == "-y"
    assert summary["path_length_ground_m"] == summary["path_length_m"]
    p = traj.positions_xyz_m
    assert summary["path_length_3d_m"] == pytest.approx(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    assert summary["path_length_ground_m"] < summary["path_length_3d_m"] < 1.01 * summary["path_length_ground_m"]
