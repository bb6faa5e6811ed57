"""UQ St Lucia parser on small logs written in the documented format (no real sample exists):
interpolation at camera-0 times checked by hand, out-of-span flags, camera-log choice, bad input."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.geo import lla_to_enu
from odoviz_server.parsers.st_lucia import StLuciaParser

PARSER = StLuciaParser()
T = 1250665500  # 2009-08-19, seconds
CAM_HEADER = "cam0_s cam0_us cam0_gain cam0_shutter cam0_x cam1_s cam1_us cam1_gain cam1_shutter cam1_x path0 path1"


def load(path: Path, **conf) -> object:
    return PARSER.load(path, StLuciaParser.resolve_conf(conf))


def record(s: int, us: int, lat: float, lon: float, alt: float = 20.0, yaw: float = 0.0) -> str:
    """A GPS/INS line: s, µs, lat, lon, alt, four other fields, roll, pitch, yaw (radians), one more."""
    return f"{s} {us} {lat:.9f} {lon:.9f} {alt} 1 2 3 4 0.0 0.0 {yaw:.9f} 7"


def cam_line(s: int, us: int, i: int) -> str:
    return f"{s} {us} 1 2 3 {s} {us + 40} 1 2 3 images/cam0_{i:06d}.png C:\\run\\images\\cam1_{i:06d}.png"


def write_run(tmp_path: Path, records: list[str], cameras: list[str] | None,
              ins_name: str = "090819_0845_Ins0.log") -> Path:
    run = tmp_path / "st_lucia" / "190809_0845"
    run.mkdir(parents=True, exist_ok=True)
    (run / ins_name).write_text("\n".join(records) + "\n")
    if cameras is not None:
        (run / "090819_0845_MultiCamera0.log").write_text("\n".join([CAM_HEADER, *cameras]) + "\n")
    return run / ins_name


RECORDS = [record(T, 0, -27.5, 153.0, 20.0, math.radians(350)),
           record(T + 1, 0, -27.5001, 153.0002, 22.0, math.radians(10)),
           record(T + 2, 0, -27.5002, 153.0004, 24.0, math.radians(30))]


def expect_error(path: Path, line: int | None, file: Path | None = None, **conf) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path, **conf)
    assert info.value.file == str(file or path) and info.value.line == line
    assert line is None or f"{file or path}:{line}:" in str(info.value)
    return info.value


def test_poses_are_interpolated_at_camera_0_times(tmp_path):
    cams = [cam_line(T, 250000, 0), cam_line(T + 1, 500000, 1), cam_line(T + 3, 0, 2), cam_line(T - 1, 0, 3)][:3]
    traj = load(write_run(tmp_path, RECORDS, cams))
    assert traj.meta.pose_source.startswith("camera-0 image timestamps")
    assert traj.timestamps_us.tolist() == [T * 10**6 + 250000, (T + 1) * 10**6 + 500000, (T + 3) * 10**6]
    # By hand: a quarter of the way from record 0 to 1, then half way from record 1 to 2.
    assert traj.gps_lla[0].tolist() == pytest.approx([-27.500025, 153.00005, 20.5], abs=1e-9)
    assert traj.gps_lla[1].tolist() == pytest.approx([-27.50015, 153.0003, 23.0], abs=1e-9)
    # Heading wraps: a quarter of the way from 350° to 10° is 355°, half way from 10° to 30° is 20°.
    assert traj.headings_deg[:2].tolist() == pytest.approx([355.0, 20.0])
    # ENU positions about the first record.
    enu = lla_to_enu(np.array([[-27.500025, 153.00005, 20.5]]), (-27.5, 153.0, 20.0))[0]
    assert traj.positions_xyz_m[0] == pytest.approx(enu, abs=1e-3)
    assert traj.meta.origin_lla == (-27.5, 153.0, 20.0)
    # The third image is after the last record: nearest record, flagged invalid.
    assert traj.valid.tolist() == [True, True, False]
    assert traj.gps_lla[2].tolist() == pytest.approx([-27.5002, 153.0004, 24.0])
    assert any("outside" in n for n in traj.meta.notes)


def test_orientation_is_slerped(tmp_path):
    traj = load(write_run(tmp_path, RECORDS, [cam_line(T, 500000, 0)]))
    # Half way between yaw 350° and 10° about z: yaw 0, the identity.
    assert np.allclose(np.abs(traj.orientations_wxyz[0]), [1, 0, 0, 0], atol=1e-9)


def test_images_of_both_cameras(tmp_path):
    path = write_run(tmp_path, RECORDS, [cam_line(T, 0, 0), cam_line(T + 1, 0, 1)])
    traj = load(path)
    assert traj.images["cam_0"].tolist() == ["cam0_000000.png", "cam0_000001.png"]
    assert traj.images["cam_1"].tolist() == ["cam1_000000.png", "cam1_000001.png"]  # Windows path in the log
    assert PARSER.image_path(traj, 1, "cam_0") == path.parent / "images" / "cam0_000001.png"
    assert PARSER.image_path(traj, 1, "cam_7") is None


def test_without_camera_log_poses_are_the_records(tmp_path):
    traj = load(write_run(tmp_path, RECORDS, None))
    assert len(traj) == 3 and traj.meta.pose_source == "GPS/INS records"
    assert traj.headings_deg.tolist() == pytest.approx([350.0, 10.0, 30.0])
    assert traj.valid.all() and traj.images == {}
    path = write_run(tmp_path / "b", RECORDS, [cam_line(T, 0, 0)])
    assert load(path, camera_log="none").meta.pose_source == "GPS/INS records"
    assert len(load(path, camera_log="090819_0845_MultiCamera0.log")) == 1


def test_conf_is_validated(tmp_path):
    path = write_run(tmp_path, RECORDS, None)
    with pytest.raises(ConfError, match="unknown conf key"):
        StLuciaParser.resolve_conf({"camera": "auto"})
    with pytest.raises(ConfError, match="camera_log"):
        load(path, camera_log="../other/x.log")
    with pytest.raises(ConfError, match="not a file"):
        load(path, camera_log="missing.log")
    with pytest.raises(ConfError, match="origin_lla"):
        load(path, origin_lla=[100, 0])
    assert load(path, origin_lla=[-27.5, 153.0, 20.0]).positions_xyz_m[0] == pytest.approx([0, 0, 0], abs=1e-6)


def test_detect_and_sniffer(tmp_path, registry):
    path = write_run(tmp_path, RECORDS, [cam_line(T, 0, 0)])
    assert registry.detect(path).name == "st_lucia"
    assert StLuciaParser.sniff(path.parent / "090819_0845_MultiCamera0.log", CAM_HEADER + "\n") == 0.0
    kitti = "1 0 0 0 0 1 0 0 0 0 1 0\n" * 2
    assert StLuciaParser.sniff(Path("x.log"), kitti) == 0.0
    with pytest.raises(ParseError, match="camera log"):
        load(path.parent / "090819_0845_MultiCamera0.log")


@pytest.mark.parametrize("lines,line", [
    (["seconds microseconds lat lon", "header two", *RECORDS], 2),  # one header line at most
    ([RECORDS[0], " ".join(RECORDS[1].split()[:11])], 2),  # truncated line
    ([*RECORDS[:2], RECORDS[2] + " extra"], 3),  # wrong column count
    ([RECORDS[0], RECORDS[1].replace("-27.5001", "south")], 2),  # non-numeric
    ([RECORDS[0], RECORDS[1].replace("-27.5001", "nan")], 2),  # NaN
    ([RECORDS[0], record(T + 1, 1000000, -27.5, 153.0)], 2),  # µs out of range
    ([RECORDS[0], record(T + 1, 5, -127.5, 153.0)], 2),  # latitude out of range
    ([RECORDS[1], RECORDS[0], RECORDS[2]], 2),  # non-monotonic
])
def test_bad_ins_log_names_file_and_line(tmp_path, lines, line):
    expect_error(write_run(tmp_path, lines, None), line)


@pytest.mark.parametrize("cams,line", [
    ([cam_line(T, 0, 0), cam_line(T, 0, 1)], 3),  # non-monotonic (repeated) camera-0 time
    ([cam_line(T, 0, 0), "1 2 3"], 3),  # truncated
    ([cam_line(T, 0, 0), cam_line(T, 1, 1).replace(f"{T} 1 ", f"{T} x ", 1)], 3),  # non-numeric
])
def test_bad_camera_log_names_its_file_and_line(tmp_path, cams, line):
    path = write_run(tmp_path, RECORDS, cams)
    expect_error(path, line, file=path.parent / "090819_0845_MultiCamera0.log")


def test_empty_and_binary(tmp_path):
    path = write_run(tmp_path, [], None)
    path.write_bytes(b"")
    expect_error(path, None)
    path.write_bytes(RECORDS[0].encode() + b"\n\x00\x00\x00\n")
    expect_error(path, 2)


def test_crlf_bom_trailing_whitespace_parse(tmp_path):
    path = write_run(tmp_path, RECORDS, None)
    path.write_bytes(b"\xef\xbb\xbf" + b"".join(f"{r} \t\r\n".encode() for r in RECORDS))
    assert load(path).gps_lla[:, 0].tolist() == [-27.5, -27.5001, -27.5002]
