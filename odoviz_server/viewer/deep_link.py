"""Deep links into the viewer: ``/viewer/?load=<path>[&load=<path>…][&z=<mode>]``.

A link names data-root files to load (in order; the first sets the origin, as a first Load does) and
optionally the time-on-z mode (``time``, ``index``, ``flat``, ``altitude``). viser's client drops the
page's query when it opens its websocket, so the page route keeps the query in a short-lived
cookie that the websocket route reads (proxy.py) and hands to the hub for the session it is
about to start (hub.py). The demo's first view is such a query too (``demo.FIRST_VIEW``).
"""

from __future__ import annotations

from dataclasses import dataclass
from urllib.parse import parse_qs, urlencode

from odoviz_server.errors import ConfError
from odoviz_server.viewer.tab import Tab

#: Time-on-z modes a link may name (layers.View).
Z_MODES = ("time", "index", "flat", "altitude")
#: Files one link may load at most (each is a layer; more would be a mistake, not a view).
MAX_LOADS = 16


@dataclass(frozen=True)
class DeepLink:
    """What a link opens: data-root-relative ``loads`` in order and the time-on-z ``z`` (None: keep)."""

    loads: tuple[str, ...] = ()
    z: str | None = None

    @property
    def empty(self) -> bool:
        return not self.loads and self.z is None

    def query(self) -> str:
        """The link as a URL query (without ``?``)."""
        pairs = [("load", path) for path in self.loads] + ([("z", self.z)] if self.z else [])
        return urlencode(pairs, safe="/")


def parse_link(query: str) -> DeepLink:
    """The :class:`DeepLink` of a URL query (``load=a&load=b&z=time``); other keys are left for viser.

    Raises:
        ConfError: an unknown ``z`` mode, or more than :data:`MAX_LOADS` files.
    """
    params = parse_qs(query, keep_blank_values=False)
    loads = tuple(p.strip() for p in params.get("load", []) if p.strip())
    if len(loads) > MAX_LOADS:
        raise ConfError(f"a viewer link loads at most {MAX_LOADS} files, got {len(loads)}")
    z = params.get("z", [None])[-1]
    if z is not None and z not in Z_MODES:
        raise ConfError(f"z={z!r} is not a time-on-z mode ({', '.join(Z_MODES)})")
    return DeepLink(loads, z)


def open_link(tab: Tab, link: DeepLink) -> list[str]:
    """Set ``tab``'s time on z (first, so each layer is placed once) and load ``link``'s files
    (errors show in the tab, as a Load click's do); returns the files that did not load."""
    if link.z is not None:
        tab.set_view(link.z, tab.view.rate)
    return [path for path in link.loads if not tab.closed and tab.load(path) is None]
