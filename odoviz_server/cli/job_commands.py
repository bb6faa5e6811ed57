"""``odoviz jobs``: kinds, submit, list, show, cancel, delete (docs/jobs.md).

Two modes. Without ``--server`` the command works on the state folder's job database directly:
``submit`` runs the job in this process's worker pool and waits for it (a progress bar; Ctrl-C
cancels), while ``list``, ``show`` and ``cancel`` also see and cancel jobs of a server running on the
same state folder. With ``--server URL`` every command goes to that server's HTTP API, and ``submit``
returns at once unless ``--wait``.
"""

from __future__ import annotations

import argparse
import os
import re
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import orjson

from odoviz_server.cli.common import ProgressBar, settings_from_args
from odoviz_server.errors import ConfError, OdovizError

EXIT_JOB_NOT_SUCCEEDED = 1
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def add_jobs_commands(sub: Any, common: argparse.ArgumentParser) -> None:
    """The ``jobs`` command and its subcommands."""
    where = argparse.ArgumentParser(add_help=False)
    where.add_argument("--data", type=Path, default=None, help="data root the inputs are in (default: $ODOVIZ_DATA or .)")
    where.add_argument("--server", default=None, metavar="URL",
                       help="use the HTTP API of a running server, e.g. http://127.0.0.1:8000")
    where.add_argument("--token", default=None,
                       help="with --server: API token sent as 'Authorization: Bearer' (default: $ODOVIZ_TOKEN; "
                            "make one with `odoviz users token NAME`)")
    where.add_argument("--json", action="store_true", help="print JSON")
    jobs = sub.add_parser("jobs", parents=[common], help="compute jobs: kinds, submit, list, show, cancel, delete")
    jobs.set_defaults(command=lambda args: jobs.print_help())
    jsub = jobs.add_subparsers(title="job commands")
    jsub.add_parser("kinds", parents=[common, where], help="list the job kinds").set_defaults(command=cmd_kinds)
    submit = jsub.add_parser("submit", parents=[common, where], help="submit a job (locally: run it and wait)")
    submit.add_argument("kind")
    submit.add_argument("--param", action="append", default=[], metavar="KEY=VALUE",
                        help="a parameter; VALUE is read as JSON when it parses, else as text (repeatable)")
    submit.add_argument("--input", action="append", default=[], metavar="[NAME=]PATH",
                        help="an input path relative to the data root, by name or in declared order (repeatable)")
    submit.add_argument("--wait", action="store_true", help="with --server: wait, showing progress")
    submit.set_defaults(command=cmd_submit)
    listing = jsub.add_parser("list", parents=[common, where], help="list jobs, newest first")
    listing.add_argument("--status", action="append", default=[], help="only jobs in this state (repeatable)")
    listing.add_argument("--kind", default=None)
    listing.add_argument("--limit", type=int, default=50)
    listing.set_defaults(command=cmd_list)
    for name, func, text in (("show", cmd_show, "one job's record"), ("cancel", cmd_cancel, "cancel a job"),
                             ("delete", cmd_delete, "forget a finished job and its files")):
        p = jsub.add_parser(name, parents=[common, where], help=text)
        p.add_argument("id")
        p.set_defaults(command=func)


# -- back ends ---------------------------------------------------------------------------------

class LocalJobs:
    """The job runner on this state folder, in this process."""

    remote = False

    def __init__(self, args: argparse.Namespace) -> None:
        from odoviz_server.jobs import JobRunner
        from odoviz_server.registry import build_registry

        settings = settings_from_args(args, data_root=args.data)
        if not settings.data_root.is_dir():
            raise ConfError(f"--data {settings.data_root}: not a directory")
        self.data_root = settings.data_root
        registry = build_registry(settings.plugin_dirs)
        self.runner = JobRunner(settings, registry.job_kinds.values(), registry_factory=build_registry)

    def kinds(self) -> list[dict[str, Any]]:
        return self.runner.kinds()

    def submit(self, kind: str, params: dict[str, Any], inputs: dict[str, str] | list[str]) -> dict[str, Any]:
        return self.runner.submit(kind, params, inputs).to_dict()

    def list(self, status: Sequence[str], kind: str | None, limit: int) -> list[dict[str, Any]]:
        return [r.to_dict() for r in self.runner.list(status, kind, limit)]

    def get(self, job_id: str) -> dict[str, Any]:
        return self.runner.get(job_id).to_dict()

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self.runner.cancel(job_id).to_dict()

    def delete(self, job_id: str) -> None:
        self.runner.delete(job_id)

    def close(self) -> None:
        self.runner.stop()


class HttpJobs:
    """The same calls over a server's ``/api/jobs``."""

    remote = True

    def __init__(self, url: str, timeout_s: float = 30.0, token: str | None = None) -> None:
        self.base, self.timeout_s, self.token = url.rstrip("/"), timeout_s, token

    def kinds(self) -> list[dict[str, Any]]:
        return self._call("GET", "/api/jobs/kinds")

    def submit(self, kind: str, params: dict[str, Any], inputs: dict[str, str] | list[str]) -> dict[str, Any]:
        return self._call("POST", "/api/jobs", {"kind": kind, "params": params, "inputs": inputs})

    def list(self, status: Sequence[str], kind: str | None, limit: int) -> list[dict[str, Any]]:
        query = [("status", s) for s in status] + ([("kind", kind)] if kind else []) + [("limit", str(limit))]
        return self._call("GET", "/api/jobs?" + urllib.parse.urlencode(query))

    def get(self, job_id: str) -> dict[str, Any]:
        return self._call("GET", f"/api/jobs/{urllib.parse.quote(job_id)}")

    def cancel(self, job_id: str) -> dict[str, Any]:
        return self._call("POST", f"/api/jobs/{urllib.parse.quote(job_id)}/cancel")

    def delete(self, job_id: str) -> None:
        self._call("DELETE", f"/api/jobs/{urllib.parse.quote(job_id)}")

    def close(self) -> None:
        pass

    def _call(self, method: str, path: str, body: Any = None) -> Any:
        data = None if body is None else orjson.dumps(body)
        headers = {"Content-Type": "application/json"}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        request = urllib.request.Request(self.base + path, data=data, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=self.timeout_s) as answer:  # noqa: S310 (user's URL)
                body = answer.read()
                return orjson.loads(body) if body else None  # 204 has no body
        except urllib.error.HTTPError as e:
            try:
                message = orjson.loads(e.read()).get("message", e.reason)
            except orjson.JSONDecodeError:
                message = e.reason
            raise OdovizError(f"server answered {e.code}: {message}") from None
        except (urllib.error.URLError, OSError) as e:
            raise OdovizError(f"cannot reach the server at {self.base}: {getattr(e, 'reason', e)}") from None


def backend(args: argparse.Namespace) -> LocalJobs | HttpJobs:
    if not args.server:
        return LocalJobs(args)
    # The client's own credential, not a server setting: read here rather than by settings_from_env.
    return HttpJobs(args.server, token=args.token or os.environ.get("ODOVIZ_TOKEN") or None)


def _with_backend(func: Callable[[argparse.Namespace, Any], int]) -> Callable[[argparse.Namespace], int]:
    def command(args: argparse.Namespace) -> int:
        jobs = backend(args)
        try:
            return func(args, jobs)
        finally:
            jobs.close()
    return command


# -- commands ----------------------------------------------------------------------------------

@_with_backend
def cmd_kinds(args: argparse.Namespace, jobs: Any) -> int:
    kinds = jobs.kinds()
    if args.json:
        return _print_json(kinds)
    width = max((len(k["name"]) for k in kinds), default=4)
    for k in kinds:
        inputs = " ".join(i["name"] + ("" if i["required"] else "?") for i in k["inputs"]) or "-"
        params = ", ".join(k["params_schema"].get("properties", {})) or "-"
        print(f"{k['name']:<{width}}  inputs: {inputs:<16} params: {params}\n{'':<{width}}  {k['description']}")
        if k.get("requires_extra"):
            state = "installed" if k.get("available") else "NOT installed: pip install 'odoviz-server[{}]'"
            print(f"{'':<{width}}  needs the extra odoviz-server[{k['requires_extra']}] "
                  f"({state.format(k['requires_extra'])})")
    return 0


@_with_backend
def cmd_submit(args: argparse.Namespace, jobs: Any) -> int:
    params = parse_params(args.param)
    inputs = parse_inputs(args.input, None if jobs.remote else jobs.data_root)
    record = jobs.submit(args.kind, params, inputs)
    print(f"job {record['id']} ({record['kind']}) {record['status']}", file=sys.stderr)
    if jobs.remote and not args.wait:
        if args.json:
            return _print_json(record)
        print(record["id"])
        return 0
    record = follow(jobs, record)
    if args.json:
        _print_json(record)
    elif record["status"] == "succeeded":
        _print_json(record["summary"])
    if record["status"] != "succeeded":
        print(f"odoviz: job {record['id']} {record['status']}: {record['error']}", file=sys.stderr)
        for line in record["log_tail"][-10:]:
            print(f"  | {line}", file=sys.stderr)
        return EXIT_JOB_NOT_SUCCEEDED
    return 0


def follow(jobs: Any, record: dict[str, Any], poll_s: float = 0.1) -> dict[str, Any]:
    """Poll until the job is final, drawing a progress bar; the first Ctrl-C cancels the job."""
    bar = ProgressBar(f"{record['kind']} {record['id'][:8]}")
    cancelling = False
    while record["status"] not in FINAL:
        try:
            bar(record["progress"], record["message"])
            time.sleep(poll_s)
            record = jobs.get(record["id"])
        except KeyboardInterrupt:
            if cancelling:
                raise  # a second Ctrl-C: stop waiting (a local job becomes interrupted)
            cancelling = True
            print("\ncancelling (Ctrl-C again to stop waiting)", file=sys.stderr)
            record = jobs.cancel(record["id"])
    bar.done(record["status"])
    return record


@_with_backend
def cmd_list(args: argparse.Namespace, jobs: Any) -> int:
    records = jobs.list(args.status, args.kind, args.limit)
    if args.json:
        return _print_json(records)
    for r in records:
        note = r["error"] if r["status"] in ("failed", "cancelled", "interrupted") else r["message"]
        print(f"{r['id']}  {r['kind']:<10} {r['status']:<11} {r['progress'] * 100:5.1f}%  "
              f"{(r['created_at'] or '')[:19]}  {where_ran(r):<28} {note or ''}")
    return 0


def where_ran(record: dict[str, Any]) -> str:
    """``executor@node`` of a record (``ray@10.0.0.7 (gpu1)``, ``local@server``; ``-`` before it started)."""
    executor, node = record.get("executor"), record.get("node")
    return f"{executor or '-'}@{node}" if node else (executor or "-")


@_with_backend
def cmd_show(args: argparse.Namespace, jobs: Any) -> int:
    record = jobs.get(args.id)
    if args.json:
        return _print_json(record)
    for key in ("id", "kind", "status", "progress", "message", "params", "inputs", "created_at", "started_at",
                "finished_at", "elapsed_s", "result_path", "summary", "error", "executor", "node"):
        value = record.get(key)
        print(f"{key:<12} {orjson.dumps(value).decode() if isinstance(value, dict | list) else value}")
    for line in record["log_tail"]:
        print(f"  | {line}")
    return 0


@_with_backend
def cmd_cancel(args: argparse.Namespace, jobs: Any) -> int:
    record = jobs.cancel(args.id)
    if not jobs.remote and record["status"] in ("queued", "running"):
        record = follow(jobs, record)  # it is ours only if another runner flagged it: wait for its owner
    if args.json:
        return _print_json(record)
    print(f"job {record['id']}: {record['status']}{' (cancel requested)' if record['cancel_requested'] else ''}")
    return 0


@_with_backend
def cmd_delete(args: argparse.Namespace, jobs: Any) -> int:
    jobs.delete(args.id)
    print(f"job {args.id}: deleted")
    return 0


# -- helpers -------------------------------------------------------------------------------------

def parse_params(items: Sequence[str]) -> dict[str, Any]:
    """``["every_m=5", "parser=kitti"]`` -> ``{"every_m": 5, "parser": "kitti"}`` (JSON values when they parse)."""
    params: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfError(f"--param {item!r}: expected KEY=VALUE")
        try:
            params[key] = orjson.loads(text)
        except orjson.JSONDecodeError:
            params[key] = text
    return params


def parse_inputs(items: Sequence[str], data_root: Path | None) -> dict[str, str] | list[str]:
    """``NAME=PATH`` items as a dict, bare paths as a list (not both). An absolute path inside
    ``data_root`` is made relative to it."""
    named, positional = {}, []
    for item in items:
        key, sep, path = item.partition("=")
        if sep and _NAME.match(key):
            named[key] = _relative(path, data_root)
        else:
            positional.append(_relative(item, data_root))
    if named and positional:
        raise ConfError("--input: give every input as NAME=PATH or every one as a bare PATH, not both")
    return named or positional


def _relative(path: str, data_root: Path | None) -> str:
    p = Path(path)
    if data_root is not None and p.is_absolute():
        for root in (data_root, data_root.resolve()):
            if p.is_relative_to(root):
                return p.relative_to(root).as_posix()
    return path


def _print_json(value: Any) -> int:
    sys.stdout.write(orjson.dumps(value, option=orjson.OPT_INDENT_2).decode() + "\n")
    return 0
