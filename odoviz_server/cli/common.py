"""Helpers shared by every ``odoviz`` command: a terminal progress bar, settings, registry and store
from the command's options, and opening a trajectory file through the cache."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, TextIO

import orjson

from odoviz_server.errors import ConfError, OdovizError


class ProgressBar:
    """A one-line progress bar on a terminal stream; when the stream is not a terminal, silent
    except for a final line (so logs and pipes stay clean), or with ``lines`` one plain line per
    tenth done (long work a log should show, e.g. building the demo)."""

    def __init__(self, label: str, stream: TextIO = sys.stderr, width: int = 30, lines: bool = False) -> None:
        self.label, self.stream, self.width, self.lines = label, stream, width, lines
        self.interactive = stream.isatty()
        self.started = time.perf_counter()
        self._last = -1.0
        self._tenth = -1

    def __call__(self, fraction: float, message: str = "") -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        if not self.interactive:
            if self.lines and int(fraction * 10) > self._tenth:
                self._tenth = int(fraction * 10)
                elapsed = time.perf_counter() - self.started
                self.stream.write(f"{self.label}: {fraction * 100:3.0f}% {message} ({elapsed:.1f} s)\n")
                self.stream.flush()
            return
        if fraction - self._last < 0.01 and fraction < 1.0:
            return
        self._last = fraction
        filled = int(round(fraction * self.width))
        bar = "#" * filled + "-" * (self.width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {fraction * 100:5.1f}% {message[:40]:<40}")
        self.stream.flush()

    def done(self, message: str = "done") -> None:
        elapsed = time.perf_counter() - self.started
        prefix = "\r" if self.interactive else ""
        self.stream.write(f"{prefix}{self.label}: {message} in {elapsed:.2f} s{' ' * 30}\n")
        self.stream.flush()


def out_path(text: str) -> Path:
    """argparse ``type`` of every ``--out``: the path, if its folder exists. A missing folder is
    refused (exit 2, nothing written) rather than created: a typo must not leave stray folders
    behind a successful-looking run (docs/decisions.md)."""
    path = Path(text)
    folder = path.parent
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{text}: the folder {str(folder)!r} {what} (create it first; "
                                         "nothing was written)")
    return path


def settings_from_args(args: argparse.Namespace, data_root: Path | None = None) -> Any:
    """Settings from the environment with the command's --data/--state-dir/--plugins-dir/--host/--port."""
    from odoviz_server.settings import settings_from_env

    overrides: dict[str, Any] = {}
    if data_root is not None:
        overrides["data_root"] = data_root.resolve()
    if args.state_dir is not None:
        overrides["state_dir"] = args.state_dir
    if args.plugins_dir:
        overrides["plugin_dirs"] = list(args.plugins_dir)
    for key in ("host", "port"):
        if getattr(args, key, None) is not None:
            overrides[key] = getattr(args, key)
    return settings_from_env(**overrides)


def registry_from_args(args: argparse.Namespace) -> Any:
    """A fresh plugin registry with the command's --plugins-dir folders."""
    from odoviz_server.registry import build_registry

    return build_registry(args.plugins_dir)


def make_store(args: argparse.Namespace) -> Any:
    """A trajectory store on the state dir's cache, with the command's plugins."""
    from odoviz_server.model.trajectory_store import TrajectoryStore

    return TrajectoryStore(registry_from_args(args), Path(settings_from_args(args).state_dir) / "cache")


def open_file(args: argparse.Namespace, store: Any, path: Path) -> Any:
    """Load ``path`` through ``store`` (cached) with the command's --parser and --conf, showing progress."""
    if not path.exists():
        raise OdovizError(f"{path}: no such file")
    conf = _parse_conf(args.conf)
    bar = ProgressBar(f"parse {path.name}")
    # absolute(), not resolve(): a run folder may link its ins.csv, and the parser looks for the
    # run's other files (stereo.timestamps, times.txt) beside the path as given.
    loaded = store.open(path.absolute(), args.parser, conf, bar)
    bar.done("from cache" if loaded.from_cache else f"{len(loaded.trajectory)} poses")
    return loaded


def _parse_conf(text: str | None) -> dict[str, Any] | None:
    if text is None:
        return None
    try:
        conf = orjson.loads(text)
    except orjson.JSONDecodeError as e:
        raise ConfError(f"--conf is not valid JSON: {e}") from None
    if not isinstance(conf, dict):
        raise ConfError("--conf must be a JSON object")
    return conf


