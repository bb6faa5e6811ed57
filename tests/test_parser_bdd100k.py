"""BDD100K info-JSON parser: the real clip, ENU positions, frame naming, image layout, conf, bad JSON."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.geo import haversine_m
from odoviz_server.parsers.bdd100k import Bdd100kParser

PARSER = Bdd100kParser()
T0 = 1503833985000


def load(path: Path, **conf) -> object:
    return PARSER.load(path, Bdd100kParser.resolve_conf(conf))


def location(i: int, **extra) -> dict:
    return {"timestamp": T0 + 1000 * i, "latitude": 40.0 + 1e-4 * i, "longitude": -73.0, "course": 0.0,
            "speed": 11.1, "accuracy": 5.0, **extra}


def write(tmp_path: Path, doc: object | str, name: str = "info/train/clip.json") -> Path:
    path = tmp_path / "bdd100k" / name
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=4))
    return path


def at(i: int, key: str | None = None) -> int:
    """Line of ``locations[i]`` (or its ``key``) in ``json.dumps({"locations": [...]}, indent=4)`` of
    :func:`location` objects: ``{`` on line 1, the key on 2, then 8 lines per location."""
    keys = [None, "timestamp", "latitude", "longitude", "course", "speed", "accuracy"]
    return 3 + 8 * i + keys.index(key)


def expect_error(path: Path, line: int | None, field: str | None = None, **conf) -> ParseError:
    with pytest.raises(ParseError) as info:
        load(path, **conf)
    err = info.value
    assert err.file == str(path) and err.line == line and err.field == field
    assert str(path) in str(err) and (line is None or f":{line}:" in str(err))
    return err


@pytest.fixture()
def real(shared_data):
    return shared_data / "bdd100k" / "info" / "0000f77c-6257be58.json"


def test_real_clip(real):
    traj = load(real)
    assert len(traj) == 42
    raw = json.loads(real.read_text())["locations"]
    assert traj.timestamps_us[0] == raw[0]["timestamp"] * 1000
    assert traj.timestamps_s[-1] - traj.timestamps_s[0] == pytest.approx(41.0)
    assert traj.gps_lla[0, :2].tolist() == [raw[0]["latitude"], raw[0]["longitude"]]
    assert traj.headings_deg[0] == pytest.approx(raw[0]["course"])
    assert traj.positions_xyz_m[0].tolist() == pytest.approx([0, 0, 0], abs=1e-6)  # origin = first location
    assert traj.meta.origin_lla == (raw[0]["latitude"], raw[0]["longitude"], 0.0)
    # ENU metres agree with the great-circle distance between two fixes.
    step = np.linalg.norm(traj.positions_xyz_m[1, :2] - traj.positions_xyz_m[0, :2])
    assert step == pytest.approx(float(haversine_m(*traj.gps_lla[0, :2], *traj.gps_lla[1, :2])), rel=5e-3)
    assert traj.images["front"][:3].tolist() == ["00000.jpg", "00001.jpg", "00002.jpg"]


def test_image_paths_follow_the_info_layout(real, tmp_path):
    traj = load(real)
    root = real.parent.parent  # bdd100k/, the sample has no split folder
    assert PARSER.image_path(traj, 3, "front") == root / "images" / "0000f77c-6257be58" / "00003.jpg"
    split = load(write(tmp_path, {"locations": [location(0), location(1), location(2)]}))
    assert PARSER.image_path(split, 2, "front") == tmp_path / "bdd100k" / "images" / "train" / "clip" / "00002.jpg"
    nested = load(write(tmp_path, {"locations": [location(0)]}, "info/100k/val/v.json"))
    assert PARSER.image_path(nested, 0, "front") == tmp_path / "bdd100k" / "images" / "100k" / "val" / "v" / "00000.jpg"
    assert PARSER.image_path(split, 0, "rear") is None


def test_fps_sets_the_frame_index(tmp_path):
    path = write(tmp_path, {"locations": [location(0), location(1), location(2, timestamp=T0 + 2500)]})
    assert load(path).images["front"].tolist() == ["00000.jpg", "00001.jpg", "00002.jpg"]
    assert load(path, fps=2.0).images["front"].tolist() == ["00000.jpg", "00002.jpg", "00005.jpg"]
    assert load(path, fps=30).images["front"][-1] == "00075.jpg"


def test_origin_conf_shares_a_frame(tmp_path):
    path = write(tmp_path, {"locations": [location(0), location(1)]})
    shifted = load(path, origin_lla=[39.999, -73.0])
    assert shifted.meta.origin_lla == (39.999, -73.0, 0.0)
    assert shifted.positions_xyz_m[0, 1] == pytest.approx(111.0, rel=0.01)  # 0.001° of latitude north
    assert abs(shifted.positions_xyz_m[0, 0]) < 1e-6


def test_negative_course_takes_the_next_valid_one(tmp_path):
    path = write(tmp_path, {"locations": [location(0, course=-1.0), location(1, course=90.0),
                                          location(2, course=-1), location(3, course=370.0)]})
    traj = load(path)
    assert traj.headings_deg.tolist() == [90.0, 90.0, 10.0, 10.0]
    assert any("without a course" in n for n in traj.meta.notes)


def test_detect_picks_bdd100k(real, registry, shared_data):
    assert registry.detect(real).name == "bdd100k"
    other_json = shared_data / "oxford_robotcar" / "odoviz_robotcar_embeddings" / "data.json"
    assert dict(registry.scores(other_json))["bdd100k"] == 0.0
    assert Bdd100kParser.sniff(Path("a.json"), "[1, 2]") == 0.0


def test_conf_is_validated(tmp_path):
    path = write(tmp_path, {"locations": [location(0)]})
    with pytest.raises(ConfError, match="unknown conf key"):
        Bdd100kParser.resolve_conf({"split": "train"})
    with pytest.raises(ConfError, match="fps"):
        load(path, fps=0.0)
    for bad in ([1.0], [91.0, 0.0], "40,-73", [40.0, float("nan")]):
        with pytest.raises(ConfError, match="origin_lla"):
            load(path, origin_lla=bad)


# -- bad input: errors name the file, the JSON path and the line ---------------------------------------


def test_malformed_json_gives_json_line(tmp_path):
    expect_error(write(tmp_path, '{\n  "locations": [\n    {"timestamp": 1,\n  ]\n}\n'), 4)
    expect_error(write(tmp_path, '{"locations": [{"timestamp": 1, "latitude": 2'), 1)  # truncated


def test_wrong_structure(tmp_path):
    expect_error(write(tmp_path, [location(0)]), 1, "$")
    expect_error(write(tmp_path, {"rideID": "x"}), None, "locations")
    expect_error(write(tmp_path, {"locations": {"timestamp": 1}}), 2, "locations")
    expect_error(write(tmp_path, {"locations": []}), 2, "locations")
    expect_error(write(tmp_path, {"locations": [location(0), 5]}), 11, "locations[1]")


def test_missing_or_wrong_typed_key_names_json_path_and_line(tmp_path):
    bad = location(1)
    del bad["latitude"]
    # A missing key: the line where that location opens.
    expect_error(write(tmp_path, {"locations": [location(0), bad]}), at(1), "locations[1].latitude")
    expect_error(write(tmp_path, {"locations": [location(0), location(1, longitude="-73")]}), at(1, "longitude"),
                 "locations[1].longitude")
    expect_error(write(tmp_path, {"locations": [location(0, speed=True)]}), at(0, "speed"), "locations[0].speed")
    expect_error(write(tmp_path, {"locations": [location(0, latitude=95.0)]}), at(0, "latitude"), "locations[0]")


def test_nan_and_non_monotonic(tmp_path):
    text = json.dumps({"locations": [location(0), location(1, latitude=float("nan"))]}, indent=4)
    assert "NaN" in text
    expect_error(write(tmp_path, text), at(1, "latitude"), "locations[1].latitude")
    expect_error(write(tmp_path, {"locations": [location(0), location(2), location(1)]}), at(2, "timestamp"),
                 "locations[2].timestamp")
    expect_error(write(tmp_path, {"locations": [location(0), location(0)]}), at(1, "timestamp"),
                 "locations[1].timestamp")


def test_empty_and_binary(tmp_path):
    path = write(tmp_path, "")
    expect_error(path, None)
    path.write_bytes(b'{"locations": [\x00\x01]}')
    expect_error(path, 1)


def test_crlf_bom_trailing_whitespace_parse(tmp_path):
    text = json.dumps({"locations": [location(0), location(1)]}, indent=2).replace("\n", "  \r\n") + " \r\n\t"
    path = write(tmp_path, "")
    path.write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert len(load(path)) == 2
