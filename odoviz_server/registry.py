"""The one plugin mechanism: parsers and extensions are modules with a ``register(registry)`` function.

Plugins are found in three places, in this order:
    1. built in: every module of ``odoviz_server.parsers`` (the repository's ``parsers/``) and
       ``odoviz_server.plugins`` (``plugins/``);
    2. installed packages: entry points in the group ``odoviz.plugins`` naming a module;
    3. plugin folders (settings / ``--plugins-dir``): every ``*.py`` file, loaded by path.

Each app instance builds its own :class:`Registry` (no process-global state), so tests are isolated.
A name registered twice fails at start-up, naming both plugins.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import pkgutil
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from pathlib import Path
from types import ModuleType
from typing import Any

from odoviz_server.errors import OdovizError, PluginError, UnknownParserError
from odoviz_server.parser import Parser
from odoviz_server.textio import read_head

ENTRY_POINT_GROUP = "odoviz.plugins"
BUILTIN_PACKAGES = ("odoviz_server.parsers", "odoviz_server.plugins")

#: The hooks a plugin's ``register(registry)`` may call, with what each adds. A test checks that
#: every public ``Registry.add_*`` method is listed here and in docs/plugins.md.
HOOKS: dict[str, str] = {
    "add_parser": "a Parser subclass: a dataset format the server can load",
    "add_router": "a FastAPI APIRouter mounted under /api/plugins/<plugin name>/",
    "add_viewer_panel": "a factory of a 3D-viewer panel, called once per browser tab",
    "add_job_kind": "a JobKind subclass: a kind of compute job the job runner offers (docs/jobs.md)",
}


@dataclass(frozen=True)
class PluginRecord:
    """One loaded plugin module: its name, where it came from, and what it registered."""

    name: str
    source: str  # "builtin", "entry point", or the file path
    provides: tuple[str, ...] = ()


@dataclass
class Registry:
    """Everything the plugins registered: parsers by name, extra API routers, loaded plugin records."""

    parsers: dict[str, type[Parser]] = field(default_factory=dict)
    routers: dict[str, Any] = field(default_factory=dict)
    viewer_panels: dict[str, Callable[..., Any]] = field(default_factory=dict)
    job_kinds: dict[str, Any] = field(default_factory=dict)  # name -> JobKind subclass
    plugins: list[PluginRecord] = field(default_factory=list)
    _parser_owner: dict[str, str] = field(default_factory=dict)
    _current: str = ""
    _provided: list[str] = field(default_factory=list)

    # -- hooks (called by plugins) -------------------------------------------------------------
    def add_parser(self, parser: type[Parser]) -> None:
        """Register a dataset parser class under ``parser.name``."""
        if not (isinstance(parser, type) and issubclass(parser, Parser)):
            raise PluginError(f"plugin {self._current!r}: add_parser needs a Parser subclass, got {parser!r}")
        name = getattr(parser, "name", "")
        if not name or name != name.lower() or " " in name:
            raise PluginError(f"plugin {self._current!r}: parser name {name!r} must be lower case without spaces")
        if name in self.parsers:
            raise PluginError(f"parser {name!r} registered twice: by {self._parser_owner[name]!r} "
                              f"and by {self._current!r}")
        self.parsers[name] = parser
        self._parser_owner[name] = self._current
        self._provided.append(f"parser:{name}")

    def add_router(self, router: Any) -> None:
        """Register a FastAPI ``APIRouter`` served under ``/api/plugins/<plugin name>/``."""
        if self._current in self.routers:
            raise PluginError(f"plugin {self._current!r} registered two routers")
        self.routers[self._current] = router
        self._provided.append("router")

    def add_viewer_panel(self, factory: Callable[..., Any]) -> None:
        """Register ``factory(context: PanelContext) -> ViewerPanel`` (``odoviz_server.viewer.extensions``):
        each browser tab of the 3D viewer calls it once to add this plugin's folder and scene nodes."""
        if not callable(factory):
            raise PluginError(f"plugin {self._current!r}: add_viewer_panel needs a callable, got {factory!r}")
        if self._current in self.viewer_panels:
            raise PluginError(f"plugin {self._current!r} registered two viewer panels")
        self.viewer_panels[self._current] = factory
        self._provided.append("viewer panel")

    def add_job_kind(self, kind: Any) -> None:
        """Register a ``JobKind`` subclass (``odoviz_server.jobs.kinds``) under ``kind.name``."""
        from odoviz_server.jobs.kinds import check_kind

        try:
            check_kind(kind)
        except OdovizError as e:
            raise PluginError(f"plugin {self._current!r}: add_job_kind: {e.message}") from None
        if kind.name in self.job_kinds:
            raise PluginError(f"job kind {kind.name!r} registered twice (second time by {self._current!r})")
        self.job_kinds[kind.name] = kind
        self._provided.append(f"job kind:{kind.name}")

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
        self.plugins.append(PluginRecord(name=name, source=source, provides=tuple(self._provided)))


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
