"""The ``odoviz`` command line: serve, parsers, info, parse, demo; the curation commands sample,
match and locations live in ``cli_curation.py``.

Errors print one line and exit non-zero (2 for bad input, 1 for a bug); ``--debug`` shows the
traceback. This is the only place where exceptions become exit codes.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

import orjson

from odoviz_server import __version__
from odoviz_server.atomic import write_atomic
from odoviz_server.errors import ConfError, OdovizError

EXIT_BAD_INPUT = 2
EXIT_BUG = 1


class ProgressBar:
    """A one-line progress bar on a terminal stream; silent when the stream is not a terminal,
    except for a final line, so logs and pipes stay clean."""

    def __init__(self, label: str, stream: TextIO = sys.stderr, width: int = 30) -> None:
        self.label, self.stream, self.width = label, stream, width
        self.interactive = stream.isatty()
        self.started = time.perf_counter()
        self._last = -1.0

    def __call__(self, fraction: float, message: str = "") -> None:
        fraction = min(max(fraction, 0.0), 1.0)
        if not self.interactive or (fraction - self._last < 0.01 and fraction < 1.0):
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


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``odoviz`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        result = args.command(args)
        return int(result or 0)
    except OdovizError as e:
        if args.debug:
            raise
        print(f"odoviz: error: {e.message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("odoviz: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # a bug: still one line, unless asked for the traceback
        if args.debug:
            raise
        print(f"odoviz: internal error: {type(e).__name__}: {e} (run with --debug for the traceback)",
              file=sys.stderr)
        return EXIT_BUG


def build_parser() -> argparse.ArgumentParser:
    top = argparse.ArgumentParser(prog="odoviz", description="Browse, inspect and curate dataset trajectories.")
    top.add_argument("--version", action="version", version=f"odoviz-server {__version__}")
    add_common_options(top, defaults={"debug": False, "plugins_dir": [], "state_dir": None})
    top.set_defaults(command=lambda args: top.print_help())
    common = argparse.ArgumentParser(add_help=False)
    # SUPPRESS: a subcommand's unset copy must not overwrite a value given before the command.
    add_common_options(common, defaults={k: argparse.SUPPRESS for k in ("debug", "plugins_dir", "state_dir")})
    sub = top.add_subparsers(title="commands")

    serve = sub.add_parser("serve", parents=[common], help="start the web server")
    serve.add_argument("--data", type=Path, default=None,
                       help="data root to serve (default: the embedded demo, generated once)")
    serve.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="port (default 8000)")
    serve.set_defaults(command=cmd_serve)

    plist = sub.add_parser("parsers", parents=[common], help="list the registered parsers")
    plist.add_argument("--json", action="store_true", help="print JSON instead of a table")
    plist.set_defaults(command=cmd_parsers)

    for name, func, text in (("info", cmd_info, "print a file's summary"),
                             ("parse", cmd_parse, "parse a file into columnar pose JSON")):
        p = sub.add_parser(name, parents=[common], help=text)
        p.add_argument("file", type=Path)
        p.add_argument("--parser", default=None, help="parser name (default: detect)")
        p.add_argument("--conf", default=None, help='parser conf as JSON, e.g. \'{"camera": "stereo_left"}\'')
        if name == "parse":
            p.add_argument("--out", type=Path, default=None, help="write here instead of stdout")
            p.add_argument("--fields", default=None, help="comma-separated pose fields (default: all)")
        else:
            p.add_argument("--json", action="store_true", help="print JSON")
        p.set_defaults(command=func)

    demo = sub.add_parser("demo", parents=[common], help="write the demo data root into DIR")
    demo.add_argument("dir", type=Path)
    demo.set_defaults(command=cmd_demo)
    from odoviz_server.cli_curation import add_curation_commands  # it imports this module's helpers

    add_curation_commands(sub, common)
    from odoviz_server.cli_jobs import add_jobs_commands

    add_jobs_commands(sub, common)
    return top


def add_common_options(parser: argparse.ArgumentParser, defaults: dict[str, Any]) -> None:
    """Options accepted before or after any command."""
    parser.add_argument("--debug", action="store_true", default=defaults["debug"], help="show tracebacks")
    parser.add_argument("--plugins-dir", action="append", type=Path, default=defaults["plugins_dir"],
                        help="also load every *.py in this folder as a plugin (repeatable)")
    parser.add_argument("--state-dir", type=Path, default=defaults["state_dir"],
                        help="cache and demo folder (default: $ODOVIZ_STATE_DIR or ~/.cache/odoviz-server)")


# -- commands ----------------------------------------------------------------------------------

def cmd_serve(args: argparse.Namespace) -> int:
    import uvicorn

    from odoviz_server.app import create_app

    settings = _settings(args, data_root=args.data)
    if args.data is None:
        from odoviz_server.demo import default_demo_dir, generate

        bar = ProgressBar("demo data")
        root = generate(default_demo_dir(settings.state_dir), bar)
        bar.done(f"ready at {root}")
        settings = settings.model_copy(update={"data_root": root})
    elif not args.data.is_dir():
        raise ConfError(f"--data {args.data}: not a directory")
    app = create_app(settings)
    print(f"odoviz-server {__version__}: serving {settings.data_root}", file=sys.stderr)
    print(f"open http://{settings.host}:{settings.port}/  (API docs: /docs)", file=sys.stderr)
    print(f"3D viewer: http://{settings.host}:{settings.port}/viewer/", file=sys.stderr)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning", ws_max_size=64 * 2**20)
    return 0


def cmd_parsers(args: argparse.Namespace) -> int:
    registry = _registry(args)
    infos = [cls.info(registry.parser_plugin(name)) for name, cls in sorted(registry.parsers.items())]
    if args.json:
        from dataclasses import asdict

        sys.stdout.write(orjson.dumps([asdict(i) for i in infos], option=orjson.OPT_INDENT_2).decode() + "\n")
        return 0
    width = max(len(i.name) for i in infos) if infos else 4
    for i in infos:
        sampling = i.default_sampling
        deg = "inf" if sampling.get("every_deg") is None else f"{sampling['every_deg']:g}"
        print(f"{i.name:<{width}}  {i.dataset:<16} sample {sampling['every_m']:g} m / {deg} deg  {i.description}")
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    loaded = _open(args)
    summary = loaded.summary
    if args.json:
        sys.stdout.write(orjson.dumps(summary, option=orjson.OPT_INDENT_2 | orjson.OPT_SERIALIZE_NUMPY).decode() + "\n")
        return 0
    for line in format_summary(summary):
        print(line)
    return 0


def cmd_parse(args: argparse.Namespace) -> int:
    from odoviz_server.columns import pose_columns

    loaded = _open(args)
    fields = [f.strip() for f in args.fields.split(",") if f.strip()] if args.fields else None
    payload = {"summary": loaded.summary, "poses": pose_columns(loaded.trajectory, fields)}
    data = orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
    if args.out is None:
        sys.stdout.buffer.write(data + b"\n")
    else:
        write_atomic(args.out, data)
        print(f"wrote {len(loaded.trajectory)} poses to {args.out}", file=sys.stderr)
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from odoviz_server.demo import generate

    bar = ProgressBar("demo data")
    root = generate(args.dir, bar)
    bar.done(f"written to {root}")
    return 0


# -- helpers -------------------------------------------------------------------------------------

def format_summary(summary: dict[str, Any]) -> list[str]:
    """Human-readable lines of a trajectory summary."""
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        if isinstance(v, list) and v and isinstance(v[0], float):
            return "[" + ", ".join(f"{x:.2f}" for x in v) + "]"
        return str(v)

    keys = ("parser", "dataset", "poses", "valid_poses", "pose_source", "time_start_s", "time_end_s",
            "duration_s", "path_length_m", "bbox_min_m", "bbox_max_m", "frame", "origin_lla", "cameras",
            "has_gps", "point_cloud_points", "notes")
    width = max(len(k) for k in keys)
    return [f"{k:<{width}}  {fmt(summary[k])}" for k in keys if k in summary]


def _settings(args: argparse.Namespace, data_root: Path | None = None) -> Any:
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


def _registry(args: argparse.Namespace) -> Any:
    from odoviz_server.registry import build_registry

    return build_registry(args.plugins_dir)


def make_store(args: argparse.Namespace) -> Any:
    """A trajectory store on the state dir's cache, with the command's plugins."""
    from odoviz_server.store import TrajectoryStore

    return TrajectoryStore(_registry(args), Path(_settings(args).state_dir) / "cache")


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


def _open(args: argparse.Namespace) -> Any:
    return open_file(args, make_store(args), args.file)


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



if __name__ == "__main__":
    sys.exit(main())
