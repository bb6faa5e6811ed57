"""EuRoC MAV / ASL ground-truth parser: the full state file, the pose-only variants, sniffing, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.summary import summarize
from odoviz_server.parsers.euroc import EurocParser

PARSER = EurocParser()
HEADER = ("#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
          "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
          "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]")
#: Rows as state_groundtruth_estimate0/data.csv has them: 200 Hz (5 ms, not a whole number of µs
#: apart), 6 decimals, no spaces, velocities and biases after the quaternion.
ROWS = [
    "1403636580838555648,4.688319,-1.786938,0.783338,0.534108,-0.153029,-0.827383,-0.082152,"
    "-0.027876,0.033207,0.800006,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593",
    "1403636580843555328,4.688177,-1.786770,0.787350,0.534640,-0.152990,-0.826976,-0.082863,"
    "-0.029272,0.033992,0.804771,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593",
    "1403636580848555520,4.688028,-1.786598,0.791382,0.535178,-0.152945,-0.826562,-0.083605,"
    "-0.030275,0.034776,0.808699,-0.003172,0.021267,0.078502,-0.025266,0.136696,0.075593",
]


def write(tmp_path: Path, content: str | bytes, name: str = "mav0/state_groundtruth_estimate0/data.csv") -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def full(rows: list[str] = ROWS) -> str:
    return "\n".join([HEADER, *rows]) + "\n"


def load(path: Path, **conf) -> object:
    return PARSER.load(path, EurocParser.resolve_conf(conf))


def expect_error(path: Path, line: int | None, word: str, **conf) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path, **conf)
    assert info.value.file == str(path) and info.value.line == line, info.value.message
    assert word in info.value.reason, info.value.reason
    return info.value


def test_full_state_file_values(tmp_path):
    traj = load(write(tmp_path, full()))
    assert len(traj) == 3
    assert traj.timestamps_s.tolist() == [1403636580.838555648, 1403636580.843555328, 1403636580.848555520]
    assert traj.timestamps_us is None  # nanoseconds are not whole microseconds
    assert traj.positions_xyz_m[1].tolist() == [4.688177, -1.786770, 0.787350]
    q = np.array([0.534108, -0.153029, -0.827383, -0.082152])  # w first in the file, as in the trajectory
    assert traj.orientations_wxyz[0] == pytest.approx(q / np.linalg.norm(q))
    assert "z up" in traj.meta.frame and traj.meta.dataset == "EuRoC MAV"
    assert any("velocities and IMU biases" in n for n in traj.meta.notes)


def test_detected_from_its_header(tmp_path, registry):
    path = write(tmp_path, full())
    assert registry.detect(path) is EurocParser
    assert EurocParser.sniff(path, full()) == 1.0
    assert EurocParser.sniff(path, HEADER[:30]) == 1.0  # the head may be cut inside the header
    # IMU and camera files of the same sequence are not pose files.
    imu = "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],a_RS_S_x [m s^-2]\n"
    assert EurocParser.sniff(path, imu + "1403636579758555392,-0.099134701513277898,0.14730578886832138\n") == 0.0
    assert EurocParser.sniff(path, "#timestamp [ns],filename\n1403636579763555584,1403636579763555584.png\n") == 0.0
    assert EurocParser.sniff(path, "1.0 0 0 0 0 0 0 1\n") == 0.0  # TUM


def test_pose_only_variants_load(tmp_path, registry):
    """evo's ``*_groundtruth.csv`` and other tools' files: 8 columns, ', ' separators, a trailing
    comma on every line, or no header at all."""
    pose_only = [",".join(r.split(",")[:8]) for r in ROWS]
    short_header = ", ".join(HEADER.split(", ")[:8])
    want = load(write(tmp_path, full()))
    for name, text in [
        ("V1_01_easy_groundtruth.csv", "\n".join([short_header, *pose_only]) + "\n"),
        ("spaced.csv", "\n".join([short_header, *(r.replace(",", ", ") for r in pose_only)]) + "\n"),
        ("trailing.csv", "\n".join([short_header + ",", *(r + "," for r in pose_only)]) + "\n"),
        ("euroc/headerless.csv", "\n".join(pose_only) + "\n"),
    ]:
        path = write(tmp_path, text, name)
        assert registry.detect(path) is EurocParser, name
        traj = load(path)
        np.testing.assert_array_equal(traj.timestamps_s, want.timestamps_s)
        np.testing.assert_array_equal(traj.positions_xyz_m, want.positions_xyz_m)
        assert not traj.meta.notes


def test_repeats_compare_exact_nanoseconds(tmp_path):
    # 1 ns apart: equal as float64 seconds, but not a repeat.
    one_ns = ROWS[0].replace("1403636580838555648", "1403636580838555649", 1)
    traj = load(write(tmp_path, full([ROWS[0], one_ns, ROWS[1]])))
    assert len(traj) == 3 and not traj.meta.notes[:-1]
    repeated = load(write(tmp_path, full([ROWS[0], ROWS[0], ROWS[1]]), "r.csv"))
    assert len(repeated) == 3 and repeated.meta.notes[0].startswith("1 row repeat")
    assert len(load(write(tmp_path, full([ROWS[0], ROWS[0], ROWS[1]]), "d.csv"), repeated_timestamps="drop")) == 2
    expect_error(write(tmp_path, full([ROWS[0], ROWS[0]]), "x.csv"), 3, "repeats", repeated_timestamps="refuse")
    expect_error(write(tmp_path, full([ROWS[1], ROWS[0]]), "b.csv"), 3, "time goes back")
    with pytest.raises(ConfError):
        EurocParser.resolve_conf({"repeated_timestamps": "average"})


def test_summary_lengths(tmp_path):
    traj = load(write(tmp_path, full()))
    summary = summarize(traj, EurocParser)
    p = traj.positions_xyz_m
    assert summary["path_length_3d_m"] == pytest.approx(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    assert summary["path_length_ground_m"] == pytest.approx(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum())
    assert summary["ground_plane"] == "x-y (up +z)"


@pytest.mark.parametrize("rows, line, word", [
    ([ROWS[0], ROWS[1].rsplit(",", 1)[0]], 3, "expected"),  # truncated line
    ([ROWS[0], ROWS[1] + ",0.1,0.2"], 3, "expected"),  # extra columns
    ([ROWS[0], "1403636580843555328.5" + ROWS[1][19:]], 3, "integer timestamp"),
    ([ROWS[0], "-1" + ROWS[1][19:]], 3, "integer timestamp"),
    ([ROWS[0], ROWS[1].replace("4.688177", "nan")], 3, "finite"),
    ([ROWS[0], ROWS[1].replace("4.688177", "x")], 3, "not a number"),
    ([ROWS[0], ROWS[1].replace("0.534640,-0.152990,-0.826976,-0.082863", "0,0,0,0")], 3, "quaternion is zero"),
])
def test_bad_lines_name_file_and_line(tmp_path, rows, line, word):
    expect_error(write(tmp_path, full(rows)), line, word)


def test_empty_header_only_and_whitespace_separated(tmp_path):
    expect_error(write(tmp_path, b""), None, "empty")
    expect_error(write(tmp_path, HEADER + "\n", "h.csv"), None, "no data")
    expect_error(write(tmp_path, "1403636580838555648 1 2 3 1 0 0 0\n", "w.csv"), 1, "not comma-separated")


def test_crlf_bom_trailing_whitespace_parse(tmp_path):
    want = load(write(tmp_path, full()))
    text = "\ufeff" + "".join(f"{line}  \r\n" for line in [HEADER, *ROWS])
    traj = load(write(tmp_path, text, "crlf.csv"))
    np.testing.assert_array_equal(traj.positions_xyz_m, want.positions_xyz_m)
    np.testing.assert_array_equal(traj.timestamps_s, want.timestamps_s)
