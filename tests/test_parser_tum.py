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
