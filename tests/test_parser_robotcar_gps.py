"""Oxford RobotCar raw GPS parser (parsers/robotcar_gps.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ParseError
from odoviz_server.model.geo import lla_to_enu
from odoviz_server.parsers.robotcar_gps import COLUMNS, course_over_ground_deg
from odoviz_server.registry import Registry

RUNS = {"oxford_robotcar/2014-12-10-18-10-50": 11_967, "oxford_robotcar/2014-12-02-15-30-08": 11_832}
HEADER = ",".join(COLUMNS)
ROW = ("1418235094400671,6,51.760637,-1.261249,69.457628,3.436562,2.240278,6.392005,5735846.391745,"
       "619997.508125,-69.457628,30U")


@pytest.fixture()
def gps(registry: Registry):
    return registry.parser("robotcar_gps")()


def _write(tmp_path: Path, lines: list[str]) -> Path:
    path = tmp_path / "run" / "gps" / "gps.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _rows(n: int) -> list[str]:
    """``n`` fixes 0.2 s apart moving east by about 1.4 m each."""
    out = []
    for k in range(n):
        f = ROW.split(",")
        f[0] = str(1418235094400671 + k * 200_000)
        f[3] = f"{-1.261249 + k * 2e-5:.6f}"
        out.append(",".join(f))
    return out


def test_declaration_and_detection(registry: Registry, shared_data: Path) -> None:
    cls = registry.parser("robotcar_gps")
    assert cls.dataset == "Oxford RobotCar" and "robotcar" in cls.path_keywords
    assert (cls.default_sampling.every_m, cls.default_sampling.every_deg) == (12.0, 15.0)
    path = shared_data / "oxford_robotcar/2014-12-10-18-10-50/gps/gps.csv"
    assert cls.sniff(path, HEADER + "\n" + ROW) == 1.0
    assert cls.sniff(path, ",".join(registry.parser("robotcar_ins").header)) == 0.0
    assert registry.detect(path) is cls


@pytest.mark.parametrize("run", sorted(RUNS))
def test_real_gps_files_parse(gps, shared_data: Path, run: str) -> None:
    path = shared_data / run / "gps" / "gps.csv"
    lines = path.read_text().splitlines()[1:]
    t = gps.load(path, {})
    assert len(t) == RUNS[run] == len(lines)
    assert t.meta.pose_source == "GPS records" and t.orientations_wxyz is None
    assert t.timestamps_us.dtype == np.int64
    assert t.timestamps_us[0] == int(lines[0].split(",")[0]) and t.timestamps_us[-1] == int(lines[-1].split(",")[0])
    np.testing.assert_allclose(t.gps_lla[-1], [float(v) for v in lines[-1].split(",")[2:5]])
    # Positions from the UTM columns (µm) about the first fix, not from the 6-decimal latitude/longitude.
    rows = np.array([[float(v) for v in line.split(",")[8:11]] for line in lines])
    utm = np.column_stack([rows[:, 1] - rows[0, 1], rows[:, 0] - rows[0, 0], rows[0, 2] - rows[:, 2]])
    np.testing.assert_allclose(t.positions_xyz_m, utm, rtol=0, atol=1e-6)
    assert "UTM" in t.meta.frame and not t.meta.notes[1:]
    # Within the rounding of latitude/longitude (and the 1.4° grid convergence over a few km) of ENU.
    assert np.abs(t.positions_xyz_m - lla_to_enu(t.gps_lla, t.meta.origin_lla)).max() < 200
    assert np.all((t.headings_deg >= 0) & (t.headings_deg < 360))


def test_course_over_ground() -> None:
    north = np.array([[51.0 + k * 1e-4, -1.0, 0.0] for k in range(4)])
    np.testing.assert_allclose(course_over_ground_deg(north), 0.0, atol=1e-9)
    east = np.array([[51.0, -1.0 + k * 1e-4, 0.0] for k in range(4)])
    np.testing.assert_allclose(course_over_ground_deg(east), 90.0, atol=1e-6)
    # A standing car's jitter (1 cm) keeps the last real course; leading jitter takes the first.
    track = np.array([[51.0, -1.0, 0], [51.0, -1.0 + 1e-7, 0], [51.0 - 1e-4, -1.0, 0], [51.0 - 1e-4 + 1e-7, -1.0, 0]])
    np.testing.assert_allclose(course_over_ground_deg(track), [180.0, 180.0, 180.0, 180.0], atol=0.1)
    assert np.all(course_over_ground_deg(np.zeros((3, 3))) == 0.0)


def test_interpolates_gps_at_image_timestamps(gps, tmp_path: Path) -> None:
    path = _write(tmp_path, [HEADER, *_rows(5)])
    t0 = 1418235094400671
    (tmp_path / "run" / "stereo.timestamps").write_text(f"{t0 + 50_000} 1\n{t0 + 300_000} 1\n{t0 + 900_000} 1\n")
    t = gps.load(path, {})
    assert t.meta.pose_source == "image timestamps" and list(t.valid) == [True, True, False]
    np.testing.assert_allclose(t.gps_lla[0, 1], -1.261249 + 0.25 * 2e-5, atol=1e-12)
    np.testing.assert_allclose(t.gps_lla[1, 1], -1.261249 + 1.5 * 2e-5, atol=1e-12)
    np.testing.assert_allclose(t.headings_deg[:2], 90.0, atol=0.5)
    assert t.images["stereo_right"][1] == f"stereo/right/{t0 + 300_000}.png"


@pytest.mark.parametrize("lines, line, word", [
    ([",".join(COLUMNS[:-1]), ROW], 1, "header"),
    ([HEADER, ROW, ROW.replace("30U", "30U,extra")], 3, "expected 12 fields"),
    ([HEADER, *_rows(2), _rows(3)[2].replace("51.760637", "NaN")], 4, "finite"),
    ([HEADER, *_rows(2), _rows(3)[2].replace("69.457628", "high")], 4, "not a number"),
    ([HEADER, *_rows(3)[::-1]], 3, "increase"),
])
def test_malformed_gps_names_line(gps, tmp_path: Path, lines: list[str], line: int, word: str) -> None:
    path = _write(tmp_path, lines)
    with pytest.raises(ParseError) as e:
        gps.load(path, {})
    assert e.value.file == str(path) and e.value.line == line and word in e.value.reason
