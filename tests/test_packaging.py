"""The wheel carries parsers/, plugins/ (with their static files) and web/ inside the package, and the
console script."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(out), str(ROOT)], check=True, capture_output=True)
    (built,) = out.glob("odoviz_server-*.whl")
    return built


def test_wheel_contains_the_mapped_folders(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for parser in (ROOT / "parsers").glob("*.py"):
        assert f"odoviz_server/parsers/{parser.name}" in names
    for plugin in (ROOT / "plugins").rglob("*.py"):
        assert f"odoviz_server/plugins/{plugin.relative_to(ROOT / 'plugins').as_posix()}" in names
    # A plugin package's add_static folder ships as package data: the review page and its scripts.
    for static in (ROOT / "plugins" / "retrieval_review" / "static").iterdir():
        assert f"odoviz_server/plugins/retrieval_review/static/{static.name}" in names
    assert "odoviz_server/plugins/retrieval_review/static/review.html" in names
    assert "odoviz_server/web/__init__.py" in names
    assert not any(n.startswith(("parsers/", "plugins/", "web/")) for n in names), "bare top-level packages"
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "odoviz = odoviz_server.cli.main:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_the_installed_wheel_finds_its_parsers_and_web_files(wheel: Path, tmp_path: Path) -> None:
    """Import from the unpacked wheel only: -S skips site-packages' .pth files, so the editable
    install of this checkout cannot answer instead."""
    target = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(target)
    site_dirs = [p for p in sys.path if p.endswith("site-packages")]
    code = (
        "import sys; sys.path[:0] = " + repr([str(target), *site_dirs]) + "\n"
        "import odoviz_server, importlib\n"
        "from odoviz_server.registry import build_registry\n"
        "r = build_registry(use_entry_points=False)\n"
        "web = importlib.import_module('odoviz_server.web').__file__\n"
        "print(odoviz_server.__file__, web, r.static['retrieval_review'], ','.join(sorted(r.parsers)))\n"
    )
    out = subprocess.run([sys.executable, "-S", "-c", code], capture_output=True, text=True, check=True).stdout
    module_file, web_file, review_static, parsers = out.split()
    assert module_file.startswith(str(target)) and web_file.startswith(str(target))
    assert (Path(web_file).parent / "index.html").is_file()
    assert review_static.startswith(str(target)) and (Path(review_static) / "review.html").is_file()
    assert set(parsers.split(",")) == {p.stem for p in (ROOT / "parsers").glob("[!_]*.py")}


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "odoviz_server.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "odoviz-server" in out.stdout
