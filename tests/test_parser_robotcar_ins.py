"""Oxford RobotCar INS parser (parsers/robotcar_ins.py and the shared parsers/_robotcar.py)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.model.geo import haversine_m, lla_to_enu, lla_to_utm
from odoviz_server.model.parser_base import Offsets
from odoviz_server.model.rotations import euler_zyx_to_wxyz
from odoviz_server.model.summary import summarize
from odoviz_server.parsers import _robotcar
from odoviz_server.parsers.robotcar_ins import COLUMNS
from odoviz_server.registry import Registry

RUN_1210 = "oxford_robotcar/2014-12-10-18-10-50"
RUN_1202 = "oxford_robotcar/2014-12-02-15-30-08"
HEADER = ",".join(COLUMNS)
ROW = ("1418235094380671,INS_SOLUTION_GOOD,51.760643,-1.261250,116.870901,5735847.027321,619997.429080,"
       "-116.870901,30U,0.004084,0.001800,-0.009924,0.053509,0.000531,4.681977")


def _rows(n: int = 4, step_us: int = 20_000) -> list[str]:
    """``n`` valid INS lines, ``step_us`` apart, moving north."""
    out = []
    for k in range(n):
        f = ROW.split(",")
        f[0] = str(1418235094380671 + k * step_us)
        f[2] = f"{51.760643 + k * 1e-5:.6f}"
        out.append(",".join(f))
    return out


def _write(tmp_path: Path, text: str | bytes, name: str = "ins.csv") -> Path:
    path = tmp_path / "run" / "gps" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(text.encode() if isinstance(text, str) else text)
    return path


def _real_run(tmp_path: Path, shared_data: Path, run: str = RUN_1210) -> Path:
    """A run folder in tmp_path whose gps/ins.csv is the real file (linked, not copied)."""
    ins = tmp_path / "run" / "gps" / "ins.csv"
    ins.parent.mkdir(parents=True)
    ins.symlink_to(shared_data / run / "gps" / "ins.csv")
    return ins


def _real_rows(shared_data: Path) -> tuple[np.ndarray, np.ndarray]:
    """(R,) int64 timestamps and (R, 15) floats (NaN for text) of the real 2014-12-10 ins.csv, read naively."""
    lines = (shared_data / RUN_1210 / "gps" / "ins.csv").read_text().splitlines()[1:]
    rows = [line.split(",") for line in lines]
    times = np.array([int(r[0]) for r in rows], np.int64)
    values = np.array([[float(v) if i not in (1, 8) else math.nan for i, v in enumerate(r)] for r in rows])
    return times, values


@pytest.fixture()
def ins(registry: Registry):
    return registry.parser("robotcar_ins")()


# -- declaration ---------------------------------------------------------------------------------
def test_declares_dataset_defaults(registry: Registry) -> None:
    cls = registry.parser("robotcar_ins")
    assert cls.dataset == "Oxford RobotCar"
    assert {"oxford_robotcar", "robotcar"} <= set(cls.path_keywords)
    assert {"stereo_centre", "stereo_left", "stereo_right", "mono_left", "mono_right", "mono_rear"} == set(cls.cameras)
    assert (cls.default_sampling.every_m, cls.default_sampling.every_deg) == (12.0, 15.0)
    assert cls.default_offsets == Offsets()  # ENU is already z-up (docs/decisions.md)
    assert cls.description and cls.info().default_conf["camera"] == "stereo_centre"


def test_sniffs_header_and_detects_real_file(registry: Registry, shared_data: Path) -> None:
    cls = registry.parser("robotcar_ins")
    path = shared_data / RUN_1210 / "gps" / "ins.csv"
    assert cls.sniff(path, HEADER + "\n" + ROW) == 1.0
    assert cls.sniff(path, HEADER[:60]) == 0.9  # head cut inside the header
    assert cls.sniff(path, "timestamp,num_satellites,latitude\n1,2,3") == 0.0
    assert cls.sniff(path, "1 2 3 4 5 6 7 8\n") == 0.0
    assert registry.detect(path) is cls


# -- real files ----------------------------------------------------------------------------------
def test_real_1210_ins_has_19144_records(ins, shared_data: Path) -> None:
    t = ins.load(shared_data / RUN_1210 / "gps" / "ins.csv", {})
    times, values = _real_rows(shared_data)
    assert len(t) == 19_144
    # The shared run folder has no stereo.timestamps nor images: poses are the records.
    assert t.meta.pose_source == "INS records" and t.images == {}
    assert t.timestamps_us.dtype == np.int64 and np.array_equal(t.timestamps_us, times)
    assert t.timestamps_us[0] == 1418235094380671
    assert np.array_equal(t.timestamps_s, times / 1e6)
    # The origin is the first record's UTM point, given back as latitude/longitude with more digits
    # than the file prints (within its 6-decimal rounding of the printed values).
    np.testing.assert_allclose(t.meta.origin_lla, (51.760643, -1.26125, 116.870901), rtol=0, atol=6e-7)
    np.testing.assert_allclose(t.positions_xyz_m[0], 0.0, atol=1e-9)
    # Positions are the UTM columns about the first record: x easting, y northing, z = -down.
    np.testing.assert_allclose(t.positions_xyz_m, np.column_stack([values[:, 6] - values[0, 6], values[:, 5] - values[0, 5],
                                                                   values[0, 7] - values[:, 7]]), rtol=0, atol=1e-6)
    np.testing.assert_allclose(t.gps_lla, values[:, 2:5])
    np.testing.assert_allclose(t.headings_deg, np.degrees(values[:, 14]) % 360)
    np.testing.assert_allclose(t.orientations_wxyz, euler_zyx_to_wxyz(*values[:, 12:15].T), atol=1e-12)
    assert "NED" in t.meta.frame and "UTM" in t.meta.frame and "EPSG:32630" in t.meta.frame
    assert t.valid.all()


def test_real_1202_ins_has_5000_records(ins, shared_data: Path) -> None:
    t = ins.load(shared_data / RUN_1202 / "gps" / "ins.csv", {})
    assert len(t) == 5_000
    assert t.timestamps_us[0] == 1417534257594149


def test_explicit_origin_puts_two_traversals_in_one_frame(ins, shared_data: Path) -> None:
    first = ins.load(shared_data / RUN_1210 / "gps" / "ins.csv", {})
    origin = list(first.meta.origin_lla)
    second = ins.load(shared_data / RUN_1202 / "gps" / "ins.csv", {"origin_lla": origin})
    assert second.meta.origin_lla == tuple(origin)
    # The first run's origin projected back to UTM is its first record's northing/easting (to the µm) ...
    e0, n0, _ = lla_to_utm(np.array([origin[0]]), np.array([origin[1]]), 32630)
    lines = (shared_data / RUN_1210 / "gps" / "ins.csv").read_text().splitlines()
    first = lines[1].split(",")
    assert abs(e0[0] - float(first[6])) < 1e-6 and abs(n0[0] - float(first[5])) < 1e-6
    # ... so the second run's positions are its UTM columns minus the first run's first record.
    rows = [line.split(",") for line in (shared_data / RUN_1202 / "gps" / "ins.csv").read_text().splitlines()[1:]]
    utm = np.array([[float(r[6]) - float(first[6]), float(r[5]) - float(first[5]), float(first[7]) - float(r[7])]
                    for r in rows])
    np.testing.assert_allclose(second.positions_xyz_m, utm, rtol=0, atol=1e-6)
    # Both runs start in the same car park, a few metres apart.
    assert 1.0 < np.linalg.norm(second.positions_xyz_m[0, :2]) < 30.0


def test_real_stereo_timestamps_file_parses(shared_data: Path) -> None:
    times = _robotcar.read_timestamps_file(shared_data / "oxford_robotcar" / "sample_2014-12-12" / "stereo.timestamps")
    assert len(times) == 271 and times.dtype == np.int64
    assert times[0] == 1418381798076682 and np.all(np.diff(times) > 0)


# -- poses at image timestamps -------------------------------------------------------------------
def test_interpolates_at_image_timestamps_by_hand(ins, tmp_path: Path, shared_data: Path) -> None:
    path = _real_run(tmp_path, shared_data)
    times, values = _real_rows(shared_data)
    moving = int(np.argmax(np.abs(np.diff(values[:, 2])) + np.abs(np.diff(values[:, 3]))))
    wrap = 1502  # yaw goes 0.000529 -> 6.282909 rad here: the heading crosses north
    assert moving > wrap  # the queries below must be in time order
    queries = [
        (times[0] - 1_000, 0, 0.0),  # before the INS span
        (times[10], 10, 0.0),  # exactly on a record
        (times[wrap] + (times[wrap + 1] - times[wrap]) // 2, wrap, 0.5),
        (times[moving] + (times[moving + 1] - times[moving]) // 4, moving, 0.25),
        (times[-1] + 5_000, len(times) - 1, 0.0),  # after the span
    ]
    fracs = [(q - times[k]) / (times[k + 1] - times[k]) if k + 1 < len(times) else 0.0 for q, k, _ in queries]
    (tmp_path / "run" / "stereo.timestamps").write_text("".join(f"{q} 7\n" for q, _, _ in queries))
    t = ins.load(path, {})
    assert t.meta.pose_source == "image timestamps" and len(t) == 5
    assert list(t.valid) == [False, True, True, True, False]
    assert any("2 image timestamps outside the INS span" in n for n in t.meta.notes)
    assert np.array_equal(t.timestamps_us, [q for q, _, _ in queries])
    for i, ((_, k, _), f) in enumerate(zip(queries, fracs, strict=True)):
        if not t.valid[i]:
            np.testing.assert_allclose(t.gps_lla[i], values[k, 2:5])  # nearest record, not extrapolated
            continue
        want = values[k, 2:5] + max(f, 0.0) * (values[k + 1, 2:5] - values[k, 2:5])
        np.testing.assert_allclose(t.gps_lla[i], want, rtol=0, atol=1e-12)
    assert abs(fracs[3] - 0.25) < 1e-3
    # Heading halfway across north: near 0/360, not near 180.
    h0, h1 = np.degrees(values[wrap, 14]), np.degrees(values[wrap + 1, 14]) - 360
    assert abs(((t.headings_deg[2] + 180) % 360 - 180) - (h0 + fracs[2] * (h1 - h0))) < 1e-9
    # Slerp halfway: the normalised sum of the two (sign-aligned) quaternions.
    q0, q1 = euler_zyx_to_wxyz(*values[[wrap, wrap + 1], 12:15].T)
    q1 = q1 if np.dot(q0, q1) >= 0 else -q1
    mid = (q0 + q1) / np.linalg.norm(q0 + q1)
    assert min(np.abs(t.orientations_wxyz[2] - mid).max(), np.abs(t.orientations_wxyz[2] + mid).max()) < 1e-6
    # Positions: the UTM columns interpolated the same way, about the first record.
    for i, ((_, k, _), f) in enumerate(zip(queries, fracs, strict=True)):
        if t.valid[i]:
            ne = values[k, [6, 5]] + f * (values[k + 1, [6, 5]] - values[k, [6, 5]]) - values[0, [6, 5]]
            np.testing.assert_allclose(t.positions_xyz_m[i, :2], ne, rtol=0, atol=1e-6)
    assert t.images["stereo_centre"][1] == f"stereo/centre/{queries[1][0]}.png"
    assert set(t.images) == {"stereo_centre", "stereo_left", "stereo_right"}


def test_oracle_nearest_ins_rows_of_real_image_table(ins, tmp_path: Path, shared_data: Path) -> None:
    """The real table pairs each image timestamp with its nearest INS row (|Δt| <= 5 ms): the
    interpolated position must be within a few centimetres of that row's latitude/longitude."""
    lines = (shared_data / RUN_1210 / f"{Path(RUN_1210).name}.csv").read_text().splitlines()
    rows = [line.split(",") for line in lines[1:]]
    image_us = [int(r[0]) for r in rows]
    near = np.array([[float(r[4]), float(r[5])] for r in rows])
    path = _real_run(tmp_path, shared_data)
    (tmp_path / "run" / "stereo.timestamps").write_text("".join(f"{u} 1\n" for u in image_us))
    t = ins.load(path, {})
    assert len(t) == 500
    d = haversine_m(t.gps_lla[:, 0], t.gps_lla[:, 1], near[:, 0], near[:, 1])
    assert d[t.valid].max() < 0.5
    # The first image precedes the first INS record by 4.3 ms: flagged, not extrapolated.
    assert not t.valid[0] and t.valid[1:].all()


def _sdk_style_utm(times: np.ndarray, values: np.ndarray, queries: list[int]) -> np.ndarray:
    """An independent, loop-by-loop version of the RobotCar SDK's INS interpolation (with its integer
    division fixed): for each query the two INS rows around it (bisect), then northing, easting and
    down linearly at the fraction of the time between them. Returns (Q, 3) easting, northing, up."""
    import bisect

    out = []
    stamps = times.tolist()
    for q in queries:
        hi = min(max(bisect.bisect_right(stamps, q), 1), len(stamps) - 1)
        lo = hi - 1
        f = (q - int(times[lo])) / (int(times[hi]) - int(times[lo]))
        north, east, down = (values[lo, c] + f * (values[hi, c] - values[lo, c]) for c in (5, 6, 7))
        out.append([east, north, -down])
    return np.array(out)


def test_steps_match_sdk_style_utm_interpolation_on_real_file(ins, tmp_path: Path, shared_data: Path) -> None:
    """Per-step displacements at the real run's image timestamps and at every midpoint between INS
    records agree with the SDK-style interpolation of the UTM columns to 1 mm (latitude/longitude,
    rounded to 6 decimals, were off by up to ~0.1 m)."""
    times, values = _real_rows(shared_data)
    table = (shared_data / RUN_1210 / f"{Path(RUN_1210).name}.csv").read_text().splitlines()[1:]
    image_us = [int(r.split(",")[0]) for r in table]
    middles = ((times[:-1] + times[1:]) // 2).tolist()
    for queries in (image_us[1:], middles):  # image_us[0] precedes the first record
        path = _real_run(tmp_path / str(len(queries)), shared_data)
        (path.parent.parent / "stereo.timestamps").write_text("".join(f"{u} 1\n" for u in queries))
        t = ins.load(path, {})
        assert t.valid.all() and len(t) == len(queries)
        oracle = _sdk_style_utm(times, values, queries)
        ours, theirs = np.diff(t.positions_xyz_m, axis=0), np.diff(oracle, axis=0)
        assert np.abs(ours - theirs).max() <= 1e-3
    # The same steps measured on latitude/longitude in ENU are off by centimetres: what this fixes.
    enu_steps = np.diff(lla_to_enu(t.gps_lla, t.meta.origin_lla)[:, :2], axis=0)
    assert np.abs(np.linalg.norm(enu_steps, axis=1) - np.linalg.norm(theirs[:, :2], axis=1)).max() > 0.02


def test_real_1210_path_lengths_from_utm(ins, shared_data: Path) -> None:
    t = ins.load(shared_data / RUN_1210 / "gps" / "ins.csv", {})
    _, values = _real_rows(shared_data)
    summary = summarize(t, type(ins))
    en = values[:, [6, 5]]
    ground = float(np.linalg.norm(np.diff(en, axis=0), axis=1).sum())
    assert summary["path_length_ground_m"] == pytest.approx(ground, abs=1e-6)
    assert 9_240 < summary["path_length_ground_m"] < 9_260  # about 9,251 m; lat/lon gave ~9,300 m
    assert summary["path_length_3d_m"] > summary["path_length_ground_m"]  # altitude changes add to it
    assert summary["ground_plane"] == "x-y (up +z)"


def test_utm_columns_that_disagree_fall_back_to_latitude_longitude(ins, tmp_path: Path) -> None:
    rows = [",".join(f if i not in (5, 6) else "0" for i, f in enumerate(r.split(","))) for r in _rows(4)]
    t = ins.load(_write(tmp_path, "\n".join([HEADER, *rows]) + "\n"), {})
    np.testing.assert_allclose(t.positions_xyz_m, lla_to_enu(t.gps_lla, t.meta.origin_lla))
    assert any("positions from latitude/longitude" in n for n in t.meta.notes) and "ENU" in t.meta.frame


def test_image_timestamps_from_image_folder(ins, tmp_path: Path) -> None:
    path = _write(tmp_path, "\n".join([HEADER, *_rows(6)]) + "\n")
    centre = tmp_path / "run" / "stereo" / "centre"
    centre.mkdir(parents=True)
    t0 = 1418235094380671
    for name in (f"{t0 + 30_000}.png", f"{t0 + 10_000}.jpg", "notes.txt", "thumb.png"):
        (centre / name).write_bytes(b"")
    t = ins.load(path, {})
    assert t.meta.pose_source == "image timestamps"
    assert list(t.timestamps_us) == [t0 + 10_000, t0 + 30_000]
    assert any("stereo/centre/" in n for n in t.meta.notes)
    # .jpg where only the .jpg exists, .png where the .png does.
    assert ins.image_path(t, 0, "stereo_centre") == centre / f"{t0 + 10_000}.jpg"
    assert ins.image_path(t, 1, "stereo_centre") == centre / f"{t0 + 30_000}.png"
    assert ins.image_path(t, 0, "stereo_left") == tmp_path / "run" / "stereo" / "left" / f"{t0 + 10_000}.png"
    assert ins.image_path(t, 0, "mono_left") is None


def test_mono_camera_uses_its_own_timestamps(ins, tmp_path: Path) -> None:
    path = _write(tmp_path, "\n".join([HEADER, *_rows(6)]) + "\n")
    t0 = 1418235094380671
    (tmp_path / "run" / "stereo.timestamps").write_text(f"{t0 + 1} 1\n")
    (tmp_path / "run" / "mono_left.timestamps").write_text(f"{t0 + 5_000} 1\n{t0 + 50_000} 1\n")
    t = ins.load(path, {"camera": "mono_left"})
    assert list(t.timestamps_us) == [t0 + 5_000, t0 + 50_000]
    assert list(t.images) == ["mono_left"] and t.images["mono_left"][0] == f"mono_left/{t0 + 5_000}.png"
    assert ins.image_path(t, 1, "mono_left") == tmp_path / "run" / "mono_left" / f"{t0 + 50_000}.png"


def test_poses_at_records_or_images_on_request(ins, tmp_path: Path) -> None:
    path = _write(tmp_path, "\n".join([HEADER, *_rows(6)]) + "\n")
    with pytest.raises(NotFoundError, match="stereo.timestamps"):
        ins.load(path, {"poses_at": "images"})
    (tmp_path / "run" / "stereo.timestamps").write_text("1418235094390671 1\n")
    assert len(ins.load(path, {"poses_at": "records"})) == 6
    assert ins.load(path, {"poses_at": "records"}).meta.pose_source == "INS records"
    assert len(ins.load(path, {"poses_at": "images"})) == 1


def test_bad_timestamps_file_names_it(ins, tmp_path: Path) -> None:
    path = _write(tmp_path, "\n".join([HEADER, *_rows(6)]) + "\n")
    ts = tmp_path / "run" / "stereo.timestamps"
    ts.write_text("1418235094390671 1\n1418235094390600 1\n")
    with pytest.raises(ParseError) as e:
        ins.load(path, {})
    assert e.value.file == str(ts) and e.value.line == 2 and "increase" in e.value.reason
    ts.write_text("1418235094390671 1\n1418235094400671\n")
    with pytest.raises(ParseError) as e:
        ins.load(path, {})
    assert e.value.line == 2 and "expected 2 fields" in e.value.reason


# -- conf ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("conf, match", [
    ({"cam": "stereo_centre"}, "unknown conf key"),
    ({"camera": "stereo_middle"}, "camera must be one of"),
    ({"camera": 3}, "must be str"),
    ({"poses_at": "everywhere"}, "poses_at must be one of"),
    ({"origin_lla": [51.7, -1.2]}, "origin_lla"),
    ({"origin_lla": [95.0, -1.2, 0.0]}, "origin_lla"),
    ({"origin_lla": [51.7, "x", 0.0]}, "origin_lla"),
    ({"origin_lla": [51.7, math.nan, 0.0]}, "origin_lla"),
    ({"origin_lla": "51.7,-1.2,0"}, "origin_lla"),
])
def test_conf_is_validated(registry: Registry, conf: dict, match: str) -> None:
    with pytest.raises(ConfError, match=match):
        registry.parser("robotcar_ins").resolve_conf(conf)


def test_conf_accepts_valid_values(registry: Registry) -> None:
    conf = registry.parser("robotcar_ins").resolve_conf({"camera": "mono_rear", "poses_at": "records",
                                                         "origin_lla": (51, -1.5, 100)})
    assert conf == {"camera": "mono_rear", "poses_at": "records", "origin_lla": [51.0, -1.5, 100.0]}


# -- malformed input -------------------------------------------------------------------------------
def _bad(kind: str) -> tuple[bytes, int | None, str]:
    """A malformed ins.csv of ``kind``: (bytes, the line the error must name, a word of the reason)."""
    rows = _rows(4)
    cases: dict[str, tuple[list[str] | bytes, int | None, str]] = {
        "empty": (b"", None, "empty"),
        "blank": (b"  \n\n", None, "empty"),
        "header only": ([HEADER], None, "no data"),
        "wrong header": ([HEADER.replace("yaw", "heading"), *rows], 1, "header"),
        "gps header": (["timestamp,num_satellites,latitude,longitude", *rows], 1, "header"),
        "truncated line": ([HEADER, *rows[:3], rows[3][:40]], 5, "expected 15 fields, found"),
        "extra column": ([HEADER, rows[0], rows[1] + ",0.1", *rows[2:]], 3, "expected 15 fields, found 16"),
        "missing column": ([HEADER, rows[0], rows[1].rsplit(",", 1)[0], *rows[2:]], 3, "found 14"),
        "non-numeric": ([HEADER, rows[0], rows[1].replace("51.76", "north51.76"), *rows[2:]], 3, "not a number"),
        "empty field": ([HEADER, rows[0], rows[1].replace(",0.053509,", ",,"), *rows[2:]], 3, "not a number"),
        "float timestamp": ([HEADER, rows[0], "1418235094400671.5" + rows[1][16:], *rows[2:]], 3, "integer"),
        "nan row": ([HEADER, rows[0], rows[1].replace("116.870901,", "nan,", 1), *rows[2:]], 3, "finite"),
        "inf yaw": ([HEADER, *rows[:3], rows[3].rsplit(",", 1)[0] + ",inf"], 5, "finite"),
        "non-monotonic": ([HEADER, rows[0], rows[2], rows[1], rows[3]], 4, "increase"),
        "repeated time": ([HEADER, rows[0], rows[0], *rows[1:]], 3, "increase"),
        "binary": ((HEADER + "\n").encode() + b"\x00\x01\xff\xfe garbage\n", 2, "binary"),
        "latin-1": ((HEADER + "\n" + rows[0] + "\n").encode() + b"caf\xe9\n", 3, "UTF-8"),
    }
    text, line, word = cases[kind]
    data = text if isinstance(text, bytes) else ("\n".join(text) + "\n").encode()
    return data, line, word


BAD_KINDS = ["empty", "blank", "header only", "wrong header", "gps header", "truncated line", "extra column",
             "missing column", "non-numeric", "empty field", "float timestamp", "nan row", "inf yaw",
             "non-monotonic", "repeated time", "binary", "latin-1"]


@pytest.mark.parametrize("kind", BAD_KINDS)
def test_malformed_input_names_file_line_and_reason(ins, tmp_path: Path, kind: str) -> None:
    data, line, word = _bad(kind)
    path = _write(tmp_path, data)
    with pytest.raises(ParseError) as e:
        ins.load(path, {})
    assert e.value.file == str(path)
    assert e.value.line == line, e.value.message
    assert word.lower() in e.value.reason.lower(), e.value.message


def test_error_lines_count_blank_lines(ins, tmp_path: Path) -> None:
    rows = _rows(4)
    path = _write(tmp_path, "\n".join([HEADER, rows[0], "", rows[1], rows[1], rows[3]]) + "\n")
    with pytest.raises(ParseError) as e:
        ins.load(path, {})
    assert e.value.line == 5 and e.value.field == "timestamp"


@pytest.mark.parametrize("variant", ["crlf", "bom", "trailing whitespace", "no final newline", "blank lines"])
def test_harmless_variants_parse_like_the_clean_file(ins, tmp_path: Path, variant: str) -> None:
    lines = [HEADER, *_rows(5)]
    clean = ins.load(_write(tmp_path, "\n".join(lines) + "\n", "clean.csv"), {})
    text = {
        "crlf": "\r\n".join(lines) + "\r\n",
        "bom": "\ufeff" + "\n".join(lines) + "\n",
        "trailing whitespace": " \n".join(lines) + "  \n",
        "no final newline": "\n".join(lines),
        "blank lines": "\n".join(lines[:3]) + "\n\n" + "\n".join(lines[3:]) + "\n\n",
    }[variant]
    t = ins.load(_write(tmp_path, text), {})
    assert np.array_equal(t.timestamps_us, clean.timestamps_us)
    np.testing.assert_array_equal(t.positions_xyz_m, clean.positions_xyz_m)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.integers(0, 1000), junk=st.binary(max_size=12))
def test_any_corruption_gives_parse_error_or_parses(ins, tmp_path: Path, cut: int, junk: bytes) -> None:
    """Splicing junk bytes anywhere into a valid file never lets another exception escape."""
    data = ("\n".join([HEADER, *_rows(5)]) + "\n").encode()
    cut = cut % (len(data) + 1)
    path = _write(tmp_path, data[:cut] + junk + data[cut:])
    try:
        t = ins.load(path, {})
    except ParseError as e:
        assert e.file == str(path)
    else:
        assert len(t) >= 1 and t.timestamps_us.dtype == np.int64


def test_headings_are_np_mod_of_the_yaw_to_the_bit(ins, tmp_path: Path) -> None:
    # wrap_360 replaces np.mod(np.degrees(yaw), 360): the same float64 values, -0.0 included.
    yaws = ["0.000000", "-0.000000", "-3.141593", "6.283185", "-6.283185", "4.681977", "-0.000001", "3.141593"]
    lines = []
    for row, yaw in zip(_rows(len(yaws)), yaws, strict=True):
        f = row.split(",")
        f[14] = yaw
        lines.append(",".join(f))
    t = ins.load(_write(tmp_path, HEADER + "\n" + "\n".join(lines) + "\n"), {"poses_at": "records"})
    want = np.mod(np.degrees(np.array([float(y) for y in yaws])), 360.0)
    assert np.array_equal(t.headings_deg, want) and np.array_equal(np.signbit(t.headings_deg), np.signbit(want))


@pytest.mark.parametrize("width", [1, 9, 16, 18])
def test_fixed_width_stamps_read_every_digit(width: int) -> None:
    rng = np.random.default_rng(width)
    low, high = 10 ** (width - 1), 10**width - 1
    stamps = np.sort(rng.integers(low, high, 500, dtype=np.int64, endpoint=True)) if width > 1 else np.arange(1, 10)
    text = "".join(f"{s} {1 + i % 123}\n" for i, s in enumerate(stamps.tolist())).encode()
    got = _robotcar._fixed_width_stamps(text)
    assert got is not None and got.dtype == np.int64 and np.array_equal(got, stamps)
    # One stamp of another width, or a stray character: not this reader's file (None).
    assert _robotcar._fixed_width_stamps(text + f"{10**width} 1\n".encode()) is None
    assert _robotcar._fixed_width_stamps(text.replace(b" 1\n", b" 1\r\n", 1)) is None
