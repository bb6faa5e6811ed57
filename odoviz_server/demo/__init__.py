"""The embedded demo data root: a procedural world written in the datasets' native formats.

``generate(dest)`` builds it (atomically, skipping the work when a complete demo of this version is
already there); ``default_demo_dir(settings)`` is where ``odoviz serve`` keeps it. Importing this package is
cheap: the generator's modules load on first use.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from odoviz_server.demo.scenes import DEMO_VERSION
from odoviz_server.settings import Settings

if TYPE_CHECKING:
    from odoviz_server.demo.lazy import LazyImages

__all__ = ["DEMO_VERSION", "FIRST_VIEW", "default_demo_dir", "generate", "generate_text_first"]

#: What the viewer shows first on the demo (a deep link's query, docs/viewer.md): the three RobotCar
#: traversals of one route, time on z, so the revisit and the three conditions are apart at once.
FIRST_VIEW = ("load=oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"
              "&load=oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv"
              "&load=oxford_robotcar/2015-02-03-09-10-05/gps/ins.csv&z=time")


def generate(dest: Path, progress: Callable[[float, str], None] | None = None, *, images: bool = True,
             workers: int | None = None) -> Path:
    """Write the demo data root into ``dest`` atomically and return ``dest``; see :func:`.build.generate`."""
    from odoviz_server.demo.build import generate as _generate

    return _generate(dest, progress, images=images, workers=workers)


def generate_text_first(dest: Path, progress: Callable[[float, str], None] | None = None, *,
                        workers: int | None = None) -> LazyImages | None:
    """The demo's text files now, its images later; see :func:`.build.generate_text_first`."""
    from odoviz_server.demo.build import generate_text_first as _generate_text_first

    return _generate_text_first(dest, progress, workers=workers)


def default_demo_dir(settings: Settings) -> Path:
    """Where the demo lives by default: ``<settings.state_dir>/demo-<version>``."""
    return settings.state_dir / f"demo-{DEMO_VERSION}"
