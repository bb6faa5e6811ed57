"""The curation commands ``odoviz sample``, ``match`` and ``locations`` on real files, and their errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from odoviz_server.cli.main import main
from odoviz_server.curation.exports import classes_from_record, read_export
from odoviz_server.curation.locations import BatchSampler
from odoviz_server.curation.matching import MatchParams

RUN_1210 = "oxford_robotcar/2014-12-10-18-10-50"
RUN_1202 = "oxford_robotcar/2014-12-02-15-30-08"
TUM_A = "0.0 0 0 0 0 0 0 1\n1.0 5 0 0 0 0 0 1\n2.0 10 0 0 0 0 0 1\n"
TUM_FAR = "0.0 1000 0 0 0 0 0 1\n1.0 1005 0 0 0 0 0 1\n"


@pytest.fixture(autouse=True)
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "state"))


@pytest.fixture()
def kitti(shared_data: Path) -> Path:
    return shared_data / "kitti_odometry" / "KITTI_00_gt.txt"


@pytest.fixture()
def runs(shared_data: Path) -> tuple[Path, Path]:
    return shared_data / RUN_1202 / "gps" / "ins.csv", shared_data / RUN_1210 / "gps" / "ins.csv"


def _error_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("odoviz: error:") == 1
    line = err.strip().splitlines()[-1]
    assert line.startswith("odoviz: error:")
    return line


# -- sample ------------------------------------------------------------------------------------------
def test_sample_kitti_at_10_m(kitti: Path, shared_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "kitti.json"
    assert main(["sample", str(kitti), "--every-m", "10", "--every-deg", "inf", "--out", str(out),
                 "--base", str(shared_data)]) == 0
    assert "kept 358 of 4541 poses" in capsys.readouterr().out
    record = read_export(out)
    assert record["kind"] == "sampled_poses" and record["count"] == 358 == len(record["poses"])
    assert record["provenance"]["parameters"] == {"every_m": 10.0, "every_deg": None}
    assert record["provenance"]["traversals"][0]["source"] == "kitti_odometry/KITTI_00_gt.txt"
    assert record["poses"][1]["images"]["cam_2"] == f"kitti_odometry/sequences/00/image_2/{record['poses'][1]['index']:06d}.png"
    # The KITTI defaults are 10 m / inf: omitting the options gives the same poses.
    again = tmp_path / "again.json"
    assert main(["sample", str(kitti), "--out", str(again)]) == 0
    assert [p["index"] for p in read_export(again)["poses"]] == [p["index"] for p in record["poses"]]


def test_sample_robotcar_defaults(runs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "rc.json"
    assert main(["sample", str(runs[1]), "--out", str(out)]) == 0
    record = read_export(out)
    assert record["provenance"]["parameters"] == {"every_m": 12.0, "every_deg": 15.0}
    assert 100 < record["count"] < 19144
    coarser = tmp_path / "coarse.json"
    assert main(["sample", str(runs[1]), "--every-m", "50", "--every-deg", "inf", "--out", str(coarser)]) == 0
    assert read_export(coarser)["count"] < record["count"]


# -- match ------------------------------------------------------------------------------------------
def test_match_robotcar_runs(runs: tuple[Path, Path], shared_data: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.json"
    assert main(["match", str(runs[0]), str(runs[1]), "--out", str(out), "--base", str(shared_data)]) == 0
    stdout = capsys.readouterr().out
    record = read_export(out)
    n, matched = record["query_count"], record["matched_per_target"][0]
    assert f"{RUN_1210}/gps/ins.csv: {matched} of {n} queries matched" in stdout
    assert n > 100 and matched > 0.9 * n  # 12-10 drives the route of 12-02's first 5,000 frames
    assert len(record["classes_and_imagePaths"]) == matched
    prov = record["provenance"]
    assert prov["parameters"]["matching"] == MatchParams().to_dict()
    assert prov["parameters"]["sampling"] == {"every_m": 12.0, "every_deg": 15.0}
    assert [t["source"] for t in prov["traversals"]] == [f"{RUN_1202}/gps/ins.csv", f"{RUN_1210}/gps/ins.csv"]
    m = next(q for q in record["queries"] if q["matches"])["matches"][0]
    assert m["delta_m"] <= 30 and m["loss"] <= 10


def test_match_all_and_options(runs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "m.json"
    assert main(["match", str(runs[0]), str(runs[1]), "--all", "--radius-m", "5", "--tau-loss", "3",
                 "--out", str(out)]) == 0
    record = read_export(out)
    assert record["query_count"] == 5000 and record["provenance"]["parameters"]["sampling"] == {"all": True}
    assert record["provenance"]["parameters"]["matching"]["radius_m"] == 5.0
    assert all(m["delta_m"] <= 3 for q in record["queries"] for m in q["matches"])


def test_match_exports_image_paths(runs: tuple[Path, Path], shared_data: Path, tmp_path: Path, capsys) -> None:
    # A run whose poses are at the real image timestamps (stereo.timestamps), so queries have images.
    ins = tmp_path / "run" / "gps" / "ins.csv"
    ins.parent.mkdir(parents=True)
    ins.symlink_to(runs[1])
    rows = (shared_data / RUN_1210 / "2014-12-10-18-10-50.csv").read_text().splitlines()[1:]
    (tmp_path / "run" / "stereo.timestamps").write_text("".join(f"{r.split(',')[0]} 1\n" for r in rows))
    out = tmp_path / "m.json"
    assert main(["match", str(ins), str(runs[0]), "--every-m", "0.5", "--camera", "stereo_left",
                 "--out", str(out), "--base", str(tmp_path)]) == 0
    record = read_export(out)
    assert record["classes_and_imagePaths"], "the start of both runs is the same car park"
    key, paths = next(iter(record["classes_and_imagePaths"].items()))
    assert paths[0].startswith("run/stereo/left/") and paths[0].endswith(".png")
    assert paths[1] is None  # the 12-02 poses are INS records, without images
    assert record["provenance"]["traversals"][0]["camera"] == "stereo_left"


# -- locations -------------------------------------------------------------------------------------
def test_locations_robotcar_runs(runs: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    out = tmp_path / "l.json"
    assert main(["locations", str(runs[0]), str(runs[1]), "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    record = read_export(out)
    assert f"{record['n_locations']} locations in {record['n_classes']} classes" in stdout
    assert record["n_classes"] == -(-record["n_locations"] // 10) and record["n_locations"] > 500
    params = record["provenance"]["parameters"]
    assert (params["d_loc_m"], params["theta_loc_deg"], params["g_plus"], params["g_minus"]) == (1.0, 15.0, 10, 5)
    traversals = {i["traversal"] for c in record["classes"] for i in c["items"]}
    assert traversals == {0, 1}
    classes = classes_from_record(record)
    sampler = BatchSampler(classes, L=10, n_s=3, g_minus=5)
    assert all(len(b) == 30 for b in sampler)
    coarse = tmp_path / "coarse.json"
    assert main(["locations", str(runs[0]), str(runs[1]), "--d-loc", "5", "--theta-loc", "inf",
                 "--g-plus", "4", "--out", str(coarse)]) == 0
    assert read_export(coarse)["n_locations"] < record["n_locations"]


# -- errors ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("args, message", [
    (["sample", "{kitti}", "--every-m", "-1"], "every_m"),
    (["sample", "{kitti}", "--every-m", "nan"], "every_m"),
    (["sample", "{kitti}", "--every-m", "ten"], "--every-m must be a number"),
    (["sample", "{kitti}", "--every-deg", "-5"], "every_deg"),
    (["match", "{a}", "{b}", "--alpha", "-1"], "alpha"),
    (["match", "{a}", "{b}", "--radius-m", "nan"], "radius_m"),
    (["match", "{a}", "{b}", "--beta", "x"], "--beta must be a number"),
    (["locations", "{a}", "{b}", "--g-plus", "0"], "g_plus"),
    (["locations", "{a}", "{b}", "--g-plus", "1.5"], "--g-plus must be an integer"),
    (["locations", "{a}", "{b}", "--g-minus", "-1"], "g_minus"),
    (["locations", "{a}", "{b}", "--d-loc", "-1"], "d_loc_m"),
    (["match", "{kitti}", "{a}"], "GPS required but absent"),
    (["locations", "{tum}", "{tum_far}"], "never within 30 m"),
    (["match", "{tum}", "{tum_far}"], "never within 30 m"),
    (["match", "{a}", "{missing}"], "no such file"),
    (["sample", "{kitti}", "--base", "{missing}"], "not a directory"),
])
def test_errors_are_one_line_exit_2(args: list[str], message: str, kitti: Path, runs: tuple[Path, Path],
                                    tmp_path: Path, capsys) -> None:
    (tmp_path / "a.tum").write_text(TUM_A)
    (tmp_path / "far.tum").write_text(TUM_FAR)
    names = {"kitti": kitti, "a": runs[0], "b": runs[1], "tum": tmp_path / "a.tum", "tum_far": tmp_path / "far.tum",
             "missing": tmp_path / "missing.csv"}
    argv = [a.format(**names) for a in args] + ["--out", str(tmp_path / "out.json")]
    assert main(argv) == 2
    assert message in _error_line(capsys)
    assert not (tmp_path / "out.json").exists()


def test_out_is_required(kitti: Path) -> None:
    with pytest.raises(SystemExit) as e:
        main(["sample", str(kitti)])
    assert e.value.code == 2


def test_exports_are_reproducible(kitti: Path, tmp_path: Path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    for out in (a, b):
        assert main(["sample", str(kitti), "--every-m", "25", "--out", str(out)]) == 0
    ra, rb = read_export(a), read_export(b)
    for r in (ra, rb):
        r["provenance"].pop("created_utc")
    assert ra == rb
    assert np.all(np.diff([p["index"] for p in ra["poses"]]) > 0)
