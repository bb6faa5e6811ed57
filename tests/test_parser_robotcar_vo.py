"""Oxford RobotCar visual odometry parser (parsers/robotcar_vo.py): chaining of relative poses."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ParseError
from odoviz_server.model.rotations import euler_zyx_to_matrix
from odoviz_server.parsers.robotcar_vo import COLUMNS, chain, relative_transforms
from odoviz_server.registry import Registry

HEADER = ",".join(COLUMNS)
T0 = 1418381798076682
STEP = 62_500


@pytest.fixture()
def vo(registry: Registry):
    return registry.parser("robotcar_vo")()


def _write(tmp_path: Path, rows: list[tuple]) -> Path:
    """A vo.csv whose row k goes from frame k (destination) to frame k + 1 (source)."""
    path = tmp_path / "run" / "vo" / "vo.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [HEADER]
    for k, r in enumerate(rows):
        lines.append(f"{T0 + (k + 1) * STEP},{T0 + k * STEP}," + ",".join(f"{v:.9f}" for v in r))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_declaration(registry: Registry) -> None:
    cls = registry.parser("robotcar_vo")
    assert cls.sniff(Path("vo.csv"), HEADER + "\n") == 1.0
    assert cls.sniff(Path("vo.csv"), "timestamp,ins_status\n") == 0.0
    assert set(cls.cameras) == {"stereo_centre", "stereo_left", "stereo_right"}
    assert cls.default_sampling.every_m == 12.0 and cls.default_offsets.rotation_deg == (180.0, 0.0, 0.0)


def test_square_loop_closes(vo, tmp_path: Path, registry: Registry) -> None:
    """10 m forward then a 90° right turn (yaw about z down), four times: back at the start."""
    side = (10.0, 0.0, 0.0, 0.0, 0.0, math.pi / 2)
    path = _write(tmp_path, [side] * 4)
    assert registry.detect(path) is type(vo)
    t = vo.load(path, {})
    assert len(t) == 5 and t.timestamps_us[0] == T0 and np.all(np.diff(t.timestamps_us) == STEP)
    np.testing.assert_allclose(t.positions_xyz_m, [[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [0, 0, 0]],
                               atol=1e-7)
    np.testing.assert_allclose(t.headings_deg[:4], [0, 90, 180, 270], atol=1e-6)
    np.testing.assert_allclose(np.abs(t.orientations_wxyz[4]), [1, 0, 0, 0], atol=1e-7)
    assert t.images["stereo_centre"][2] == f"stereo/centre/{T0 + 2 * STEP}.png"
    assert vo.image_path(t, 2, "stereo_centre") == tmp_path / "run" / "stereo" / "centre" / f"{T0 + 2 * STEP}.png"
    assert t.gps_lla is None and "first pose" in t.meta.frame


def test_rotation_order_is_rz_ry_rx(vo, tmp_path: Path) -> None:
    roll, pitch, yaw = 0.3, -0.2, 1.1
    t = vo.load(_write(tmp_path, [(1.0, 2.0, 3.0, roll, pitch, yaw), (1.0, 0.0, 0.0, 0.0, 0.0, 0.0)]), {})
    rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
    rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    r = rz @ ry @ rx
    np.testing.assert_allclose(t.positions_xyz_m[1], [1, 2, 3], atol=1e-9)
    np.testing.assert_allclose(t.positions_xyz_m[2], np.array([1, 2, 3]) + r @ [1, 0, 0], atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(*[st.floats(-3, 3)] * 6), min_size=1, max_size=40))
def test_prefix_scan_equals_sequential_product(rows: list[tuple]) -> None:
    transforms = relative_transforms(np.array(rows, np.float64))
    expected, p = [], np.eye(4)
    for m in transforms:
        p = p @ m
        expected.append(p)
    np.testing.assert_allclose(chain(transforms), expected, atol=1e-9)
    np.testing.assert_allclose(transforms[:, :3, :3], euler_zyx_to_matrix(*np.array(rows)[:, 3:].T), atol=1e-12)


def test_destination_must_precede_source(vo, tmp_path: Path) -> None:
    path = tmp_path / "vo.csv"
    path.write_text(f"{HEADER}\n{T0},{T0 + STEP},1,0,0,0,0,0\n")
    with pytest.raises(ParseError) as e:
        vo.load(path, {})
    assert e.value.line == 2 and e.value.field == "destination_timestamp"


@pytest.mark.parametrize("body, line, word", [
    ("", None, "no data"),
    (f"{T0 + STEP},{T0},1,0,0,0,0\n", 2, "expected 8 fields"),
    (f"{T0 + STEP},{T0},1,0,0,0,0,x\n", 2, "not a number"),
    (f"{T0 + STEP},{T0},1,0,nan,0,0,0\n", 2, "finite"),
    (f"{T0 + STEP},{T0},1,0,0,0,0,0\n{T0 + STEP},{T0},1,0,0,0,0,0\n", 3, "increase"),
    (f"{T0 + STEP}.0,{T0},1,0,0,0,0,0\n", 2, "integer"),
])
def test_malformed_vo_names_line(vo, tmp_path: Path, body: str, line: int | None, word: str) -> None:
    path = tmp_path / "vo.csv"
    path.write_text(HEADER + "\n" + body)
    with pytest.raises(ParseError) as e:
        vo.load(path, {})
    assert e.value.file == str(path) and e.value.line == line and word in e.value.reason


def test_wrong_header(vo, tmp_path: Path) -> None:
    path = tmp_path / "vo.csv"
    path.write_text("source,destination,x,y,z,roll,pitch,yaw\n1,0,0,0,0,0,0,0\n")
    with pytest.raises(ParseError, match="header") as e:
        vo.load(path, {})
    assert e.value.line == 1
