"""NVM_V3 parser: the real VisualSFM model and Aachen excerpts (multi-model), pose maths, images, bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.rotations import wxyz_to_matrix
from odoviz_server.parsers.nvm import NvmParser

PARSER = NvmParser()
CAM = "img{i}.jpg 1000 1 0 0 0 {i} 0 0 0 0"
POINT = "1 2 3 10 20 30 1 0 0 5.0 6.0"


def load(path: Path, **conf) -> object:
    return PARSER.load(path, NvmParser.resolve_conf(conf))


def write(tmp_path: Path, content: str | bytes, name: str = "cmu_seasons/slice2.nvm") -> Path:
    path = tmp_path / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content.encode() if isinstance(content, str) else content)
    return path


def model_text(cameras: int = 2, points: int = 1) -> str:
    cams = "\n".join(CAM.format(i=i) for i in range(cameras))
    return f"{cameras}\n{cams}\n{points}\n" + "".join(f"{POINT}\n" for _ in range(points))


def expect_error(path: Path, line: int | None, **conf) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path, **conf)
    assert info.value.file == str(path) and info.value.line == line
    assert line is None or f"{path}:{line}:" in str(info.value)
    return info.value


@pytest.fixture()
def nvm_dir(shared_data):
    return shared_data / "cmu_seasons_nvm_substitute"


def test_real_visualsfm_model(nvm_dir):
    traj = load(nvm_dir / "model.nvm")
    assert len(traj) == 22 and len(traj.point_cloud) == 853
    assert traj.images["image"][0] == "PIC_0001.JPG"  # a TAB follows the name in the file
    assert traj.positions_xyz_m[0].tolist() == [-0.233923633958, -0.0530579636753, 0.150024231157]
    q = np.array([0.754515574599, 0.651990987023, -0.0479985634918, 0.0575372281446])
    assert np.allclose(traj.orientations_wxyz[0], [q[0], -q[1], -q[2], -q[3]] / np.linalg.norm(q))
    assert traj.point_cloud.rgb[0].tolist() == [41, 36, 39]
    assert traj.timestamps_s.tolist() == list(range(22))
    assert traj.headings_deg is None


def test_points_project_onto_their_measurements(nvm_dir):
    # Point 0 is seen by image 0 at (551.69, -316.05) and by image 1 at (341.89, -297.42), relative to the
    # principal point: orientation (camera to world) and centre must reproject it there, up to the small
    # radial distortion that this check ignores.
    traj = load(nvm_dir / "model.nvm")
    point = traj.point_cloud.xyz_m[0]
    for cam, focal, uv in [(0, 2685.98071289, (551.692016602, -316.045593262)),
                           (1, 2389.97192383, (341.887329102, -297.416625977))]:
        in_camera = wxyz_to_matrix(traj.orientations_wxyz[cam]).T @ (point - traj.positions_xyz_m[cam])
        assert in_camera[2] > 0
        assert focal * in_camera[:2] / in_camera[2] == pytest.approx(uv, rel=0.02)


def test_aachen_multi_model(nvm_dir):
    path = nvm_dir / "kapture_aachen_excerpt" / "aachen_two_parts.nvm"
    first, second, both = load(path), load(path, model=1), load(path, model=-1)
    assert (len(first), len(first.point_cloud)) == (2, 3)
    assert second.images["image"].tolist() == ["db/1135.jpg"] and len(second.point_cloud) == 2
    assert (len(both), len(both.point_cloud)) == (3, 5)
    assert any("not aligned" in n for n in both.meta.notes)
    with pytest.raises(ConfError, match="2 model"):
        load(path, model=2)
    single = load(nvm_dir / "kapture_aachen_excerpt" / "aachen_cvpr2018_db.nvm")
    assert (len(single), len(single.point_cloud)) == (3, 5)


def test_detect_picks_nvm(nvm_dir, registry):
    assert registry.detect(nvm_dir / "model.nvm").name == "nvm"
    for path in (nvm_dir / "kapture_aachen_excerpt").glob("*.nvm"):
        assert registry.detect(path).name == "nvm"


def test_conf(tmp_path):
    path = write(tmp_path, "NVM_V3\n" + model_text())
    assert load(path, load_points=False).point_cloud is None
    with pytest.raises(ConfError, match="unknown conf key"):
        NvmParser.resolve_conf({"models": 1})
    with pytest.raises(ConfError, match="model"):
        load(path, model=-2)


def test_image_root_cmu_layout_and_fallbacks(tmp_path):
    path = write(tmp_path, "NVM_V3\n" + model_text(), "cmu_seasons/sparse/gt/slice2.nvm")
    traj = load(path)
    assert PARSER.image_path(traj, 1, "image") == path.parent / "img1.jpg"  # no images folder yet
    (tmp_path / "cmu_seasons" / "images").mkdir()
    assert PARSER.image_path(traj, 1, "image") == tmp_path / "cmu_seasons" / "images" / "img1.jpg"
    (tmp_path / "cmu_seasons" / "images" / "slice2").mkdir()
    assert PARSER.image_path(traj, 1, "image") == tmp_path / "cmu_seasons" / "images" / "slice2" / "img1.jpg"
    assert PARSER.image_path(traj, 1, "other") is None


def test_ignores_everything_after_the_terminating_zero(tmp_path):
    path = write(tmp_path, "NVM_V3 \n\n" + model_text() + "\n0\n#PLY files\n1 0\nply stuff that is not supported\n")
    assert len(load(path)) == 2
    # Without a terminating 0 the file may simply end after the last model.
    assert len(load(write(tmp_path, "NVM_V3\n" + model_text(3, 2)))) == 3


@pytest.mark.parametrize("content,line", [
    ("NVM_V2\n" + model_text(), 1),  # wrong header
    ("NVM_V3_R9T\n" + model_text(), 1),
    ("NVM_V3\ntwo\n", 2),  # count is not an integer
    ("NVM_V3\n2\n" + CAM.format(i=0) + "\nimg1.jpg 1000 1 0 0 0 1 0 0 0\n1\n" + POINT, 4),  # truncated camera
    ("NVM_V3\n1\n" + CAM.format(i=0) + " 9\n0\n", 3),  # wrong column count
    ("NVM_V3\n1\nimg.jpg 1000 1 0 0 zero 0 0 0 0 0\n0\n", 3),  # non-numeric
    ("NVM_V3\n1\nimg.jpg 1000 nan 0 0 0 0 0 0 0 0\n0\n", 3),  # NaN
    ("NVM_V3\n1\nimg.jpg 1000 2 0 0 0 0 0 0 0 0\n0\n", 3),  # not a unit quaternion
    ("NVM_V3\n2\n" + CAM.format(i=0) + "\n", 4),  # file ends inside the cameras
    ("NVM_V3\n1\n" + CAM.format(i=0) + "\n2\n" + POINT + "\n", 6),  # two points promised, one given
    ("NVM_V3\n" + model_text(1, 0) + "1\nimg.jpg 1000 1 0 0 0\n", 6),  # a bad camera in the unloaded model
    ("NVM_V3\n1\n" + CAM.format(i=0) + "\n1\n1 2 3 10 20 30 2 0 0 5 6\n", 5),  # measurement count
    ("NVM_V3\n1\n" + CAM.format(i=0) + "\n1\n1 2 3 10 20 300 0\n", 5),  # colour out of range
    ("NVM_V3\n1\n" + CAM.format(i=0) + "\n1\n1 2 3 10 20 30 1 4 0 5 6\n", 5),  # unknown image index
    ("NVM_V3\n1\n" + CAM.format(i=0) + "\n1\n1 2 x 10 20 30 0\n", 5),  # non-numeric point
    ("NVM_V3\n0\n", None),  # no model at all
])
def test_bad_input_names_file_and_line(tmp_path, content, line):
    expect_error(write(tmp_path, content), line)


def test_empty_and_binary(tmp_path):
    expect_error(write(tmp_path, b""), None)
    expect_error(write(tmp_path, b"NVM_V3\n1\n\x00\x00\xff"), 3)


def test_crlf_bom_tabs_and_trailing_whitespace_parse(tmp_path):
    text = "NVM_V3 \r\n\r\n2 \r\n" + "\r\n".join(CAM.format(i=i).replace(" ", "\t", 1) + " " for i in range(2))
    traj = load(write(tmp_path, b"\xef\xbb\xbf" + (text + "\r\n1\r\n" + POINT + "  \r\n0\r\n").encode()))
    assert traj.images["image"].tolist() == ["img0.jpg", "img1.jpg"]
    assert traj.positions_xyz_m[:, 0].tolist() == [0.0, 1.0]
