"""The plugin mechanism: built-ins, plugin folders, entry points, duplicates, detection, docs."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from odoviz_server import registry as reg
from odoviz_server.errors import PluginError, UnknownParserError

ROOT = Path(__file__).resolve().parents[1]

PLUGIN = '''
from odoviz_server.parser import Parser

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
