"""The package's shape (docs/architecture.md): the import rules hold, and every module has one import name."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_import_rules_hold() -> None:
    """import-linter checks the contracts in pyproject.toml ([tool.importlinter])."""
    exe = shutil.which("lint-imports")
    if exe is None:
        pytest.fail("import-linter is not installed (it is a test dependency: pip install -e .[test])")
    run = subprocess.run([exe], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout[-4000:] + run.stderr[-2000:]
    assert "BROKEN" not in run.stdout


def test_a_broken_rule_is_reported(tmp_path: Path) -> None:
    """The checker would notice a core importing an edge (so the test above can fail)."""
    config = tmp_path / "contracts.ini"
    config.write_text(textwrap.dedent("""\
        [importlinter]
        root_package = odoviz_server

        [importlinter:contract:probe]
        name = the app imports the API (true, so forbidding it must break)
        type = forbidden
        source_modules = odoviz_server.app
        forbidden_modules = odoviz_server.api
        """))
    run = subprocess.run([shutil.which("lint-imports") or "lint-imports", "--config", str(config)], cwd=ROOT,
                         capture_output=True, text=True)
    assert run.returncode != 0 and "BROKEN" in run.stdout


def test_bare_folder_names_never_enter_sys_modules() -> None:
    """Importing every module, building the registry and the app loads parsers/plugins/web only as
    ``odoviz_server.*``, and the registry's classes are the modules' classes (no second copy)."""
    probe = textwrap.dedent(f"""\
        import importlib, pkgutil, sys, tempfile
        sys.path.insert(0, {str(ROOT)!r})  # as under `python -m pytest`: the bare names would be importable
        import odoviz_server
        from odoviz_server.app import create_app
        from odoviz_server.registry import build_registry
        from odoviz_server.settings import Settings
        skip = ("odoviz_server.training", "odoviz_server.cli.__main__")
        for info in pkgutil.walk_packages(odoviz_server.__path__, "odoviz_server."):
            if not info.name.startswith(skip):
                importlib.import_module(info.name)
        registry = build_registry()
        create_app(Settings(data_root=tempfile.mkdtemp(), state_dir=tempfile.mkdtemp()), registry)
        from odoviz_server.parsers.tum import TumParser
        assert registry.parser("tum") is TumParser, "two copies of the TUM parser"
        bare = sorted(m for m in sys.modules if m.split(".")[0] in ("parsers", "plugins", "web"))
        print("BARE", bare)
        """)
    run = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True, text=True)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "BARE []" in run.stdout, run.stdout


def test_parsers_plugins_and_web_are_one_package_each() -> None:
    """The top-level folders are what odoviz_server.parsers/plugins/web are (symlinks into the package)."""
    for name in ("parsers", "plugins", "web"):
        link = ROOT / "odoviz_server" / name
        assert link.is_symlink() and link.resolve() == (ROOT / name).resolve(), name
