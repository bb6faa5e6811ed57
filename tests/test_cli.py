"""The command line: each command, one-line errors with exit code 2, tracebacks only with --debug."""

from __future__ import annotations

import orjson
import pytest

from odoviz_server.cli.main import main

TUM = "# t x y z qx qy qz qw\n0.0 0 0 0 0 0 0 1\n1.0 3 4 0 0 0 0 1\n2.0 6 8 0 0 0 0 1\n"


@pytest.fixture(autouse=True)
def state_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("ODOVIZ_STATE_DIR", str(tmp_path / "state"))


@pytest.fixture()
def tum_file(tmp_path):
    path = tmp_path / "run.tum"
    path.write_text(TUM)
    return path


def test_parsers_lists_builtins(capsys):
    assert main(["parsers"]) == 0
    assert "tum" in capsys.readouterr().out
    assert main(["parsers", "--json"]) == 0
    names = [p["name"] for p in orjson.loads(capsys.readouterr().out)]
    assert "tum" in names


def test_info_prints_the_summary(tum_file, capsys):
    assert main(["info", str(tum_file)]) == 0
    out = capsys.readouterr().out
    assert "poses" in out and "path_length_ground_m" in out and "10.000" in out
    assert "path_length_3d_m" in out and "ground_plane" in out and "x-y (up +z)" in out
    assert main(["info", str(tum_file), "--json"]) == 0
    summary = orjson.loads(capsys.readouterr().out)
    assert summary["poses"] == 3 and summary["parser"] == "tum"


def test_parse_writes_columnar_json(tum_file, tmp_path, capsys):
    out = tmp_path / "poses.json"
    assert main(["parse", str(tum_file), "--parser", "tum", "--out", str(out), "--fields", "timestamp_s"]) == 0
    payload = orjson.loads(out.read_bytes())
    assert payload["summary"]["poses"] == 3
    assert list(payload["poses"]["fields"]) == ["timestamp_s"]
    assert not list(tmp_path.glob(".poses.json.*")), "no temp file left behind"


def test_errors_are_one_line_with_exit_code_2(tmp_path, tum_file, capsys):
    bad = tmp_path / "bad.tum"
    bad.write_text("0.0 0 0 0 0 0 0 1\n1.0 1 2 x 0 0 0 1\n")
    assert main(["info", str(bad), "--parser", "tum"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.tum:2" in err and "Traceback" not in err
    assert main(["info", str(tmp_path / "missing.txt")]) == 2
    assert main(["info", str(tum_file), "--parser", "nope"]) == 2
    assert "unknown parser 'nope'" in capsys.readouterr().err
    assert main(["info", str(tum_file), "--conf", "{not json"]) == 2
    assert main(["info", str(tum_file), "--conf", '{"bogus": 1}']) == 2
    assert "unknown conf key" in capsys.readouterr().err


def test_debug_shows_the_traceback(tmp_path):
    bad = tmp_path / "bad.tum"
    bad.write_text("garbage\n")
    from odoviz_server.errors import OdovizError

    with pytest.raises(OdovizError):
        main(["--debug", "info", str(bad), "--parser", "tum"])


def test_serve_refuses_a_missing_data_dir(tmp_path, capsys):
    assert main(["serve", "--data", str(tmp_path / "nope")]) == 2
    assert "not a directory" in capsys.readouterr().err
