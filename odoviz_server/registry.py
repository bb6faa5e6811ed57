"""The one plugin mechanism: parsers and extensions are modules with a ``register(registry)`` function.

Plugins are found in three places, in this order:
    1. built in: every module or package of ``odoviz_server.parsers`` (the repository's
       ``parsers/``) and ``odoviz_server.plugins`` (``plugins/``);
    2. installed packages: entry points in the group ``odoviz.plugins`` naming a module;
    3. plugin folders (settings / ``--plugins-dir``): every ``*.py`` file, loaded by path.

Each app instance builds its own :class:`Registry` (no process-global state), so tests are isolated.
A name registered twice fails at start-up, naming both plugins.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import pkgutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any

from fastapi import APIRouter, FastAPI

from odoviz_server.errors import OdovizError, PluginError, UnknownParserError
from odoviz_server.io.textio import read_head
from odoviz_server.jobs.kinds import JobKind, check_kind
from odoviz_server.model.parser_base import Parser

if TYPE_CHECKING:
    # Types only: the registry is a core and never imports the viewer (an edge) at run time.
    from odoviz_server.viewer.extensions import PanelContext, ViewerPanel

    PanelFactory = Callable[[PanelContext], ViewerPanel]

ENTRY_POINT_GROUP = "odoviz.plugins"
BUILTIN_PACKAGES = ("odoviz_server.parsers", "odoviz_server.plugins")
#: Where ``add_static`` folders are served: ``/plugins/<plugin name>/<file>``.
STATIC_PREFIX = "/plugins"

#: The hooks a plugin's ``register(registry)`` may call, with what each adds. A test checks that
#: every public ``Registry.add_*`` method is listed here and in docs/plugins.md.
HOOKS: dict[str, str] = {
    "add_parser": "a Parser subclass: a dataset format the server can load",
    "add_router": "a FastAPI APIRouter mounted under /api/plugins/<plugin name>/",
    "add_viewer_panel": "a factory of a 3D-viewer panel, called once per browser tab",
    "add_job_kind": "a JobKind subclass: a kind of compute job the job runner offers (docs/jobs.md)",
    "add_static": "a folder of static files (pages, scripts, images) served under /plugins/<plugin name>/",
}
#: The methods the session calls on a viewer panel (``odoviz_server.viewer.extensions.ViewerPanel``).
PANEL_METHODS = ("redraw", "layers_changed", "close")


@dataclass(frozen=True)
class PluginRecord:
    """One loaded plugin module: its name, where it came from, and what it registered."""

    name: str
    source: str  # "builtin", "entry point", or the file path
    provides: tuple[str, ...] = ()
    #: URL of the plugin's static files (``/plugins/<name>/``), "" when it registered none.
    static_url: str = ""
    #: URL of the page the home page links to (``add_static(..., page=...)``), "" when none.
    page: str = ""


@dataclass
class Registry:
    """Everything the plugins registered, by plugin name (parsers and job kinds by their own name)."""

    parsers: dict[str, type[Parser]] = field(default_factory=dict)
    routers: dict[str, APIRouter] = field(default_factory=dict)
    viewer_panels: dict[str, PanelFactory] = field(default_factory=dict)
    job_kinds: dict[str, type[JobKind]] = field(default_factory=dict)
    #: plugin name -> the absolute folder its static files are served from.
    static: dict[str, Path] = field(default_factory=dict)
    plugins: list[PluginRecord] = field(default_factory=list)
    _parser_owner: dict[str, str] = field(default_factory=dict)
    _pages: dict[str, str] = field(default_factory=dict)
    _current: str = ""
    _provided: list[str] = field(default_factory=list)

    # -- hooks (called by plugins) -------------------------------------------------------------
    def add_parser(self, parser: type[Parser]) -> None:
        """Register a dataset parser class under ``parser.name``."""
        if not (isinstance(parser, type) and issubclass(parser, Parser)):
            raise self._mistake("add_parser", "a Parser subclass", parser)
        name = getattr(parser, "name", "")
        if not name or name != name.lower() or " " in name:
            raise PluginError(f"plugin {self._current!r}: parser name {name!r} must be lower case without spaces")
        if name in self.parsers:
            raise PluginError(f"parser {name!r} registered twice: by {self._parser_owner[name]!r} "
                              f"and by {self._current!r}")
        self.parsers[name] = parser
        self._parser_owner[name] = self._current
        self._provided.append(f"parser:{name}")

    def add_router(self, router: APIRouter) -> None:
        """Register a FastAPI ``APIRouter`` served under ``/api/plugins/<plugin name>/``.

        Raises:
            PluginError: not an APIRouter (e.g. a module, a FastAPI app, a route function), or a
                second router of one plugin.
        """
        if not isinstance(router, APIRouter):
            hint = " (a FastAPI app: register an APIRouter and let the server mount it)" \
                if isinstance(router, FastAPI) else ""
            raise self._mistake("add_router", "a fastapi.APIRouter", router, hint)
        if self._current in self.routers:
            raise PluginError(f"plugin {self._current!r} registered two routers")
        self.routers[self._current] = router
        self._provided.append("router")

    def add_viewer_panel(self, factory: PanelFactory) -> None:
        """Register ``factory(context: PanelContext) -> ViewerPanel`` (``odoviz_server.viewer.extensions``):
        each browser tab of the 3D viewer calls it once to add this plugin's folder and scene nodes.

        Raises:
            PluginError: not callable, not callable with one argument (the context), a class
                without the ViewerPanel methods, or a second panel of one plugin.
        """
        if not callable(factory):
            raise self._mistake("add_viewer_panel", "a callable factory(context) -> ViewerPanel", factory)
        _check_takes_one_argument(self._current, factory)
        if isinstance(factory, type):
            missing = [m for m in PANEL_METHODS if not callable(getattr(factory, m, None))]
            if missing:
                raise PluginError(f"plugin {self._current!r}: add_viewer_panel: class {factory.__qualname__} "
                                  f"lacks the ViewerPanel method(s) {', '.join(missing)}")
        if self._current in self.viewer_panels:
            raise PluginError(f"plugin {self._current!r} registered two viewer panels")
        self.viewer_panels[self._current] = factory
        self._provided.append("viewer panel")

    def add_job_kind(self, kind: type[JobKind]) -> None:
        """Register a ``JobKind`` subclass (``odoviz_server.jobs.kinds``) under ``kind.name``.

        Raises:
            PluginError: not a JobKind subclass (e.g. an instance), a bad name, no ``run()``, a
                class a worker process cannot find (defined inside a function), or a name taken.
        """
        if isinstance(kind, JobKind):
            raise self._mistake("add_job_kind", "a JobKind subclass", kind, " (the class, not an instance)")
        try:
            check_kind(kind)
        except OdovizError as e:
            raise PluginError(f"plugin {self._current!r}: add_job_kind: {e.message}") from None
        if kind.run is JobKind.run:
            raise PluginError(f"plugin {self._current!r}: add_job_kind: job kind {kind.name!r} "
                              "does not implement run()")
        if "<locals>" in kind.__qualname__:
            raise PluginError(f"plugin {self._current!r}: add_job_kind: {kind.__qualname__} is defined inside a "
                              "function; a worker process finds a kind by module and name, so define it at "
                              "module level")
        if kind.name in self.job_kinds:
            raise PluginError(f"job kind {kind.name!r} registered twice (second time by {self._current!r})")
        self.job_kinds[kind.name] = kind
        self._provided.append(f"job kind:{kind.name}")

    def add_static(self, folder: Path, *, page: str | None = None) -> None:
        """Serve the files of ``folder`` (pages, ES modules, CSS, images) under ``/plugins/<plugin name>/``.

        Only files inside the folder are served (no ``..``, no symlink leading out); a missing one is
        a 404. Pages should link their own files relatively (``<script src="page.js">``).

        Args:
            folder: an absolute path of an existing folder, e.g. ``Path(__file__).parent / "static"``.
            page: a file of ``folder`` (e.g. ``"review.html"``) that the home page ``/`` links to.
        Raises:
            PluginError: not a path, a relative path, not an existing folder, a ``page`` that is not
                a file directly in it, or a second folder of one plugin.
        """
        if not isinstance(folder, str | Path):
            raise self._mistake("add_static", "a folder path", folder)
        path = Path(folder)
        if not path.is_absolute():
            raise PluginError(f"plugin {self._current!r}: add_static needs an absolute folder path "
                              f"(e.g. Path(__file__).parent / 'static'), got {str(folder)!r}")
        if not path.is_dir():
            raise PluginError(f"plugin {self._current!r}: add_static: {str(folder)!r} is not an existing folder")
        if page is not None and (not isinstance(page, str) or "/" in page or "\\" in page
                                 or not (path / page).is_file()):
            raise PluginError(f"plugin {self._current!r}: add_static: page {page!r} is not a file of {str(folder)!r}")
        if self._current in self.static:
            raise PluginError(f"plugin {self._current!r} registered two static folders")
        self.static[self._current] = path.resolve()
        self._pages[self._current] = page or ""
        self._provided.append("static")

    def _mistake(self, hook: str, wanted: str, given: object, hint: str = "") -> PluginError:
        """The error of a hook given the wrong kind of thing: names the plugin, the hook and what it got."""
        return PluginError(f"plugin {self._current!r}: {hook} needs {wanted}, got {given!r} "
                           f"({type(given).__name__}){hint}")

    # -- queries ---------------------------------------------------------------------------------
    def parser(self, name: str) -> type[Parser]:
        """The parser class called ``name``; raises UnknownParserError listing the known ones."""
        try:
            return self.parsers[name]
        except KeyError:
            known = ", ".join(sorted(self.parsers))
            raise UnknownParserError(f"unknown parser {name!r} (known: {known})") from None

    def parser_plugin(self, name: str) -> str:
        return self._parser_owner.get(name, "")

    def detect(self, path: Path) -> type[Parser]:
        """The parser that best recognises ``path`` by its content sniffer and path keywords.

        A sniffer score of 0 rules a parser out whatever the path says; among the rest a
        matching path keyword adds 0.5, so ``kitti/poses/00.txt`` goes to KITTI over TUM.
        """
        ranked = sorted(self.scores(path), key=lambda item: -item[1])
        if not ranked or ranked[0][1] <= 0:
            raise UnknownParserError(f"{path.name}: no parser recognises this file "
                                     f"(try one of: {', '.join(sorted(self.parsers))})")
        return self.parsers[ranked[0][0]]

    def scores(self, path: Path) -> Iterator[tuple[str, float]]:
        """(parser name, score) for every parser that might read ``path``."""
        head = read_head(path)
        lowered = str(path).lower()
        for name, cls in self.parsers.items():
            try:
                score = float(cls.sniff(path, head))
            except Exception:  # a sniffer must never break detection for the others
                score = 0.0
            if score > 0 and any(k in lowered for k in cls.path_keywords):
                score += 0.5
            yield name, score

    # -- loading -----------------------------------------------------------------------------
    def load_module(self, module: ModuleType, name: str, source: str) -> None:
        """Call ``module.register(self)`` and record what it provided."""
        register: Callable[[Registry], None] | None = getattr(module, "register", None)
        if register is None:
            raise PluginError(f"plugin {name!r} ({source}) has no register(registry) function")
        if any(p.name == name for p in self.plugins):
            raise PluginError(f"two plugins are called {name!r}")
        self._current, self._provided = name, []
        try:
            register(self)
        finally:
            self._current = ""
        static_url = f"{STATIC_PREFIX}/{name}/" if name in self.static else ""
        page = static_url + self._pages[name] if self._pages.get(name) else ""
        self.plugins.append(PluginRecord(name=name, source=source, provides=tuple(self._provided),
                                         static_url=static_url, page=page))


def build_registry(plugin_dirs: Iterable[Path] = (), *, builtins: bool = True,
                   use_entry_points: bool = True) -> Registry:
    """A fresh registry holding the built-in, installed and folder plugins."""
    registry = Registry()
    if builtins:
        for module, name in _builtin_modules():
            registry.load_module(module, name, "builtin")
    if use_entry_points:
        for ep in entry_points(group=ENTRY_POINT_GROUP):
            try:
                module = ep.load()
            except Exception as e:
                raise PluginError(f"plugin {ep.name!r} (entry point {ep.value}) failed to import: {e}") from e
            registry.load_module(module, ep.name, "entry point")
    for folder in plugin_dirs:
        for module, name in _folder_modules(Path(folder)):
            registry.load_module(module, name, str(Path(folder) / f"{name}.py"))
    return registry


def _check_takes_one_argument(plugin: str, factory: Callable[..., Any]) -> None:
    """PluginError unless ``factory`` can be called with one positional argument (the context)."""
    try:
        signature = inspect.signature(factory)
    except (TypeError, ValueError):  # some C callables have no signature: nothing to check
        return
    try:
        signature.bind(object())
    except TypeError:
        name = getattr(factory, "__qualname__", repr(factory))
        params = ", ".join(signature.parameters)
        raise PluginError(f"plugin {plugin!r}: add_viewer_panel: the factory {name}({params}) must take one "
                          "argument, the tab's PanelContext") from None


def _builtin_modules() -> Iterator[tuple[ModuleType, str]]:
    for package_name in BUILTIN_PACKAGES:
        package = importlib.import_module(package_name)
        for info in sorted(pkgutil.iter_modules(package.__path__), key=lambda i: i.name):
            if not info.name.startswith("_"):
                yield importlib.import_module(f"{package_name}.{info.name}"), info.name


def _folder_modules(folder: Path) -> Iterator[tuple[ModuleType, str]]:
    if not folder.is_dir():
        raise PluginError(f"plugins folder {folder} does not exist")
    for file in sorted(folder.glob("*.py")):
        if file.name.startswith("_"):
            continue
        # A unique module name per file path, so two folders may both hold e.g. "mine.py".
        digest = hashlib.sha1(str(file.resolve()).encode()).hexdigest()[:10]
        spec = importlib.util.spec_from_file_location(f"odoviz_plugin_{file.stem}_{digest}", file)
        if spec is None or spec.loader is None:
            raise PluginError(f"cannot load plugin file {file}")
        module = importlib.util.module_from_spec(spec)
        try:
            spec.loader.exec_module(module)
        except Exception as e:
            raise PluginError(f"plugin file {file} failed to import: {e}") from e
        yield module, file.stem
