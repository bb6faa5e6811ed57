"""TUM trajectory parser: values, heading convention, sniffing against the other numeric formats, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.parsers.tum import TumParser

PARSER = TumParser()
LINES = ["# timestamp tx ty tz qx qy qz qw",
         "1.0 0 0 0 0 0 0 1",
         f"1.5 1 2 3 0 0 {math.sin(math.pi / 4)} {math.cos(math.pi / 4)}",  # yaw +90° (CCW about z)
         "2.0 2 2 3 0 0 1 0"]  # yaw 180°


def load(path: Path, **conf) -> object:
    return PARSER.load(path, TumParser.resolve_conf(conf))


def write(tmp_path: Path, content: str | bytes, name: str = "traj.txt") -> Path:
    path = tmp_path / name
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def expect_error(path: Path, line: int | None) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path)
    assert info.value.file == str(path) and info.value.line == line
    assert line is None or f"{path}:{line}:" in str(info.value)
    return info.value


def test_values_and_quaternion_order(tmp_path):
    traj = load(write(tmp_path, "\n".join(LINES) + "\n"))
    assert traj.timestamps_s.tolist() == [1.0, 1.5, 2.0]
    assert traj.positions_xyz_m[1].tolist() == [1.0, 2.0, 3.0]
    assert traj.orientations_wxyz[0].tolist() == [1.0, 0.0, 0.0, 0.0]  # qw moved first
    assert traj.orientations_wxyz[1] == pytest.approx([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)])


def test_heading_is_clockwise_from_world_y(tmp_path):
    # Body x along world x ("east") is heading 90°; turned 90° CCW (to +y, "north") it is 0°; 180° is 270°.
    traj = load(write(tmp_path, "\n".join(LINES) + "\n"))
    assert traj.headings_deg.tolist() == pytest.approx([90.0, 0.0, 270.0], abs=1e-9)


def test_quaternions_are_normalised(tmp_path):
    traj = load(write(tmp_path, "0 0 0 0 0 0 0 2\n1 0 0 0 0 0 0 3\n"))
    assert np.allclose(traj.orientations_wxyz, [[1, 0, 0, 0]] * 2)


def test_detect_picks_tum_over_other_numeric_formats(tmp_path, registry):
    assert registry.detect(write(tmp_path, "\n".join(LINES) + "\n")).name == "tum"
    assert TumParser.sniff(Path("a.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n" * 2) == 0.0  # KITTI
    assert TumParser.sniff(Path("a.txt"), "0001.jpg 1 2\n0002.jpg 1 2\n") == 0.0  # New College


def test_conf_is_validated():
    with pytest.raises(ConfError, match="unknown conf key"):
        TumParser.resolve_conf({"scale": 1.0})


@pytest.mark.parametrize("lines,line", [
    (["timestamp tx ty tz qx qy qz qw", LINES[1]], 1),  # a header that is not a comment
    ([LINES[1], "2.0 0 0 0 0 0 0"], 2),  # truncated
    ([LINES[1], "2.0 0 0 0 0 0 0 1 5"], 2),  # wrong column count
    ([LINES[1], "2.0 0 0 zero 0 0 0 1"], 2),  # non-numeric
    ([LINES[1], "2.0 0 0 nan 0 0 0 1"], 2),  # NaN
    ([LINES[1], "0.5 0 0 0 0 0 0 1"], 2),  # non-monotonic
    (["# c", LINES[1], "2.0 0 0 0 0 0 0 0"], 3),  # zero quaternion
])
def test_bad_lines_name_file_and_line(tmp_path, lines, line):
    expect_error(write(tmp_path, "\n".join(lines) + "\n"), line)


def test_empty_and_binary(tmp_path):
    expect_error(write(tmp_path, b""), None)
    expect_error(write(tmp_path, LINES[1].encode() + b"\n\x00\x7f\x80\n"), 2)


def test_crlf_bom_trailing_whitespace_parse(tmp_path):
    traj = load(write(tmp_path, b"\xef\xbb\xbf" + "".join(f"{ln} \t\r\n" for ln in LINES).encode()))
    assert len(traj) == 3 and traj.positions_xyz_m[2].tolist() == [2.0, 2.0, 3.0]


# -- files as users have them: repeated timestamps, frames, lengths, CSV forced in ---------------------
#: The head of a TUM RGB-D ground-truth file as the benchmark ships it (4-decimal stamps and values),
#: with the exactly repeated stamps real files carry: two different poses at 1305031098.6659 and three
#: at 1305031098.7159.
GROUNDTRUTH = """# ground truth trajectory
# file: 'rgbd_dataset_freiburg1_xyz.bag'
# timestamp tx ty tz qx qy qz qw
1305031098.6259 1.3563 0.6305 1.6380 0.6132 0.5962 -0.3311 -0.3986
1305031098.6359 1.3543 0.6325 1.6360 0.6130 0.5966 -0.3316 -0.3980
1305031098.6659 1.3524 0.6344 1.6341 0.6128 0.5969 -0.3320 -0.3976
1305031098.6659 1.3520 0.6348 1.6337 0.6127 0.5970 -0.3321 -0.3974
1305031098.6959 1.3503 0.6362 1.6322 0.6126 0.5972 -0.3324 -0.3971
1305031098.7159 1.3484 0.6381 1.6303 0.6124 0.5975 -0.3327 -0.3968
1305031098.7159 1.3480 0.6385 1.6300 0.6124 0.5976 -0.3328 -0.3967
1305031098.7159 1.3477 0.6389 1.6296 0.6123 0.5977 -0.3329 -0.3966
1305031098.7459 1.3461 0.6401 1.6283 0.6122 0.5979 -0.3331 -0.3963
"""


def test_repeated_timestamps_load_by_default_and_are_counted(tmp_path):
    traj = load(write(tmp_path, GROUNDTRUTH))
    assert len(traj) == 9 and traj.indices.tolist() == list(range(9))
    assert traj.meta.notes == ("3 rows repeat the previous row's timestamp: kept (conf repeated_timestamps = 'keep')",)
    assert traj.positions_xyz_m[3].tolist() == [1.3520, 0.6348, 1.6337]  # the second pose at 1305031098.6659


def test_repeated_timestamps_drop_keeps_the_first_row_of_each_stamp(tmp_path):
    traj = load(write(tmp_path, GROUNDTRUTH), repeated_timestamps="drop")
    assert len(traj) == 6 and np.all(np.diff(traj.timestamps_s) > 0)
    assert traj.indices.tolist() == [0, 1, 2, 4, 5, 8]  # file rows kept
    assert traj.positions_xyz_m[2].tolist() == [1.3524, 0.6344, 1.6341]
    assert "3 rows" in traj.meta.notes[0] and "dropped" in traj.meta.notes[0]


def test_repeated_timestamps_refuse_names_the_line(tmp_path):
    path = write(tmp_path, GROUNDTRUTH)
    with pytest.raises(ParseError) as info:
        load(path, repeated_timestamps="refuse")
    assert info.value.line == 7 and "repeats" in info.value.reason and "'keep'" in info.value.reason


def test_timestamps_going_back_are_refused_whatever_the_policy(tmp_path):
    lines = GROUNDTRUTH.splitlines()
    lines[6], lines[7] = lines[7], lines[6]  # 1305031098.6959 before the second 1305031098.6659
    path = write(tmp_path, "\n".join(lines) + "\n")
    for policy in ("keep", "drop", "refuse"):
        with pytest.raises(ParseError) as info:
            load(path, repeated_timestamps=policy)
        assert info.value.line == 8 and "time goes back" in info.value.reason


def test_repeat_policy_and_up_axis_are_validated():
    with pytest.raises(ConfError, match="repeated_timestamps"):
        TumParser.resolve_conf({"repeated_timestamps": "merge"})
    with pytest.raises(ConfError, match="up_axis"):
        TumParser.resolve_conf({"up_axis": "up"})


def test_interpolation_at_repeated_stamps_is_defined_and_takes_the_later_row(tmp_path):
    from odoviz_server.model.interpolate import bracket, lerp

    traj = load(write(tmp_path, GROUNDTRUTH))
    t = traj.timestamps_s
    with np.errstate(all="raise"):  # no division by a zero span, no NaN
        b = bracket(t, np.array([t[0] - 1, t[2], (t[3] + t[4]) / 2, t[5], t[-1], t[-1] + 1]))
        x = lerp(traj.positions_xyz_m[:, 0], b)
    assert np.isfinite(x).all()
    assert x[1] == 1.3520 and x[3] == 1.3477  # at a repeated stamp: the last row sharing it
    assert x[2] == pytest.approx((1.3520 + 1.3503) / 2)
    # Records ending in a repeat: at the end the later row, past it too (flagged outside the span).
    b = bracket(np.array([0.0, 1.0, 1.0]), np.array([1.0, 2.0]))
    assert lerp(np.array([0.0, 5.0, 7.0]), b).tolist() == [7.0, 7.0] and b.in_span.tolist() == [True, False]


def test_sampling_with_repeated_stamps_is_deterministic(tmp_path):
    from odoviz_server.curation.sampling import adaptive_sample

    traj = load(write(tmp_path, GROUNDTRUTH))
    with np.errstate(all="raise"):
        kept = adaptive_sample(traj, 0.0005)
    assert kept.tolist() == adaptive_sample(traj, 0.0005).tolist()
    assert kept[0] == 0 and np.all(np.diff(kept) > 0) and len(kept) == 9  # every step is > 0.5 mm
    dropped = load(write(tmp_path, GROUNDTRUTH, "b.txt"), repeated_timestamps="drop")
    assert len(adaptive_sample(dropped, 0.0005)) == 6


def test_info_counts_repeats_and_shows_both_lengths(tmp_path, capsys, monkeypatch):
    from odoviz_server.cli.main import main

    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "state"))
    path = write(tmp_path, GROUNDTRUTH)
    assert main(["info", str(path)]) == 0
    out = capsys.readouterr().out
    assert "3 rows repeat the previous row's timestamp" in out
    assert "path_length_3d_m" in out and "path_length_ground_m" in out and "x-y (up +z)" in out


#: A trajectory climbing a ramp along x (3-4-5 steps in x-z) and an estimate of it written in a camera
#: frame (x right, y down, z forward) the way ORB-SLAM writes TUM files.
RAMP = "0.0 0 0 0 0 0 0 1\n1.0 3 0 4 0 0 0 1\n2.0 6 0 8 0 0 0 1\n"


def test_summary_has_3d_and_ground_plane_lengths(tmp_path, registry):
    from odoviz_server.model.trajectory_store import TrajectoryStore

    store = TrajectoryStore(registry, tmp_path / "cache")
    path = write(tmp_path, RAMP)
    z_up = store.open(path, "tum").summary
    assert z_up["path_length_3d_m"] == pytest.approx(10.0)  # what evo reports
    assert z_up["path_length_ground_m"] == pytest.approx(6.0) and z_up["ground_plane"] == "x-y (up +z)"
    assert z_up["path_length_m"] == z_up["path_length_ground_m"]  # the older name
    camera = store.open(path, "tum", {"up_axis": "-y"}).summary
    assert camera["path_length_3d_m"] == pytest.approx(10.0)
    assert camera["path_length_ground_m"] == pytest.approx(10.0) and camera["ground_plane"] == "x-z (up -y)"
    assert store.open(path, "tum", {"up_axis": "+x"}).summary["path_length_ground_m"] == pytest.approx(8.0)


def test_comma_separated_file_forced_into_tum_says_so(tmp_path):
    euroc = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []\n"
             "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152\n")
    err = expect_error(write(tmp_path, euroc, "data.csv"), 2)
    assert "comma-separated" in err.reason and "expected 8 fields" not in err.reason
    spaced = "1.0, 0, 0, 0, 0, 0, 0, 1\n"  # 8 fields by whitespace, but with commas stuck to them
    assert "comma-separated" in expect_error(write(tmp_path, spaced, "s.txt"), 1).reason


def test_up_axis_declarations_give_the_ground_plane():
    from odoviz_server.model.parser_base import UP_AXES, Parser, ground_axes_for

    assert [ground_axes_for(a) for a in UP_AXES] == [(1, 2), (1, 2), (0, 2), (0, 2), (0, 1), (0, 1)]
    with pytest.raises(ConfError):
        ground_axes_for("z-up")

    class CameraFrame(TumParser):
        name = "camera_frame_test"
        up_axis = "-y"

    assert CameraFrame.ground_axes == (0, 2) and TumParser.ground_axes == (0, 1)
    assert CameraFrame.ground_plane_of(None) == "x-z (up -y)"
    with pytest.raises(TypeError, match="contradict"):
        type("Bad", (Parser,), {"up_axis": "+z", "ground_axes": (0, 2)})
    # A parser that only states ground_axes keeps them, named without an up axis.
    legacy = type("Legacy", (TumParser,), {"name": "legacy_test", "ground_axes": (0, 2)})
    assert legacy.ground_axes_of(None) == (0, 2) and legacy.ground_plane_of(None) == "x-z"
    assert TumParser.ground_axes_of({"up_axis": "-y"}) == (0, 2)


def test_api_summary_has_lengths_and_repeat_count(tmp_path, registry):
    from fastapi.testclient import TestClient

    from odoviz_server.app import create_app
    from odoviz_server.settings import Settings

    data = tmp_path / "data"
    (data / "tum").mkdir(parents=True)
    write(data / "tum", GROUNDTRUTH, "groundtruth.txt")
    write(data / "tum", RAMP, "orb_estimate.txt")
    client = TestClient(create_app(Settings(data_root=data, state_dir=tmp_path / "state"), registry),
                        raise_server_exceptions=False)
    s = client.post("/api/trajectories", json={"path": "tum/groundtruth.txt"}).json()
    assert s["poses"] == 9 and s["notes"][0].startswith("3 rows repeat")
    s = client.post("/api/trajectories", json={"path": "tum/orb_estimate.txt", "parser": "tum",
                                               "conf": {"up_axis": "-y"}}).json()
    assert (s["path_length_3d_m"], s["path_length_ground_m"], s["ground_plane"]) == \
        (pytest.approx(10.0), pytest.approx(10.0), "x-z (up -y)")
    r = client.post("/api/trajectories", json={"path": "tum/groundtruth.txt", "conf": {"repeated_timestamps": "refuse"}})
    assert r.status_code == 422 and r.json()["error"] == "ParseError" and "repeats" in str(r.json())
