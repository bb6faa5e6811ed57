"""odoviz-server: browse, inspect and curate whole trajectories of driving and odometry datasets.

The notebook API (docs/python.md) is reachable from here, loaded on first use::

    import odoviz_server as ov
    t = ov.open("…/ins.csv")

so that ``import odoviz_server`` stays cheap: it loads no numpy, FastAPI, viser or PyTorch.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

#: Names of ``odoviz_server.python_api`` offered at the package's top level.
PUBLIC = ("open", "match", "locations", "OpenTrajectory", "Sample", "Match", "Locations")


def __getattr__(name: str) -> Any:
    # importlib rather than an import statement: the cores import this package (for __version__), and
    # a static import of the API here would make every core appear to import everything above it.
    if name in PUBLIC:
        return getattr(importlib.import_module("odoviz_server.python_api"), name)
    raise AttributeError(f"module 'odoviz_server' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted([*globals(), *PUBLIC])
