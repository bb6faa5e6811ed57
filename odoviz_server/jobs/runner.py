"""The job service: kinds, the record store and an executor, joined.

:class:`JobRunner` validates submissions (kind, parameters, inputs confined to the data root), keeps
the records in :class:`~odoviz_server.jobs.job_store.JobStore`, hands tasks to an executor and turns its
events into record updates: progress and the log tail are written at most every ``FLUSH_S``; state
changes at once. Files of job ``<id>`` live in ``state_dir/jobs/<id>/``::

    work/        what the job writes while it runs
    result/      work/ renamed on success (one atomic rename): only succeeded jobs have one
    log.txt      the whole log (the record keeps the last LOG_TAIL_LINES lines)
    output.txt   the worker's stdout/stderr during the job (a crash's traceback lands here)
"""

from __future__ import annotations

import builtins
import logging
import os
import shutil
import socket
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from odoviz_server.errors import ConfError, NotFoundError, PluginError
from odoviz_server.jobs.executor import (
    EventSink,
    Executor,
    JobHandle,
    KindRef,
    LocalExecutor,
    Outcome,
    TaskSpec,
)
from odoviz_server.jobs.job_refs import check_job_refs
from odoviz_server.jobs.job_store import (
    ACTIVE,
    FINAL,
    LOG_LINE_CHARS,
    LOG_TAIL_LINES,
    JobRecord,
    JobStateError,
    JobStore,
)
from odoviz_server.jobs.kinds import JobEnv, JobKind, RegistryFactory, plain_params, resolve_inputs
from odoviz_server.paths import resolve_in_root
from odoviz_server.settings import Settings

log = logging.getLogger("odoviz_server.jobs")
FLUSH_S = 0.25  # progress/log tail reach the database at most this often per job
HEARTBEAT_S = 2.0
STALE_S = 30.0  # a runner without a heartbeat for this long is dead
ExecutorFactory = Callable[[EventSink], Executor]


@dataclass
class _Live:
    """In-memory state of one of this runner's active jobs between database writes."""

    log_file: IO[str]
    progress: float = 0.0
    message: str = ""
    tail: deque[str] = field(default_factory=lambda: deque(maxlen=LOG_TAIL_LINES))
    dirty: bool = False


class JobRunner:
    """Runs jobs of the given kinds; see the module docstring.

    Args:
        settings: the server's settings: ``state_dir`` (database ``jobs.sqlite3`` and ``jobs/``),
            ``data_root`` (inputs are paths relative to it), ``job_workers`` (concurrency bound of
            the default executor); jobs get them as ``reporter.env.settings``.
        kinds: JobKind subclasses: the registry's ``job_kinds`` (built-in kinds are plugins too).
        registry_factory: ``factory(plugin_dirs) -> Registry``, a module-level function (it is
            pickled into the worker processes), so jobs can build the server's plugin registry
            (``reporter.env.registry()``); None gives jobs none.
        grace_s: seconds a job has to stop after a cancel before it is killed.
        executor_factory: ``factory(sink) -> Executor``; default a :class:`LocalExecutor`.
    Raises:
        PluginError: two kinds with one name.
    """

    def __init__(self, settings: Settings, kinds: Iterable[type[JobKind]] = (), *,
                 registry_factory: RegistryFactory | None = None, grace_s: float = 5.0,
                 executor_factory: ExecutorFactory | None = None) -> None:
        self.settings = settings
        self.state_dir, self.data_root = Path(settings.state_dir), Path(settings.data_root)
        self.env = JobEnv(settings, registry_factory)
        self._kinds: dict[str, type[JobKind]] = {}
        for kind in kinds:  # every kind comes from a plugin (the built-in ones too)
            if kind.name in self._kinds and self._kinds[kind.name] is not kind:
                raise PluginError(f"job kind {kind.name!r} registered twice")
            self._kinds[kind.name] = kind
        self._factory = executor_factory or default_executor_factory(settings, grace_s)
        self.owner = uuid.uuid4().hex
        self._lock = threading.Lock()
        self._live: dict[str, _Live] = {}
        self._cancelling: set[str] = set()
        self._started = self._stopping = False
        self._wake = threading.Event()
        self.store: JobStore | None = None
        self.executor: Executor | None = None

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> None:
        """Open the database, mark orphaned jobs interrupted, start the executor (idempotent)."""
        with self._lock:
            if self._started:
                return
            self.store = JobStore(self.state_dir / "jobs.sqlite3")
            self.store.heartbeat(self.owner, socket.gethostname(), os.getpid())
            self.executor = self._factory(self)  # before recovering: it may re-attach to running jobs
            self._recover(self.store)
            self._flusher = threading.Thread(target=self._flush_loop, name="odoviz-job-flusher", daemon=True)
            self._started = True
            self._flusher.start()

    def stop(self) -> None:
        """Kill running jobs (they become interrupted), stop the executor; records stay readable."""
        with self._lock:
            if not self._started or self._stopping:
                return
            self._stopping = True
        self._exec().shutdown()
        detached = bool(getattr(self._exec(), "detaches_on_shutdown", False))
        for record in self._db().list(ACTIVE, limit=1_000_000):
            if record.owner != self.owner:
                continue
            if detached:  # its job runs on in the cluster; the next runner re-attaches to it
                with self._lock:
                    live = self._live.pop(record.id, None)
                if live is not None:
                    self._flush_one(record.id, live)
                    live.log_file.close()
            else:
                self._finish(record.id, Outcome("failed", error="the server stopped"))
        self._wake.set()
        self._flusher.join(timeout=5.0)
        self._db().remove_runner(self.owner)

    def _recover(self, store: JobStore) -> None:
        """Active jobs of runners that are gone become ``interrupted`` (queued ones too: see docs/jobs.md)."""
        host, now = socket.gethostname(), time.time()
        live = {r["owner"] for r in store.runners() if _runner_alive(r, host, now)}
        for row in store.runners():
            if row["owner"] not in live:
                store.remove_runner(row["owner"])
        for record in store.orphans(live):
            try:
                if self._reattach(store, record):
                    continue
            except Exception:  # e.g. its parameters no longer parse: it cannot be followed
                log.exception("job %s: re-attaching failed", record.id)
            why = "the server stopped before it started" if record.status == "queued" else \
                "the server stopped while it ran"
            store.update(record.id, only_if=ACTIVE, status="interrupted", finished_at=now, error=why)

    def _reattach(self, store: JobStore, record: JobRecord) -> bool:
        """Follow an orphaned job again when this runner's executor still has it (a Ray job that
        kept running while the server restarted, docs/cluster.md). Called with ``self._lock`` held."""
        reattach = getattr(self.executor, "reattach", None)
        executor_name = getattr(self.executor, "name", None)
        if reattach is None or record.executor != executor_name or record.kind not in self._kinds:
            return False
        folder = self.job_dir(record.id)
        log_path = folder / "log.txt"
        try:
            with log_path.open("rb") as f:
                delivered = sum(1 for _ in f)
        except OSError:
            delivered = 0
        task = self._task(self._kinds[record.kind](), record.params,
                          {name: str(self.data_root / rel) for name, rel in record.inputs.items()}, folder)
        live = _Live(log_path.open("a", encoding="utf-8", buffering=1), record.progress, record.message,
                     deque(record.log_tail, maxlen=LOG_TAIL_LINES))
        self._live[record.id] = live
        if not store.update(record.id, only_if=ACTIVE, owner=self.owner) or not reattach(record.id, task, delivered):
            del self._live[record.id]
            live.log_file.close()
            return False
        log.info("job %s: re-attached (it ran on while the server restarted)", record.id)
        return True

    def _task(self, job: JobKind, raw: dict[str, Any], absolute: dict[str, str], folder: Path) -> TaskSpec:
        return TaskSpec(KindRef.of(type(job)), raw, absolute, str(folder / "work"), str(folder / "output.txt"),
                        self.env, resources=job.resources_for(job.parse_params(raw)), idempotent=type(job).idempotent)

    def _db(self) -> JobStore:
        self.start()
        if self.store is None:
            raise RuntimeError("job runner failed to start")
        return self.store

    def _exec(self) -> Executor:
        self.start()
        if self.executor is None:
            raise RuntimeError("job runner failed to start")
        return self.executor

    # -- kinds and submissions -------------------------------------------------------------------
    def kinds(self) -> builtins.list[dict[str, Any]]:
        """Every kind's name, description, parameter schema and inputs, sorted by name."""
        return [self._kinds[name]().describe() for name in sorted(self._kinds)]

    def kind(self, name: str) -> JobKind:
        """A fresh instance of kind ``name``; ConfError listing the known ones."""
        if name not in self._kinds:
            raise ConfError(f"kind: unknown job kind {name!r} (known: {', '.join(sorted(self._kinds))})")
        return self._kinds[name]()

    def submit(self, kind: str, params: Mapping[str, Any] | None = None,
               inputs: Mapping[str, str] | Sequence[str] | None = None, submitted_by: str | None = None) -> JobRecord:
        """Validate and queue a job; returns its record (status ``queued``).

        Args:
            inputs: input name -> path relative to the data root, or paths in the kind's declared order.
            submitted_by: the account submitting it (None without accounts); only it or an admin
                may cancel or delete the job (checked by the API, docs/auth.md).
        Raises:
            ConfError: unknown kind, bad parameter (named), unknown or missing input.
            NotFoundError / JobStateError: a parameter naming another job (``JobKind.job_refs``)
                names none, or one without a result yet.
            PathError / NotFoundError: an input path outside the data root, or missing.
        """
        job = self.kind(kind)
        raw = plain_params(dict(params or {}))
        parsed = job.parse_params(raw)  # validation only: the worker parses again from the stored JSON
        check_job_refs(kind, job.job_refs, parsed, self._db().get, self.state_dir)
        relative, absolute = resolve_inputs(job, inputs, self.data_root)
        store = self._db()
        if self._stopping:
            raise JobStateError("the job runner is stopping")
        record = store.create(kind, raw, relative, self.owner, submitted_by)
        folder = self.job_dir(record.id)
        (folder / "work").mkdir(parents=True)
        with self._lock:
            self._live[record.id] = _Live((folder / "log.txt").open("a", encoding="utf-8", buffering=1))
        executor = self._exec()
        store.update(record.id, executor=getattr(executor, "name", type(executor).__name__))
        try:
            executor.submit(record.id, self._task(job, raw, absolute, folder))
        except Exception as e:  # e.g. the cluster unreachable: the job ends now, never stays queued
            self._finish(record.id, Outcome("failed", error=f"not submitted: {e}"))
            raise
        return store.get(record.id)

    def get(self, job_id: str) -> JobRecord:
        return self._db().get(job_id)

    def list(self, status: Sequence[str] = (), kind: str | None = None, limit: int = 100) -> builtins.list[JobRecord]:
        return self._db().list(status, kind, limit)

    def cancel(self, job_id: str) -> JobRecord:
        """Cancel an active job (a finished one is returned unchanged). A job of another live runner
        (``odoviz jobs submit`` beside the server) is flagged and its runner stops it."""
        store = self._db()
        record = store.get(job_id)
        if record.status not in ACTIVE:
            return record
        if record.owner == self.owner:
            store.update(job_id, only_if=ACTIVE, cancel_requested=1)
            self._cancel_own(job_id)
        elif record.owner in {r["owner"] for r in store.runners()
                              if _runner_alive(r, socket.gethostname(), time.time())}:
            store.request_cancel(job_id)
        else:
            store.update(job_id, only_if=ACTIVE, status="cancelled", finished_at=time.time(),
                         error="cancelled (its runner was gone)")
        return store.get(job_id)

    def delete(self, job_id: str) -> None:
        """Forget a finished job: its record and its folder (result, log) go. Only final jobs can be
        deleted, so nothing a worker is still writing is pulled from under it.

        Raises:
            NotFoundError: no such job. JobStateError (409): it is queued or running (cancel it first).
        """
        store = self._db()
        record = store.get(job_id)
        if record.status not in FINAL or not store.delete(job_id, only_if=FINAL):
            raise JobStateError(f"job {job_id} is {store.get(job_id).status}: cancel it before deleting it")
        shutil.rmtree(self.job_dir(job_id), ignore_errors=True)

    def wait(self, job_id: str, timeout: float | None = None, on_update: Callable[[JobRecord], None] | None = None,
             poll_s: float = 0.1) -> JobRecord:
        """Poll until the job is final (or ``timeout`` seconds pass); returns the last record seen."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            record = self.get(job_id)
            if on_update is not None:
                on_update(record)
            if record.status in FINAL or (deadline is not None and time.monotonic() > deadline):
                return record
            time.sleep(poll_s)

    # -- results ---------------------------------------------------------------------------------
    def job_dir(self, job_id: str) -> Path:
        return self.state_dir / "jobs" / job_id

    def result_dir(self, job_id: str) -> Path:
        """The result folder of a succeeded job; JobStateError (409) for any other state."""
        record = self.get(job_id)
        if record.status != "succeeded" or record.result_path is None:
            raise JobStateError(f"job {job_id} has no result: it is {record.status}")
        return self.state_dir / record.result_path

    def result_file(self, job_id: str, relative: str) -> Path:
        """A file in the job's result folder (PathError for paths leaving it, NotFoundError if absent)."""
        base = self.result_dir(job_id)
        try:
            path = resolve_in_root(base, relative)
        except NotFoundError:
            raise NotFoundError(f"job {job_id} has no result file {relative!r}") from None
        if not path.is_file():
            raise NotFoundError(f"job {job_id}: {relative!r} is not a file")
        return path

    def result_files(self, job_id: str) -> builtins.list[str]:
        base = self.result_dir(job_id)
        return sorted(p.relative_to(base).as_posix() for p in base.rglob("*") if p.is_file())

    # -- executor events (EventSink) -------------------------------------------------------------
    def started(self, job_id: str, node: str | None = None) -> None:
        self._db().update(job_id, only_if=("queued",), status="running", started_at=time.time())
        self._db().update(job_id, only_if=ACTIVE, node=node)  # a retry on another node says so

    def progress(self, job_id: str, fraction: float, message: str) -> None:
        with self._lock:
            live = self._live.get(job_id)
            if live is not None:
                live.progress, live.message, live.dirty = fraction, message[:200], True

    def log(self, job_id: str, line: str) -> None:
        line = self.shown(line)
        with self._lock:
            live = self._live.get(job_id)
            if live is not None:
                live.tail.append(line[:LOG_LINE_CHARS])
                live.log_file.write(line + "\n")
                live.dirty = True

    def finished(self, job_id: str, outcome: Outcome) -> None:
        self._finish(job_id, outcome)

    def shown(self, text: str) -> str:
        """``text`` (a job's error or log line) with absolute server paths cut: paths in the data root
        become data-root paths (as the API shows them), paths in the state folder ``<state>/...``."""
        prefixes: list[tuple[str, str]] | None = getattr(self, "_shown_prefixes", None)
        if prefixes is None:  # resolved once (symlinks); the longer first, as one folder may hold the other
            pairs = {str(p).rstrip("/") + "/": shown for folder, shown in ((self.data_root, ""),
                     (self.state_dir, "<state>/")) for p in (folder, folder.resolve())}
            prefixes = self._shown_prefixes = sorted(pairs.items(), key=lambda kv: -len(kv[0]))
        for prefix, shown in prefixes:
            text = text.replace(prefix, shown)
        return text

    # -- internals -------------------------------------------------------------------------------
    def _finish(self, job_id: str, outcome: Outcome) -> None:
        folder, store = self.job_dir(job_id), self._db()
        if outcome.error is not None and outcome.error.startswith("worker process died"):
            self._copy_output_tail(job_id)
        status: str = outcome.status
        error, extra = (None if outcome.error is None else self.shown(outcome.error)), dict[str, Any]()
        if status == "succeeded":
            try:
                os.rename(folder / "work", folder / "result")  # the one step that publishes a result
                extra = {"result_path": (folder / "result").relative_to(self.state_dir).as_posix(),
                         "summary": outcome.summary, "progress": 1.0}
            except OSError as e:
                status, error = "failed", f"could not publish the result: {e.strerror}"
        elif status == "cancelled":
            shutil.rmtree(folder / "work", ignore_errors=True)
        if self._stopping and status != "succeeded":
            status, error = "interrupted", "the server stopped before the job finished"
        with self._lock:
            live = self._live.pop(job_id, None)
            self._cancelling.discard(job_id)
        if live is not None:
            live.log_file.close()
            extra = {"progress": live.progress, "message": live.message, "log_tail": list(live.tail)} | extra
        store.update(job_id, only_if=ACTIVE, status=status, error=error, finished_at=time.time(), **extra)

    def _copy_output_tail(self, job_id: str, lines: int = 20) -> None:
        try:
            text = (self.job_dir(job_id) / "output.txt").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return
        for line in text.splitlines()[-lines:]:
            self.log(job_id, f"[output] {line}")

    def _cancel_own(self, job_id: str) -> None:
        with self._lock:
            if job_id in self._cancelling:
                return
            self._cancelling.add(job_id)
        self._exec().cancel(JobHandle(job_id))

    def _flush_loop(self) -> None:
        last_beat = time.monotonic()
        while not self._wake.wait(FLUSH_S):
            try:
                self._flush()
                store = self._db()
                for job_id in store.cancel_requests(self.owner):
                    self._cancel_own(job_id)
                if time.monotonic() - last_beat > HEARTBEAT_S:
                    store.heartbeat(self.owner, socket.gethostname(), os.getpid())
                    last_beat = time.monotonic()
            except Exception:  # e.g. the database locked for longer than its timeout: try again next tick
                log.exception("job runner: periodic update failed")

    def _flush_one(self, job_id: str, live: _Live) -> None:
        self._db().update(job_id, only_if=ACTIVE, progress=live.progress, message=live.message, log_tail=list(live.tail))

    def _flush(self) -> None:
        with self._lock:
            due = {job_id: (live.progress, live.message, list(live.tail))
                   for job_id, live in self._live.items() if live.dirty}
            for job_id in due:
                self._live[job_id].dirty = False
        for job_id, (fraction, message, tail) in due.items():
            self._db().update(job_id, only_if=ACTIVE, progress=fraction, message=message, log_tail=tail)


def default_executor_factory(settings: Settings, grace_s: float) -> ExecutorFactory:
    """The executor ``settings.executor`` names: :class:`LocalExecutor` (``job_workers`` processes) or
    the Ray executor on ``settings.ray_address`` (docs/cluster.md)."""
    if settings.executor == "ray":
        from odoviz_server.jobs.ray_executor import RayExecutor

        address = settings.ray_address
        return lambda sink: RayExecutor(sink, address, grace_s)
    workers = settings.job_workers
    return lambda sink: LocalExecutor(sink, workers, grace_s)


def _runner_alive(row: Mapping[str, Any], host: str, now: float) -> bool:
    if now - float(row["heartbeat_at"]) > STALE_S:
        return False
    if row["host"] != host:
        return True
    try:
        os.kill(int(row["pid"]), 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
