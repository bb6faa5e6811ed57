"""The training kinds in ``odoviz jobs kinds`` and ``GET /api/jobs/kinds`` (which extra they need,
whether it is installed) and the typed error of a submission without it (CLI exit 2, HTTP 501).
Torch is hidden by a look-up patch, so these run whether or not it is installed."""

from __future__ import annotations

import importlib.util

import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.cli.main import main
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings


def hide_torch(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name.split(".")[0] == "torch" else real(name, *a))


@pytest.fixture
def where(tmp_path):
    data = tmp_path / "data"
    (data / "kitti" / "poses").mkdir(parents=True)
    (data / "kitti" / "poses" / "00.txt").write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n")
    return ["--data", str(data), "--state-dir", str(tmp_path / "state")]


def test_cli_kinds_say_which_need_the_train_extra(where, capsys, monkeypatch):
    hide_torch(monkeypatch)
    assert main(["jobs", "kinds", *where]) == 0
    out = capsys.readouterr().out
    block = out[out.index("train_descriptor"):]
    assert "needs the extra odoviz-server[train] (NOT installed: pip install 'odoviz-server[train]')" in block
    assert main(["jobs", "kinds", "--json", *where]) == 0
    import json

    kinds = {k["name"]: k for k in json.loads(capsys.readouterr().out)}
    assert kinds["train_descriptor"]["requires_extra"] == "train" and not kinds["train_descriptor"]["available"]
    assert kinds["embed"]["requires_extra"] == "train"
    assert kinds["sample"]["requires_extra"] is None and kinds["sample"]["available"]


def test_cli_submit_without_torch_exits_2_naming_the_extra(where, capsys, monkeypatch):
    hide_torch(monkeypatch)
    code = main(["jobs", "submit", "train_descriptor", "--input", "kitti/poses/00.txt",
                 "--input", "kitti/poses/00.txt", *where])
    assert code == 2
    assert "odoviz-server[train]" in capsys.readouterr().err


def test_api_lists_the_extra_and_answers_501_without_it(tmp_path, monkeypatch):
    settings = Settings(data_root=tmp_path, state_dir=tmp_path / "state")
    with TestClient(create_app(settings, build_registry(use_entry_points=False))) as client:
        kinds = {k["name"]: k for k in client.get("/api/jobs/kinds").json()}
        schema = kinds["train_descriptor"]["params_schema"]["properties"]
        assert {"loss", "alpha", "beta", "backbone", "embedding_dim", "resume_from", "device"} <= set(schema)
        assert schema["loss"]["enum"] == ["batch_all", "batch_hard", "custom"]
        hide_torch(monkeypatch)
        listed = {k["name"]: k for k in client.get("/api/jobs/kinds").json()}
        assert listed["embed"]["available"] is False
        answer = client.post("/api/jobs", json={"kind": "embed", "params": {}, "inputs": {}})
        assert answer.status_code == 501
        body = answer.json()
        assert body["error"] == "MissingExtraError" and body["extra"] == "train" and body["missing"] == "torch"
