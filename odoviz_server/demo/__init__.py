"""The embedded demo data root: a procedural world written in the datasets' native formats.

``generate(dest)`` builds it (atomically, skipping the work when a complete demo of this version is
already there); ``default_demo_dir(settings)`` is where ``odoviz serve`` keeps it. Importing this package is
cheap: the generator's modules load on first use.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from odoviz_server.demo.scenes import DEMO_VERSION
from odoviz_server.settings import Settings

__all__ = ["DEMO_VERSION", "default_demo_dir", "generate"]


def generate(dest: Path, progress: Callable[[float, str], None] | None = None, *, images: bool = True,
             workers: int | None = None) -> Path:
    """Write the demo data root into ``dest`` atomically and return ``dest``; see :func:`.build.generate`."""
    from odoviz_server.demo.build import generate as _generate

    return _generate(dest, progress, images=images, workers=workers)


def default_demo_dir(settings: Settings) -> Path:
    """Where the demo lives by default: ``<settings.state_dir>/demo-<version>``."""
    return settings.state_dir / f"demo-{DEMO_VERSION}"
