"""``odoviz sample|match|locations --format tum|kitti|csv|json`` on real files: the files written,
their names, and what our parsers and evo read back from them."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from evo.tools import file_interface as evo_io  # a test dependency: evo reads what we write

from odoviz_server.cli.main import main
from odoviz_server.curation.exports import read_export
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.registry import build_registry

KITTI = "kitti_odometry/KITTI_00_gt.txt"
DAY = "oxford_robotcar/2014-12-02-15-30-08/gps/ins.csv"
NIGHT = "oxford_robotcar/2014-12-10-18-10-50/gps/ins.csv"


@pytest.fixture(autouse=True)
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "state"))


def load(path: Path, parser: str, tmp_path: Path) -> object:
    return TrajectoryStore(build_registry(use_entry_points=False), tmp_path / "readback").open(path, parser).trajectory


def test_sample_tum_matches_the_json_export(shared_data: Path, tmp_path: Path, capsys) -> None:
    as_json, as_tum = tmp_path / "s.json", tmp_path / "s.tum"
    assert main(["sample", str(shared_data / KITTI), "--every-m", "10", "--out", str(as_json)]) == 0
    assert main(["sample", str(shared_data / KITTI), "--every-m", "10", "--format", "tum", "--out", str(as_tum)]) == 0
    assert f"-> {as_tum}" in capsys.readouterr().out
    record = read_export(as_json)
    evo = evo_io.read_tum_trajectory_file(str(as_tum))
    np.testing.assert_allclose(evo.positions_xyz, [p["position_m"] for p in record["poses"]], atol=1e-6)
    np.testing.assert_allclose(evo.timestamps, [p["timestamp_s"] for p in record["poses"]], atol=1e-6)
    back = load(as_tum, "tum", tmp_path)
    assert len(back) == record["count"] == 358  # type: ignore[arg-type]


def test_sample_kitti_writes_poses_and_times(shared_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "poses.txt"
    assert main(["sample", str(shared_data / DAY), "--format", "kitti", "--out", str(out)]) == 0
    times = tmp_path / "poses_times.txt"
    assert f"-> {out}, {times}" in capsys.readouterr().out
    poses = evo_io.read_kitti_poses_file(str(out))
    back = load(out, "kitti", tmp_path)  # finds poses_times.txt beside poses.txt
    np.testing.assert_allclose(back.positions_xyz_m, poses.positions_xyz, atol=1e-9)  # type: ignore[attr-defined]
    np.testing.assert_allclose(back.timestamps_s, np.loadtxt(times), atol=1e-6)  # type: ignore[attr-defined]
    assert back.timestamps_s[0] > 1.4e9  # type: ignore[attr-defined]  # the INS's UNIX seconds, not 0.1 s steps


def test_match_tum_writes_a_pair_of_files_per_target(shared_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.tum"
    assert main(["match", str(shared_data / DAY), str(shared_data / NIGHT), "--format", "tum",
                 "--out", str(out)]) == 0
    captured = capsys.readouterr()
    matched = int(captured.out.split(": ")[1].split(" of ")[0])
    reference, target = tmp_path / "m_t0_reference.tum", tmp_path / "m_t0_target.tum"
    assert f"wrote correspondences to {reference}, {target}" in captured.err
    assert len(evo_io.read_tum_trajectory_file(str(reference)).timestamps) == matched
    assert len(evo_io.read_tum_trajectory_file(str(target)).timestamps) == matched


def test_match_and_locations_csv(shared_data: Path, tmp_path: Path) -> None:
    pairs, classes = tmp_path / "m.csv", tmp_path / "l.csv"
    assert main(["match", str(shared_data / DAY), str(shared_data / NIGHT), "--format", "csv", "--out", str(pairs)]) == 0
    rows = list(csv.DictReader(pairs.open()))
    assert rows and rows[0]["target"] == "0" and {"query_x_m", "match_x_m", "delta_m"} <= set(rows[0])
    assert main(["locations", str(shared_data / DAY), str(shared_data / NIGHT), "--format", "csv",
                 "--out", str(classes)]) == 0
    items = list(csv.DictReader(classes.open()))
    assert items and list(items[0]) == ["class", "location", "traversal", "pose", "image"]


def test_formats_that_do_not_apply_exit_2(shared_data: Path, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["locations", str(shared_data / DAY), str(shared_data / NIGHT), "--format", "tum",
              "--out", str(tmp_path / "x")])
    assert stop.value.code == 2 and "invalid choice: 'tum'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stop:
        main(["sample", str(shared_data / KITTI), "--format", "xml", "--out", str(tmp_path / "x")])
    assert stop.value.code == 2
    assert not list(tmp_path.glob("x*"))
