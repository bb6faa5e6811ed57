"""The curation commands of the ``odoviz`` CLI: ``sample``, ``match`` and ``locations``.

They call the same pure functions as the API (sampling, matching, locations) and write the export
records of ``exports.py`` (docs/exports.md). Numbers are parsed here rather than by argparse, so a bad
value is one ConfError line with exit code 2 (see ``cli.main``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from odoviz_server.cli.common import ProgressBar, make_store, open_file, out_path
from odoviz_server.errors import ConfError
from odoviz_server.model.thresholds import threshold_text

#: CLI option -> MatchParams key (Eq. 3.1).
MATCH_OPTIONS = {"alpha": "alpha", "beta": "beta", "tau_loss": "tau_loss", "tau_beta_d_m": "tau_beta_d_m",
                 "tau_beta_theta_deg": "tau_beta_theta_deg", "radius_m": "radius_m"}
#: --format of sample and match (text_exports.FORMATS; written out so --help imports no numpy).
POSE_FORMATS = ("json", "tum", "kitti", "csv")


def add_curation_commands(sub: Any, common: argparse.ArgumentParser) -> None:
    """``sample``, ``match`` and ``locations``. Numbers are parsed by the commands (not argparse) so a
    bad value is one ConfError line with exit code 2."""
    sample = sub.add_parser("sample", parents=[common], help="adaptively sample a file; write the sampled poses")
    sample.add_argument("file", type=Path)
    _add_load_options(sample)
    _add_sampling_options(sample)
    _add_format_option(sample, POSE_FORMATS)
    sample.set_defaults(command=cmd_sample)

    match = sub.add_parser("match", parents=[common],
                           help="match QUERY's sampled poses in the REF traversals; write the correspondences")
    match.add_argument("query", type=Path, metavar="QUERY", help="the query traversal: its sampled poses are the queries")
    match.add_argument("refs", type=Path, nargs="+", metavar="REF",
                       help="the reference traversals: each query's match is searched in each of them")
    _add_load_options(match)
    _add_sampling_options(match)
    match.add_argument("--all", action="store_true", help="use every valid pose of QUERY (no sampling)")
    _add_match_options(match)
    _add_format_option(match, POSE_FORMATS)
    match.set_defaults(command=cmd_match)

    loc = sub.add_parser("locations", parents=[common],
                         help="dense-match, discretise into locations and classes; write the location classes")
    loc.add_argument("ref", type=Path, help="the reference traversal")
    loc.add_argument("others", type=Path, nargs="+", metavar="OTHER", help="traversals matched to it")
    _add_load_options(loc)
    loc.add_argument("--d-loc", default="1", metavar="M", help="new location after more than M metres (default 1)")
    loc.add_argument("--theta-loc", default="15", metavar="D",
                     help="... or more than D degrees of heading change (default 15; inf = never)")
    loc.add_argument("--g-plus", default="10", metavar="N", help="consecutive locations per class (default 10)")
    loc.add_argument("--g-minus", default="5", metavar="N",
                     help="classes within N of each other are not negatives for each other (default 5)")
    _add_match_options(loc)
    _add_format_option(loc, ("json", "csv"))
    loc.set_defaults(command=cmd_locations)


def _add_load_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--parser", default=None, help="parser name for every file (default: detect each)")
    p.add_argument("--conf", default=None, help="parser conf as JSON, for every file")
    p.add_argument("--base", type=Path, default=None,
                   help="write paths relative to this folder (the data root) where inside it (default: absolute)")
    p.add_argument("--out", type=out_path, required=True,
                   help="export file to write (other files of a TUM/KITTI export are named after it)")


def _add_format_option(p: argparse.ArgumentParser, formats: tuple[str, ...]) -> None:
    p.add_argument("--format", default="json", choices=formats,
                   help="json (the record, default), " + ", ".join(f for f in formats if f != "json")
                   + " (docs/exports.md)")


def _add_sampling_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--every-m", default=None, metavar="M", help="keep a pose every M metres (default: the parser's)")
    p.add_argument("--every-deg", default=None, metavar="D",
                   help="... or after more than D degrees of heading change; inf = uniform (default: the parser's)")


def _add_match_options(p: argparse.ArgumentParser) -> None:
    for option in MATCH_OPTIONS:
        p.add_argument(f"--{option.replace('_', '-')}", dest=option, default=None, metavar="X",
                       help=f"Eq. 3.1 {option} (default: the original matcher's)")
    p.add_argument("--camera", default=None, help="camera whose images are exported (default: each file's first)")


def cmd_sample(args: argparse.Namespace) -> int:
    from odoviz_server.curation import pipelines as curation

    trav = _open_traversal(args, make_store(args), args.file)
    sampled = _sample(trav, args)
    written = _write(args, curation.sampled_export(trav, sampled, _base(args)), [trav])
    print(f"{args.file}: kept {len(sampled.indices)} of {len(trav.trajectory)} poses "
          f"(every {sampled.every_m:g} m / {threshold_text(sampled.every_deg, 'inf')} deg) -> {_names(written)}")
    return 0


def cmd_match(args: argparse.Namespace) -> int:
    import numpy as np

    from odoviz_server.curation import pipelines as curation

    params = _match_params(args)
    store = make_store(args)
    reference = _open_traversal(args, store, args.query)
    targets = [_open_traversal(args, store, p) for p in args.refs]
    if args.all:
        queries, sampling = np.flatnonzero(reference.trajectory.valid), {"all": True}
    else:
        sampled = _sample(reference, args)
        queries, sampling = sampled.indices, sampled.settings
    bar = ProgressBar("match")
    matches = curation.match(reference, queries, targets, params, bar)
    bar.done(f"{len(queries)} queries x {len(targets)} traversals")
    record = curation.correspondences_export(reference, targets, matches, sampling, params, args.camera, _base(args))
    written = _write(args, record, [reference, *targets])
    for path, m in zip(args.refs, matches, strict=True):
        print(f"{path}: {int(m.matched.sum())} of {len(queries)} queries matched")
    print(f"wrote correspondences to {_names(written)}", file=sys.stderr)
    return 0


def cmd_locations(args: argparse.Namespace) -> int:
    from odoviz_server.curation import pipelines as curation

    params = _match_params(args)
    store = make_store(args)
    reference = _open_traversal(args, store, args.ref)
    targets = [_open_traversal(args, store, p) for p in args.others]
    bar = ProgressBar("dense match")
    result = curation.locations(
        reference, targets, d_loc_m=_number("--d-loc", args.d_loc), theta_loc_deg=_number("--theta-loc", args.theta_loc),
        g_plus=_integer("--g-plus", args.g_plus), g_minus=_integer("--g-minus", args.g_minus), params=params,
        camera=args.camera, base=_base(args), progress=bar)
    bar.done(f"{len(reference.trajectory)} reference poses x {len(targets)} traversals")
    written = _write(args, result.record, [reference, *targets])
    classes = result.classes
    print(f"{args.ref}: {classes.n_locations} locations in {len(classes)} classes, {int(classes.sizes().sum())} items")
    for path, m in zip(args.others, result.matches, strict=True):
        print(f"{path}: {int(m.matched.sum())} of {len(m.queries)} reference poses matched")
    print(f"wrote location classes to {_names(written)}", file=sys.stderr)
    return 0


def _write(args: argparse.Namespace, record: dict[str, Any], traversals: list[Any]) -> list[Path]:
    """Write ``record`` to --out in --format (TUM/KITTI may add files named after --out)."""
    from odoviz_server.curation.text_exports import write_export_files

    return write_export_files(args.out, record, traversals, args.format)


def _names(paths: list[Path]) -> str:
    return ", ".join(str(p) for p in paths)


def _open_traversal(args: argparse.Namespace, store: Any, path: Path) -> Any:
    """Load ``path`` as an exports.Traversal."""
    from odoviz_server.curation.exports import Traversal

    return Traversal.of(open_file(args, store, path))


def _sample(trav: Any, args: argparse.Namespace) -> Any:
    """Adaptive sampling with --every-m/--every-deg, each defaulting to the parser's default_sampling."""
    from odoviz_server.curation import pipelines as curation
    every_m = None if args.every_m is None else _number("--every-m", args.every_m)
    every_deg = None if args.every_deg is None else _number("--every-deg", args.every_deg)
    return curation.sample(trav, every_m, every_deg)


def _match_params(args: argparse.Namespace) -> Any:
    from odoviz_server.curation.matching import MatchParams

    given = {key: _number(f"--{opt.replace('_', '-')}", getattr(args, opt))
             for opt, key in MATCH_OPTIONS.items() if getattr(args, opt) is not None}
    return MatchParams.from_dict(given)


def _base(args: argparse.Namespace) -> Path | None:
    if args.base is not None and not args.base.is_dir():
        raise ConfError(f"--base {args.base}: not a directory")
    return args.base


def _number(option: str, text: str) -> float:
    """``text`` as a float (``inf`` allowed); ConfError naming ``option`` otherwise. Ranges are
    checked where the value is used."""
    try:
        return float(text)
    except ValueError:
        raise ConfError(f"{option} must be a number, got {text!r}") from None


def _integer(option: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise ConfError(f"{option} must be an integer, got {text!r}") from None
