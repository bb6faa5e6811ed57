"""Oxford RobotCar per-image pose table (parsers/robotcar_image_table.py), on the real 2014-12-10 table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.parsers.robotcar_image_table import COLUMNS
from odoviz_server.registry import Registry

RUN = "oxford_robotcar/2014-12-10-18-10-50"
TABLE = f"{RUN}/2014-12-10-18-10-50.csv"


def _rows(path: Path) -> list[list[str]]:
    return [line.split(",") for line in path.read_text().splitlines()[1:]]


@pytest.fixture()
def store(registry: Registry, shared_data: Path, tmp_path: Path) -> TrajectoryStore:
    return TrajectoryStore(registry, tmp_path / "cache", data_root=shared_data)


def test_the_real_table_is_recognised_as_the_image_table(registry: Registry, shared_data: Path) -> None:
    assert registry.detect(shared_data / TABLE).name == "robotcar_image_table"
    # ... and the run's ins.csv is still the INS parser's (the headers differ in their first three columns).
    assert registry.detect(shared_data / RUN / "gps" / "ins.csv").name == "robotcar_ins"


def test_one_pose_per_image_with_its_ins_record(store: TrajectoryStore, shared_data: Path) -> None:
    loaded = store.open(shared_data / TABLE)
    t = loaded.trajectory
    rows = _rows(shared_data / TABLE)
    assert len(t) == len(rows) == 500 and t.valid.all()
    image_us = np.array([int(r[0]) for r in rows])
    assert np.array_equal(t.timestamps_us, image_us)  # the pose is at its image's time
    # Positions: the record's UTM columns about the first one (x east, y north, z up).
    north, east, down = (np.array([float(r[i]) for r in rows]) for i in (7, 8, 9))
    expected = np.column_stack([east - east[0], north - north[0], -(down - down[0])])
    assert np.allclose(t.positions_xyz_m, expected, atol=1e-6)
    yaw = np.array([float(r[16]) for r in rows])
    assert np.allclose(t.headings_deg, np.degrees(yaw) % 360.0)
    assert np.allclose(t.gps_lla[:, 0], [float(r[4]) for r in rows])
    assert t.orientations_wxyz is not None and np.allclose(np.linalg.norm(t.orientations_wxyz, axis=1), 1.0)
    assert loaded.summary["parser"] == "robotcar_image_table"


def test_images_are_the_runs_stereo_centre_frames(store: TrajectoryStore, shared_data: Path) -> None:
    loaded = store.open(shared_data / TABLE)
    first = _rows(shared_data / TABLE)[0][0]
    path = loaded.parser_instance().image_path(loaded.trajectory, 0, "stereo_centre")
    assert path == shared_data / RUN / "stereo" / "centre" / f"{first}.png"
    left = store.open(shared_data / TABLE, conf={"camera": "stereo_left"})
    assert left.parser_instance().image_path(left.trajectory, 0, "stereo_left") == \
        shared_data / RUN / "stereo" / "left" / f"{first}.png"
    with pytest.raises(ConfError):
        store.open(shared_data / TABLE, conf={"camera": "periscope"})


def test_records_agree_with_the_runs_ins_file(store: TrajectoryStore, shared_data: Path) -> None:
    """gpstimestamp names an INS record of the same run: its latitude/longitude are the same."""
    ins = {int(r[0]): (float(r[2]), float(r[3])) for r in _rows(shared_data / RUN / "gps" / "ins.csv")}
    rows = _rows(shared_data / TABLE)
    matched = [(float(r[4]), float(r[5])) == ins[int(r[1])] for r in rows if int(r[1]) in ins]
    assert len(matched) > 400 and all(matched)


def test_a_malformed_row_names_its_line(registry: Registry, tmp_path: Path, shared_data: Path) -> None:
    lines = (shared_data / TABLE).read_text().splitlines()[:4]
    fields = lines[2].split(",")
    fields[5] = "west"
    lines[2] = ",".join(fields)
    bad = tmp_path / "run" / "run.csv"
    bad.parent.mkdir()
    bad.write_text("\n".join(lines) + "\n")
    assert lines[0] == ",".join(COLUMNS)
    store = TrajectoryStore(registry, tmp_path / "cache", data_root=tmp_path)
    with pytest.raises(ParseError) as info:
        store.open(bad)
    assert info.value.line == 3 and "longitude" in str(info.value)
