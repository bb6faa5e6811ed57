"""Checks of a job submission beyond its kind's own parameter model, made before it is queued, so a
job that is bound to fail (an unknown parser, conf key or camera) or that cannot be stored (an
integer JSON cannot carry, parameters over ``Settings.max_job_params_bytes``) is refused with 422 or
413 at once instead of failing later in a worker (issue 12, item 5; docs/limits.md).

Parameters are recognised by name, as every built-in kind names them: ``parser`` (a registry name),
``conf`` (that parser's conf) and ``camera`` (one of its cameras). Without ``parser`` the parser is
the one detected on the trajectory inputs (:data:`TRAJECTORY_INPUTS`), as the job itself would.

:func:`submit_checked` is the one checked way in: ``POST /api/jobs`` (``api/job_submit.py``) and the
viewer's panels (``viewer/panel_jobs.py``) both submit through it, so a job from a tab meets the same
checks and the same per-user queue cap as one from the API.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import orjson

from odoviz_server.errors import ConfError, LimitError, QueueFullError
from odoviz_server.jobs.kinds import plain_params, resolve_inputs
from odoviz_server.model.parser_base import Parser

if TYPE_CHECKING:
    from odoviz_server.jobs.job_store import JobRecord
    from odoviz_server.jobs.runner import JobRunner

#: The queue count and the submission hold it together, so concurrent submissions (API requests and
#: viewer tabs alike) cannot overshoot ``Settings.max_queued_jobs``.
_SUBMIT_LOCK = threading.Lock()

#: Inputs that name a trajectory file (the others are weights, descriptors, ground truths, models).
TRAJECTORY_INPUTS = ("trajectory", "reference", "other")


class ParserLookup(Protocol):
    """The registry's parser lookup (a protocol: the registry sits above the job framework)."""

    def parser(self, name: str) -> type[Parser]: ...

    def detect(self, path: Path) -> type[Parser]: ...


def params_json(params: Mapping[str, Any], max_bytes: int) -> bytes:
    """``params`` as the job store writes them (JSON bytes), when they fit.

    Raises:
        ConfError: a value JSON cannot hold as the store writes it (an integer outside 64 bits).
        LimitError: more than ``max_bytes`` bytes of JSON (``Settings.max_job_params_bytes``).
    """
    try:
        encoded = orjson.dumps(params, option=orjson.OPT_SERIALIZE_NUMPY)
    except orjson.JSONEncodeError as e:
        reason = "an integer outside the 64-bit range" if "64-bit" in str(e) else str(e)
        raise ConfError(f"params: cannot be stored: {reason} (integers must lie in [-2^63, 2^64))") from None
    if len(encoded) > max_bytes:
        raise LimitError(f"job params ({len(encoded)} bytes of JSON)", max_bytes, "max_job_params_bytes",
                         "ODOVIZ_MAX_JOB_PARAMS_BYTES")
    return encoded


def check_parser_params(kind: str, params: Any, inputs: Mapping[str, str], parsers: ParserLookup) -> None:
    """Refuse parameters that name a parser, conf key or camera the job could not use.

    Args:
        kind: the submitted kind (named in the errors).
        params: the parsed parameters (a pydantic model; attributes ``parser``, ``conf``, ``camera``
            are looked at when present).
        inputs: input name -> absolute path inside the data root (as resolved for the job).
        parsers: the registry.
    Raises:
        UnknownParserError (422): an unknown ``parser``, or no parser recognises a trajectory input.
        ConfError (422): an unknown or mistyped ``conf`` key, or a ``camera`` the parser does not have.
    """
    name, conf, camera = (getattr(params, key, None) for key in ("parser", "conf", "camera"))
    if name is None and conf is None and camera is None:
        return
    if name is not None:
        chosen = [parsers.parser(str(name))]
    else:
        chosen = [parsers.detect(Path(path)) for key, path in sorted(inputs.items())
                  if key.startswith(TRAJECTORY_INPUTS)]
    for parser in dict.fromkeys(chosen):
        if isinstance(conf, Mapping):
            try:
                parser.resolve_conf(conf)
            except ConfError as e:
                raise ConfError(f"job kind {kind!r}: params.conf: {e.message}") from None
        if camera is not None and parser.cameras and camera not in parser.cameras:
            raise ConfError(f"job kind {kind!r}: params.camera: parser {parser.name!r} has no camera {camera!r} "
                            f"(cameras: {', '.join(parser.cameras)})")


def submit_checked(runner: JobRunner, parsers: ParserLookup | None, kind: str, params: Mapping[str, Any],
                   inputs: Mapping[str, str] | Sequence[str], submitted_by: str | None) -> JobRecord:
    """Check a submission, then ``runner.submit`` it; the queued record.

    In order: the kind and its parameters (as the runner checks them), parameters JSON can store and
    no larger than ``Settings.max_job_params_bytes``, the inputs, the ``parser``/``conf``/``camera``
    parameters (skipped when ``parsers`` is None), then the submitter's queue: at most
    ``Settings.max_queued_jobs`` queued jobs per user (one shared bucket without accounts).

    Raises:
        ConfError / UnknownParserError (422), LimitError (413), QueueFullError (429), and whatever
        :meth:`JobRunner.submit` raises.
    """
    settings = runner.settings
    job = runner.kind(kind)
    raw = plain_params(dict(params))
    params_json(raw, settings.max_job_params_bytes)
    parsed = job.parse_params(raw)
    _, absolute = resolve_inputs(job, inputs, settings.data_root)
    if parsers is not None:
        check_parser_params(kind, parsed, absolute, parsers)
    with _SUBMIT_LOCK:
        queued = sum(1 for r in runner.list(("queued",), limit=1_000_000) if r.submitted_by == submitted_by)
        if queued >= settings.max_queued_jobs:
            who = f"user {submitted_by!r}" if submitted_by else "the server (no accounts: one shared queue)"
            raise QueueFullError(f"a new job ({queued} already queued for {who})", settings.max_queued_jobs,
                                 "max_queued_jobs", "ODOVIZ_MAX_QUEUED_JOBS", "queued jobs")
        return runner.submit(kind, params, inputs, submitted_by)
