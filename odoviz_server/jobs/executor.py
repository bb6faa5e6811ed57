"""Where jobs execute: the small :class:`Executor` interface and :class:`LocalExecutor`.

The runner hands an executor a :class:`TaskSpec` (plain, picklable data: which kind, validated raw
parameters, absolute input paths, the work folder) and hears back through an :class:`EventSink`:
``started``, ``progress``, ``log`` and exactly one ``finished`` per submitted job. Nothing else
crosses the interface, so a distributed engine (docs/jobs.md) can replace the local one.

:class:`LocalExecutor` keeps ``max_workers`` slots. Each slot is a thread that owns at most one
worker process (multiprocessing ``spawn``, its own process group) and reuses it from job to job;
the job runs in that process, so an exception, ``os._exit`` or a segfault only costs the worker,
which the slot replaces for the next job. Cancel sets an event the job polls
(``reporter.cancelled()``) and, after ``grace_s``, kills the worker's process group.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import multiprocessing
import os
import queue
import signal
import socket
import threading
import time
import weakref
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Literal, Protocol

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.jobs.kinds import JobEnv, Resources
from odoviz_server.jobs.worker import KindRef, worker_main

__all__ = ["ClusterUnavailableError", "EventSink", "Executor", "JobHandle", "KindRef", "LocalExecutor", "Outcome",
           "TaskSpec"]

log = logging.getLogger("odoviz_server.jobs")
POLL_S = 0.1  # how often a slot looks at its worker between messages (cancel deadline, death)
KILL_WAIT_S = 2.0  # after SIGTERM, how long before SIGKILL


@dataclass(frozen=True)
class TaskSpec:
    """Everything a worker needs to run one job (picklable).

    Attributes:
        kind: where to find the JobKind class in the worker.
        params: the submission's parameters, already validated by the kind in the server.
        inputs: input name -> absolute path.
        workdir: absolute path of the (existing, empty) work folder.
        output_file: absolute path that receives the job's stdout/stderr (and a fault's traceback).
        env: the server's settings and how a job builds the plugin registry (picklable).
        resources: what the job needs on its node (a distributed executor requests it).
        idempotent: the kind's :attr:`~odoviz_server.jobs.kinds.JobKind.idempotent` (retry after a lost node).
    """

    kind: KindRef
    params: dict[str, Any]
    inputs: dict[str, str]
    workdir: str
    output_file: str
    env: JobEnv
    resources: Resources = Resources()
    idempotent: bool = False


class ClusterUnavailableError(OdovizError):
    """The executor's cluster cannot take jobs (unreachable at submission, or ``ray`` not installed)."""

    http_status = 503


@dataclass(frozen=True)
class Outcome:
    """How a job ended: ``summary`` on success, ``error`` (one line) otherwise."""

    status: Literal["succeeded", "failed", "cancelled"]
    summary: dict[str, Any] | None = None
    error: str | None = None


class EventSink(Protocol):
    """What an executor reports to (the runner). Methods are called from executor threads."""

    def started(self, job_id: str, node: str | None = None) -> None:
        """The job began on ``node`` (where it runs, for the record: a host name or address)."""

    def progress(self, job_id: str, fraction: float, message: str) -> None: ...
    def log(self, job_id: str, line: str) -> None: ...
    def finished(self, job_id: str, outcome: Outcome) -> None: ...


@dataclass(frozen=True)
class JobHandle:
    """An executor's reference to a submitted job."""

    job_id: str


class Executor(Protocol):
    """The interface the runner uses; see docs/jobs.md for a distributed implementation."""

    def submit(self, job_id: str, task: TaskSpec) -> JobHandle:
        """Queue ``task``; it starts when a worker is free. Events go to the sink given at construction."""

    def cancel(self, handle: JobHandle) -> None:
        """Ask the job to stop; a queued one ends at once, a running one cooperatively, then by force."""

    def shutdown(self) -> None:
        """Stop every worker (running jobs are killed and reported failed) and forget queued jobs."""


@dataclass
class _Job:
    task: TaskSpec
    cancel_at: float | None = None  # monotonic time cancel was asked
    state: Literal["queued", "running", "done"] = "queued"


@dataclass
class _Worker:
    process: Any
    conn: Connection
    cancel: Any  # multiprocessing Event
    pid: int = field(init=False)

    def __post_init__(self) -> None:
        self.pid = int(self.process.pid)


_LIVE: weakref.WeakSet[LocalExecutor] = weakref.WeakSet()


class LocalExecutor:
    """Jobs in worker processes on this machine, at most ``max_workers`` at a time.

    Its ``name`` (``local``) goes into each record's ``executor`` column, this host's name into ``node``.

    Args:
        sink: receives the events.
        max_workers: concurrency bound (>= 1).
        grace_s: seconds between a cancel request and killing a job that ignores it.
    """

    name = "local"

    def __init__(self, sink: EventSink, max_workers: int = 2, grace_s: float = 5.0) -> None:
        if max_workers < 1:
            raise ConfError(f"max_workers must be >= 1, got {max_workers}")
        self.sink, self.max_workers, self.grace_s = sink, max_workers, grace_s
        self._ctx = multiprocessing.get_context("spawn")
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._jobs: dict[str, _Job] = {}
        self._lock = threading.Lock()
        self._closed = False
        self._workers: list[_Worker | None] = [None] * max_workers
        self._running: list[str | None] = [None] * max_workers  # job id per slot
        self._threads = [threading.Thread(target=self._slot, args=(i,), name=f"odoviz-job-slot-{i}", daemon=True)
                         for i in range(max_workers)]
        for thread in self._threads:
            thread.start()
        _LIVE.add(self)

    # -- interface -------------------------------------------------------------------------------
    def submit(self, job_id: str, task: TaskSpec) -> JobHandle:
        with self._lock:
            if self._closed:
                raise RuntimeError("executor is shut down")
            self._jobs[job_id] = _Job(task)
        self._queue.put(job_id)
        return JobHandle(job_id)

    def cancel(self, handle: JobHandle) -> None:
        with self._lock:
            job = self._jobs.get(handle.job_id)
            if job is None or job.state == "done" or job.cancel_at is not None:
                return
            job.cancel_at = time.monotonic()
            queued = job.state == "queued"
            if queued:
                job.state = "done"  # the slot that dequeues it skips it
            worker = self._running_worker(handle.job_id)
        if queued:
            self.sink.finished(handle.job_id, Outcome("cancelled", error="cancelled before it started"))
        elif worker is not None:
            worker.cancel.set()

    def shutdown(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            workers = [w for w in self._workers if w is not None]
        for _ in self._threads:
            self._queue.put(None)
        for worker in workers:
            _kill(worker)
        for thread in self._threads:
            thread.join(timeout=KILL_WAIT_S + 1.0)

    # -- slots -----------------------------------------------------------------------------------
    def _running_worker(self, job_id: str) -> _Worker | None:
        for i, current in enumerate(self._running):
            if current == job_id:
                return self._workers[i]
        return None

    def _slot(self, index: int) -> None:
        while True:
            job_id = self._queue.get()
            if job_id is None:
                break
            with self._lock:
                job = self._jobs[job_id]
                if job.state == "done" or self._closed:
                    continue
                job.state = "running"
            try:
                outcome = self._run(index, job_id, job)
            except Exception as e:  # never lose a job: a slot bug still ends it
                outcome = Outcome("failed", error=f"executor error: {type(e).__name__}: {e}")
            with self._lock:
                job.state = "done"
                self._jobs.pop(job_id, None)
                self._running[index] = None
            try:
                self.sink.finished(job_id, outcome)
            except Exception:  # the sink's problem must not cost this slot (and the concurrency)
                log.exception("job %s: recording its end failed", job_id)
        worker = self._workers[index]
        if worker is not None:
            _stop(worker)

    def _run(self, index: int, job_id: str, job: _Job) -> Outcome:
        worker = self._workers[index]
        if worker is None or not worker.process.is_alive():
            worker = self._spawn()
            with self._lock:
                self._workers[index] = worker
        worker.cancel.clear()
        with self._lock:
            self._running[index] = job_id
            if job.cancel_at is not None:
                worker.cancel.set()
        worker.conn.send(("run", job_id, job.task))
        self.sink.started(job_id, socket.gethostname())
        outcome = self._follow(worker, job_id, job)
        if not worker.process.is_alive() or outcome.error == _KILLED:
            with self._lock:
                self._workers[index] = None
        return outcome if outcome.error != _KILLED else Outcome(
            "cancelled", error=f"killed {self.grace_s:g} s after the cancel request")

    def _spawn(self) -> _Worker:
        parent, child = self._ctx.Pipe()
        event = self._ctx.Event()
        # Not daemonic: a job may start processes of its own (daemonic ones may not).
        process = self._ctx.Process(target=worker_main, args=(child, event, os.getpid()),
                                    name="odoviz-job-worker", daemon=False)
        process.start()
        child.close()
        return _Worker(process, parent, event)

    def _follow(self, worker: _Worker, job_id: str, job: _Job) -> Outcome:
        """Relay the worker's messages until the job ends, the worker dies, or the grace runs out."""
        while True:
            if job.cancel_at is not None and time.monotonic() > job.cancel_at + self.grace_s:
                _kill(worker)
                return Outcome("cancelled", error=_KILLED)
            try:
                ready = worker.conn.poll(POLL_S)
                message = worker.conn.recv() if ready else None
            except (EOFError, OSError):
                message = None
                ready = True  # the pipe closed: the worker is gone
            if message is not None:
                outcome = self._relay(job_id, job, message)
                if outcome is not None:
                    return outcome
            elif ready or not worker.process.is_alive():
                worker.process.join(timeout=KILL_WAIT_S)
                if job.cancel_at is not None:
                    return Outcome("cancelled", error="worker ended after the cancel request")
                return Outcome("failed", error=f"worker process died: {describe_exit(worker.process.exitcode)}")

    def _relay(self, job_id: str, job: _Job, message: tuple[Any, ...]) -> Outcome | None:
        tag = message[0]
        if tag == "progress":
            self.sink.progress(job_id, float(message[1]), str(message[2]))
        elif tag == "log":
            self.sink.log(job_id, str(message[1]))
        elif tag == "done":
            if job.cancel_at is not None:  # cancel wins over a result that came after it
                return Outcome("cancelled", error="cancelled (the job had finished; its result was discarded)")
            return Outcome("succeeded", summary=message[1])
        elif tag == "cancelled":
            return Outcome("cancelled", error=str(message[1]))
        elif tag == "error":
            status: Literal["failed", "cancelled"] = "cancelled" if job.cancel_at is not None else "failed"
            return Outcome(status, error=str(message[1]))
        return None


_KILLED = "\x00killed"


def describe_exit(code: int | None) -> str:
    """``exit code 3`` / ``killed by signal SIGSEGV`` / ``still running``."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by signal {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


def _stop(worker: _Worker) -> None:
    """Ask an idle worker to exit; kill it if it does not."""
    with contextlib.suppress(OSError):
        worker.conn.send(("stop",))
    worker.process.join(timeout=KILL_WAIT_S)
    if worker.process.is_alive():
        _kill(worker)
    worker.conn.close()


def _kill(worker: _Worker) -> None:
    """SIGTERM the worker's process group (the job's own children too), SIGKILL if it lingers."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if not worker.process.is_alive():
            break
        try:
            os.killpg(worker.pid, sig)
        except (ProcessLookupError, PermissionError):
            try:
                os.kill(worker.pid, sig)
            except ProcessLookupError:
                break
        worker.process.join(timeout=KILL_WAIT_S)


@atexit.register
def _shutdown_all() -> None:
    # Runs before multiprocessing's own exit handler (registered earlier, atexit is LIFO), which
    # would otherwise wait forever for our idle non-daemonic workers.
    for executor in list(_LIVE):
        executor.shutdown()
