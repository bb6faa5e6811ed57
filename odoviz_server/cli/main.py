"""The ``odoviz`` command line: serve, parsers, info, parse, demo; the curation commands sample,
match and locations live in ``curation_commands.py``, the jobs commands in ``job_commands.py``.

Errors print one line and exit non-zero (2 for bad input, 1 for a bug); ``--debug`` shows the
traceback. This is the only place where exceptions become exit codes.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import orjson

from odoviz_server import __version__
from odoviz_server.cli.common import (
    ProgressBar,
    make_store,
    open_file,
    out_path,
    registry_from_args,
    settings_from_args,
)
from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.io.atomic import write_atomic
from odoviz_server.model.thresholds import threshold_text

EXIT_BAD_INPUT = 2
EXIT_BUG = 1
GIL_SWITCH_INTERVAL_S = 0.001  # see cmd_serve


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
    serve.add_argument("--auth", choices=("auto", "none", "password"), default=None,
                       help="accounts (docs/auth.md); default $ODOVIZ_AUTH or auto: password once a user exists, "
                            "none on loopback without users")
    serve.add_argument("--force-no-auth", action="store_true", default=None,
                       help="allow --auth none on a non-loopback --host (a trusted network only)")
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
            p.add_argument("--out", type=out_path, default=None, help="write here instead of stdout")
            p.add_argument("--fields", default=None, help="comma-separated pose fields (default: all)")
        else:
            p.add_argument("--json", action="store_true", help="print JSON")
        p.set_defaults(command=func)

    demo = sub.add_parser("demo", parents=[common], help="write the demo data root into DIR")
    demo.add_argument("dir", type=Path)
    demo.set_defaults(command=cmd_demo)
    from odoviz_server.cli.curation_commands import add_curation_commands  # it imports this module's helpers

    add_curation_commands(sub, common)
    from odoviz_server.cli.job_commands import add_jobs_commands

    add_jobs_commands(sub, common)
    from odoviz_server.cli.users_commands import add_users_commands

    add_users_commands(sub, common)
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
    from odoviz_server.auth import mode_for_settings

    settings = settings_from_args(args, data_root=args.data)
    chosen = {k: getattr(args, k) for k in ("auth", "force_no_auth") if getattr(args, k) is not None}
    settings = settings.model_copy(update=chosen)
    auth = mode_for_settings(settings)  # refuses auth none on a non-loopback host before anything starts
    demo = None
    if args.data is None:
        from odoviz_server.cli.demo_serve import DemoServing  # text files now, images in the background

        demo = DemoServing(settings)
        settings = demo.settings
    elif not args.data.is_dir():
        raise ConfError(f"--data {args.data}: not a directory")
    app = create_app(settings)
    if demo is not None:
        demo.attach(app)
    print(f"odoviz-server {__version__}: serving {settings.data_root}", file=sys.stderr)
    print(f"open http://{settings.host}:{settings.port}/  (API docs: /docs)", file=sys.stderr)
    print(f"3D viewer: http://{settings.host}:{settings.port}/viewer/", file=sys.stderr)
    print("accounts: " + ("on (log in; `odoviz users` manages them)" if auth == "password"
                          else "off (auth none: anyone reaching the port is trusted)"), file=sys.stderr)
    # Threads that do file I/O (listings, loads, image decoding) wait for the GIL after each system
    # call while the event loop runs; 1 ms instead of 5 lets them in sooner (docs/deploy.md, Figures).
    previous = sys.getswitchinterval()
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    try:
        # uvicorn believes X-Forwarded-Proto/-For only from the same proxies as the session cookie's Secure flag.
        uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning", ws_max_size=64 * 2**20,
                    forwarded_allow_ips=settings.trusted_proxies)
    finally:
        sys.setswitchinterval(previous)  # a caller's process (a test) keeps its own
    return 0


def cmd_parsers(args: argparse.Namespace) -> int:
    registry = registry_from_args(args)
    infos = [cls.info(registry.parser_plugin(name)) for name, cls in sorted(registry.parsers.items())]
    if args.json:
        from dataclasses import asdict

        sys.stdout.write(orjson.dumps([asdict(i) for i in infos], option=orjson.OPT_INDENT_2).decode() + "\n")
        return 0
    # Every column as wide as its longest cell, so long names and datasets keep the columns in line.
    rows = [(i.name, i.dataset, f"sample {i.default_sampling['every_m']:g} m / "
             f"{threshold_text(i.default_sampling.get('every_deg'), 'inf')} deg", i.description) for i in infos]
    widths = [max((len(r[k]) for r in rows), default=0) for k in range(3)]
    for name, dataset, sampling, description in rows:
        print(f"{name:<{widths[0]}}  {dataset:<{widths[1]}}  {sampling:<{widths[2]}}  {description}")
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
    from odoviz_server.model.columns import pose_columns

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

    bar = ProgressBar("demo data", lines=True)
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
            "duration_s", "path_length_3d_m", "path_length_ground_m", "ground_plane", "bbox_min_m", "bbox_max_m", "frame", "origin_lla", "cameras",
            "has_gps", "point_cloud_points", "notes")
    width = max(len(k) for k in keys)
    return [f"{k:<{width}}  {fmt(summary[k])}" for k in keys if k in summary]


def _open(args: argparse.Namespace) -> Any:
    return open_file(args, make_store(args), args.file)
