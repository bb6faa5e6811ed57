"""The wheel carries parsers/, plugins/ and web/ inside the package, and the console script."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_contains_the_mapped_folders(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    (wheel,) = tmp_path.glob("odoviz_server-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for parser in (ROOT / "parsers").glob("*.py"):
        assert f"odoviz_server/parsers/{parser.name}" in names
    for plugin in (ROOT / "plugins").glob("*.py"):
        assert f"odoviz_server/plugins/{plugin.name}" in names
    assert "odoviz_server/web/__init__.py" in names
    assert not any(n.startswith(("parsers/", "plugins/", "web/")) for n in names), "bare top-level packages"
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "odoviz = odoviz_server.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "odoviz_server.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and "odoviz-server" in out.stdout
