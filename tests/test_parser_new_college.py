"""New College / City Centre parser: the real coordinates file (CRLF, trailing spaces, NaN rows), cameras,
images, conf and bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.summary import summarize
from odoviz_server.parsers.new_college import NewCollegeParser

PARSER = NewCollegeParser()


def load(path: Path, **conf) -> object:
    return PARSER.load(path, NewCollegeParser.resolve_conf(conf))


def write(tmp_path: Path, content: str | bytes) -> Path:
    path = tmp_path / "new_college" / "ImageCollectionCoordinates.txt"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def expect_error(path: Path, line: int | None) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path)
    assert info.value.file == str(path) and info.value.line == line
    assert line is None or f"{path}:{line}:" in str(info.value)
    return info.value


@pytest.fixture()
def real(shared_data):
    return shared_data / "new_college" / "ImageCollectionCoordinates.txt"


def test_real_file_keeps_nan_rows_as_invalid(real):
    traj = load(real)
    assert len(traj) == 2146 and int(traj.valid.sum()) == 1984
    assert traj.valid[:1984].all() and not traj.valid[1984:].any()  # rows 1985-2146 are NaN NaN
    assert np.isnan(traj.positions_xyz_m[1984:, :2]).all()
    assert traj.positions_xyz_m[0].tolist() == [526.255972, -725.203722, 0.0]
    assert traj.images["pan_tilt"][2145] == "2146.jpg"
    assert traj.timestamps_s[:3].tolist() == [0.0, 1.0, 2.0]
    assert any("index" in note for note in traj.meta.notes)
    summary = summarize(traj, NewCollegeParser)
    assert summary["valid_poses"] == 1984 and summary["path_length_m"] > 1000


def test_cameras_alternate_right_then_left(real):
    traj = load(real)
    assert traj.images["right"][:4].tolist() == ["0001.jpg", "", "0003.jpg", ""]
    assert traj.images["left"][:4].tolist() == ["", "0002.jpg", "", "0004.jpg"]
    flipped = load(real, first_camera="left")
    assert flipped.images["left"][0] == "0001.jpg" and flipped.images["right"][0] == ""


def test_image_paths(real):
    traj = load(real)
    images = real.parent / "Images"
    assert PARSER.image_path(traj, 0, "right") == images / "0001.jpg"
    assert PARSER.image_path(traj, 0, "left") is None
    assert PARSER.image_path(traj, 1, "pan_tilt") == images / "0002.jpg"
    assert PARSER.image_path(traj, 2145, "pan_tilt") == images / "2146.jpg"  # no position, still an image
    assert PARSER.image_path(traj, 0, "cam_2") is None


def test_detect_picks_new_college(real, registry):
    assert registry.detect(real).name == "new_college"


def test_sniffer_tells_it_from_numeric_tables():
    assert NewCollegeParser.sniff(Path("a.txt"), "0001.jpg 1.5 2.5\n0002.jpg NaN NaN\n") > 0.5
    assert NewCollegeParser.sniff(Path("a.txt"), "1 1.5 2.5\n2 1.5 2.5\n") == 0.0  # name must not be a number
    assert NewCollegeParser.sniff(Path("a.txt"), "0 1 2 3 4 5 6 7\n") == 0.0
    assert NewCollegeParser.sniff(Path("a.txt"), "a.jpg 1 2 3\n") == 0.0


def test_conf_is_validated(real):
    with pytest.raises(ConfError, match="unknown conf key"):
        NewCollegeParser.resolve_conf({"camera": "left"})
    with pytest.raises(ConfError, match="first_camera"):
        load(real, first_camera="up")


@pytest.mark.parametrize("content,line", [
    ("image x y\n0001.jpg 1 2\n", 1),  # a header the format does not have
    ("0001.jpg 1 2\n0002.jpg 1\n", 2),  # truncated line
    ("0001.jpg 1 2\n0002.jpg 1 2\n0003.jpg 1 2 3\n", 3),  # wrong column count
    ("0001.jpg 1 2\n0002.jpg one 2\n", 2),  # non-numeric
    ("0001.jpg 1 2\n0002.jpg NaN 2\n", 2),  # half a fix is not "no fix"
    ("0001.jpg 1 2\n0002.jpg inf 2\n", 2),
])
def test_bad_lines_name_file_and_line(tmp_path, content, line):
    expect_error(write(tmp_path, content), line)


def test_empty_and_binary(tmp_path):
    expect_error(write(tmp_path, b""), None)
    expect_error(write(tmp_path, b"0001.jpg 1 2\n0002.jpg \x00\x13\x88 2\n"), 2)
    expect_error(write(tmp_path, b"0001.jpg 1 2\n\xff\xfe\xfd 1 2\n"), 2)


def test_crlf_bom_trailing_whitespace_parse(tmp_path):
    traj = load(write(tmp_path, b"\xef\xbb\xbf0001.jpg 1.5 2.5 \r\n0002.jpg\t3 4\t \r\n0003.jpg NaN NaN \r\n"))
    assert traj.images["pan_tilt"].tolist() == ["0001.jpg", "0002.jpg", "0003.jpg"]
    assert traj.positions_xyz_m[:2, :2].tolist() == [[1.5, 2.5], [3.0, 4.0]]
    assert traj.valid.tolist() == [True, True, False]
