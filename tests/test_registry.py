"""The plugin mechanism: built-ins, plugin folders, entry points, duplicates, detection, docs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from odoviz_server import registry as reg
from odoviz_server.errors import PluginError, UnknownParserError
from odoviz_server.jobs.kinds import JobKind

ROOT = Path(__file__).resolve().parents[1]

PLUGIN = '''
from odoviz_server.model.parser_base import Parser

class LabParser(Parser):
    name = "{name}"
    description = "a lab's own format"
    dataset = "lab"
    path_keywords = ("lab",)

    @classmethod
    def sniff(cls, path, head):
        return 1.0 if head.startswith("LAB") else 0.0

    def load(self, path, conf, progress=None):
        raise NotImplementedError

def register(registry):
    registry.add_parser(LabParser)
'''


def test_builtin_parsers_load_and_are_recorded(registry):
    assert "tum" in registry.parsers
    record = next(p for p in registry.plugins if p.name == "tum")
    assert record.source == "builtin" and record.provides == ("parser:tum",)


def test_a_plugin_folder_adds_a_parser_in_one_file(tmp_path):
    (tmp_path / "lab.py").write_text(PLUGIN.format(name="lab"))
    r = reg.build_registry([tmp_path], use_entry_points=False)
    assert r.parser("lab").dataset == "lab"
    assert r.plugins[-1].source.endswith("lab.py")
    data = tmp_path / "x.lab"
    data.write_text("LAB 1 2 3\n")
    assert r.detect(data).name == "lab"


def test_registries_are_independent(tmp_path):
    (tmp_path / "lab.py").write_text(PLUGIN.format(name="lab"))
    with_lab = reg.build_registry([tmp_path], use_entry_points=False)
    plain = reg.build_registry(use_entry_points=False)
    assert "lab" in with_lab.parsers and "lab" not in plain.parsers


def test_duplicate_parser_names_fail_at_start_up_naming_both(tmp_path):
    (tmp_path / "first.py").write_text(PLUGIN.format(name="lab"))
    (tmp_path / "second.py").write_text(PLUGIN.format(name="lab"))
    with pytest.raises(PluginError, match="'lab' registered twice: by 'first' and by 'second'"):
        reg.build_registry([tmp_path], use_entry_points=False)


def test_broken_plugins_are_reported(tmp_path):
    (tmp_path / "noreg.py").write_text("X = 1\n")
    with pytest.raises(PluginError, match="no register"):
        reg.build_registry([tmp_path], use_entry_points=False)
    (tmp_path / "noreg.py").write_text("raise RuntimeError('boom')\n")
    with pytest.raises(PluginError, match="boom"):
        reg.build_registry([tmp_path], use_entry_points=False)
    with pytest.raises(PluginError, match="does not exist"):
        reg.build_registry([tmp_path / "missing"], use_entry_points=False)


def test_entry_points_are_loaded(tmp_path, monkeypatch):
    (tmp_path / "lab_pkg_mod.py").write_text(PLUGIN.format(name="labep"))
    monkeypatch.syspath_prepend(str(tmp_path))

    class FakeEntryPoint:
        name, value = "labep", "lab_pkg_mod"

        def load(self):
            import importlib

            return importlib.import_module("lab_pkg_mod")

    monkeypatch.setattr(reg, "entry_points", lambda group: [FakeEntryPoint()] if group == reg.ENTRY_POINT_GROUP else [])
    r = reg.build_registry()
    assert "labep" in r.parsers and r.plugins[-1].source == "entry point"


def test_unknown_parser_and_unrecognised_file(registry, tmp_path):
    with pytest.raises(UnknownParserError, match="unknown parser 'nope'"):
        registry.parser("nope")
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"\x00\x01\x02 garbage")
    with pytest.raises(UnknownParserError, match="no parser recognises"):
        registry.detect(junk)


def test_every_hook_is_documented():
    hooks = {name for name in dir(reg.Registry) if name.startswith("add_")}
    assert hooks == set(reg.HOOKS)
    doc = (ROOT / "docs" / "plugins.md").read_text()
    for hook in hooks:
        assert re.search(rf"`{hook}\b", doc), f"{hook} is not documented in docs/plugins.md"


def test_every_builtin_parser_has_a_row_in_the_parser_docs(registry):
    doc = (ROOT / "docs" / "parsers.md").read_text()
    for name in registry.parsers:
        assert f"| `{name}` |" in doc, f"parser {name} has no row in docs/parsers.md"


# -- the hooks refuse a plugin author's mistakes, naming the plugin and what was given ------------
def mine() -> reg.Registry:
    registry = reg.Registry()
    registry._current = "mine"
    return registry


def test_add_router_needs_an_api_router() -> None:
    import types

    from fastapi import APIRouter, FastAPI

    registry = mine()
    with pytest.raises(PluginError, match=r"plugin 'mine': add_router needs a fastapi.APIRouter, got <module"):
        registry.add_router(types.ModuleType("routes"))  # type: ignore[arg-type]
    with pytest.raises(PluginError, match=r"got <function .*\(function\)"):
        registry.add_router(test_add_router_needs_an_api_router)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match="a FastAPI app: register an APIRouter"):
        registry.add_router(FastAPI())  # type: ignore[arg-type]
    registry.add_router(APIRouter())
    with pytest.raises(PluginError, match="two routers"):
        registry.add_router(APIRouter())


class Counted(JobKind):
    name = "counted"

    def run(self, params, inputs, workdir, reporter):  # type: ignore[no-untyped-def]
        return {}


class NoRun(JobKind):
    name = "norun"


class Capital(Counted):
    name = "Capital"


def test_add_job_kind_needs_a_module_level_job_kind_class() -> None:
    registry = mine()
    with pytest.raises(PluginError, match=r"plugin 'mine': add_job_kind needs a JobKind subclass, got .*Counted "
                                          r"object.*the class, not an instance"):
        registry.add_job_kind(Counted())  # type: ignore[arg-type]
    with pytest.raises(PluginError, match=r"plugin 'mine': add_job_kind: a job kind must be a JobKind subclass, "
                                          r"got <class 'int'>"):
        registry.add_job_kind(int)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match="'Capital' must be lower case"):
        registry.add_job_kind(Capital)
    with pytest.raises(PluginError, match="'norun' does not implement run"):
        registry.add_job_kind(NoRun)

    class Local(Counted):
        name = "local"

    with pytest.raises(PluginError, match="defined inside a function"):
        registry.add_job_kind(Local)
    registry.add_job_kind(Counted)
    assert registry.job_kinds == {"counted": Counted}
    with pytest.raises(PluginError, match="'counted' registered twice"):
        registry.add_job_kind(Counted)


def test_add_static_needs_an_absolute_existing_folder(tmp_path: Path) -> None:
    registry = mine()
    (tmp_path / "page.html").write_text("<p>hi</p>")
    with pytest.raises(PluginError, match=r"plugin 'mine': add_static needs a folder path, got 42 \(int\)"):
        registry.add_static(42)  # type: ignore[arg-type]
    with pytest.raises(PluginError, match="absolute folder path .* got 'static'"):
        registry.add_static(Path("static"))
    with pytest.raises(PluginError, match="is not an existing folder"):
        registry.add_static(tmp_path / "missing")
    with pytest.raises(PluginError, match="is not an existing folder"):
        registry.add_static(tmp_path / "page.html")
    with pytest.raises(PluginError, match="page 'none.html' is not a file of"):
        registry.add_static(tmp_path, page="none.html")
    (tmp_path / "sub").mkdir()
    with pytest.raises(PluginError, match="page '../page.html' is not a file of"):
        registry.add_static(tmp_path / "sub", page="../page.html")
    registry.add_static(tmp_path, page="page.html")
    with pytest.raises(PluginError, match="two static folders"):
        registry.add_static(tmp_path)
    assert registry.static == {"mine": tmp_path.resolve()}


def test_a_plugin_folder_file_ships_a_page(tmp_path: Path) -> None:
    (tmp_path / "lab_page.py").write_text(STATIC_PLUGIN)
    (tmp_path / "lab_page_static").mkdir()
    (tmp_path / "lab_page_static" / "index.html").write_text("<h1>lab</h1>")
    r = reg.build_registry([tmp_path], use_entry_points=False)
    record = r.plugins[-1]
    assert record.provides == ("static",) and record.static_url == "/plugins/lab_page/"
    assert record.page == "/plugins/lab_page/index.html"
    assert r.static["lab_page"] == (tmp_path / "lab_page_static").resolve()


STATIC_PLUGIN = '''
from pathlib import Path

def register(registry):
    registry.add_static(Path(__file__).parent / "lab_page_static", page="index.html")
'''


def test_builtin_features_register_only_through_the_hooks(registry: reg.Registry) -> None:
    """Each built-in feature is one plugin; what it provides is what a lab's plugin could."""
    provides = {p.name: p.provides for p in registry.plugins if p.source == "builtin"}
    assert provides["retrieval_review"] == ("router", "viewer panel", "static")
    assert provides["htmap"] == ("router", "job kind:htmap", "viewer panel")
    assert provides["curation_jobs"] == ("job kind:sample",)
    assert "htmap_overlay" not in provides and "htmap_mapper" not in provides
