"""Shared fixtures. Real sample files are read in place from ../shared/data (never copied)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from odoviz_server.registry import Registry, build_registry

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data; skipped when absent, except in CI (CI=true) where its absence fails the run."""
    if not SHARED_DATA.is_dir():
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but the real sample data is missing: {SHARED_DATA}")
        pytest.skip(f"real sample data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture()
def registry() -> Registry:
    """A fresh registry with the built-in plugins only (no entry points, no folders)."""
    return build_registry(use_entry_points=False)


@pytest.fixture(scope="session")
def demo_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The full demo data root (with images), generated once per test session (~15 s)."""
    from odoviz_server.demo import generate

    return generate(tmp_path_factory.mktemp("demo") / "demo", images=True)


@pytest.fixture()
def image_root(tmp_path: Path) -> Path:
    """A data root with a JPEG (pics/blocks.jpg) and a raw RobotCar Bayer PNG (stereo/centre/1.png)."""
    import cv2
    from test_images import blocks_rgb, mosaic

    root = tmp_path / "data"
    (root / "pics").mkdir(parents=True)
    cv2.imwrite(str(root / "pics" / "blocks.jpg"), cv2.cvtColor(blocks_rgb(64, 64), cv2.COLOR_RGB2BGR))
    raw = root / "oxford_robotcar" / "run" / "stereo" / "centre"
    raw.mkdir(parents=True)
    cv2.imwrite(str(raw / "1.png"), mosaic(blocks_rgb(64, 64), "GBRG"))
    return root
