"""The worker-process side of :class:`~odoviz_server.jobs.executor.LocalExecutor`.

A worker is started with ``spawn`` and loops: receive ``("run", job_id, TaskSpec)`` on its pipe, run
the job with a :class:`PipeReporter`, send one closing message (``done`` with the summary,
``cancelled`` or ``error``), wait for the next. Messages to the parent::

    ("progress", fraction, message)   ("log", line)
    ("done", summary) | ("cancelled", text) | ("error", text)

While a job runs, the process's stdout and stderr (file descriptors 1 and 2, so C code and a fault
handler's traceback too) go to the task's ``output_file``.
"""

from __future__ import annotations

import faulthandler
import importlib
import importlib.util
import os
import signal
import sys
import time
import traceback
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import orjson

from odoviz_server.errors import OdovizError
from odoviz_server.jobs.kinds import JobCancelled, JobEnv, JobKind

if TYPE_CHECKING:
    from odoviz_server.jobs.executor import TaskSpec

PROGRESS_EVERY_S = 0.05  # the parent throttles DB writes again; this only spares the pipe
IDLE_CHECK_S = 1.0  # an idle worker checks this often whether its parent is gone


@dataclass(frozen=True)
class KindRef:
    """How a worker finds a kind class: import ``module``, else load ``file`` (a plugin-folder file)
    under that module name, then look up ``qualname``."""

    module: str
    qualname: str
    file: str | None = None

    @classmethod
    def of(cls, kind: type[JobKind]) -> KindRef:
        file = getattr(sys.modules.get(kind.__module__), "__file__", None)
        if file is None:
            # A plugin-folder module is loaded by path and not kept in sys.modules; the code of the
            # kind's own methods still knows its file.
            codes = [f.__code__ for f in vars(kind).values() if hasattr(f, "__code__")]
            file = codes[0].co_filename if codes else None
        return cls(kind.__module__, kind.__qualname__, str(file) if file else None)

    def load(self) -> type[JobKind]:
        module = sys.modules.get(self.module)
        if module is None:
            try:
                module = importlib.import_module(self.module)
            except ImportError:
                if self.file is None:
                    raise
                spec = importlib.util.spec_from_file_location(self.module, self.file)
                if spec is None or spec.loader is None:
                    raise ImportError(f"cannot load job kind module from {self.file}") from None
                module = importlib.util.module_from_spec(spec)
                sys.modules[self.module] = module  # once per worker, like a real import
                spec.loader.exec_module(module)
        obj: Any = module
        for part in self.qualname.split("."):
            obj = getattr(obj, part)
        return obj


class Channel(Protocol):
    """Where a worker's messages go: the pipe to the server, or the buffer of a Ray job actor."""

    def send(self, message: Any) -> None: ...


class PipeReporter:
    """The job's :class:`~odoviz_server.jobs.kinds.Reporter`: progress and log lines to the parent."""

    def __init__(self, conn: Channel, cancel_event: Any, env: JobEnv) -> None:
        self.conn, self._cancel, self.env = conn, cancel_event, env
        self._last_sent = 0.0
        self._pending: tuple[float, str] | None = None

    def progress(self, fraction: float, message: str = "") -> None:
        fraction = min(max(float(fraction), 0.0), 1.0)
        now = time.monotonic()
        if fraction >= 1.0 or now - self._last_sent >= PROGRESS_EVERY_S:
            self.conn.send(("progress", fraction, str(message)))
            self._last_sent, self._pending = now, None
        else:
            self._pending = (fraction, str(message))

    def log(self, line: str) -> None:
        self.flush()  # keep progress and log in order
        for part in str(line).splitlines() or [""]:
            self.conn.send(("log", part))

    def cancelled(self) -> bool:
        return bool(self._cancel.is_set())

    def check_cancelled(self) -> None:
        if self.cancelled():
            raise JobCancelled("cancelled on request")

    def flush(self) -> None:
        if self._pending is not None:
            fraction, message = self._pending
            self._pending = None
            self.conn.send(("progress", fraction, message))


def worker_main(conn: Connection, cancel_event: Any, parent_pid: int) -> None:
    """Entry point of a worker process."""
    if hasattr(os, "setpgrp"):
        os.setpgrp()  # own process group: a hard cancel kills the job's children too, and a
        # terminal's Ctrl-C reaches only the parent, which decides what to cancel
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    faulthandler.enable()  # a segfault's traceback goes to fd 2, i.e. the job's output file
    registries: dict[tuple[Path, ...], Any] = {}  # this process's plugin registries, shared by its jobs
    while True:
        try:
            if not conn.poll(IDLE_CHECK_S):
                if os.getppid() != parent_pid:
                    return  # the server died: nobody will send work or read results
                continue
            message = conn.recv()
        except (EOFError, OSError):
            return
        if message[0] != "run":
            return
        _, job_id, task = message
        try:
            conn.send(run_task(conn, cancel_event, task, registries))
        except (BrokenPipeError, OSError):
            return


def run_task(conn: Channel, cancel_event: Any, task: TaskSpec,
             registries: dict[tuple[Path, ...], Any] | None = None) -> tuple[str, Any]:
    """Run one job; the closing message to send.

    Args:
        conn: receives the progress and log messages (a pipe here; a Ray job actor's buffer there).
        cancel_event: ``is_set()`` true once cancel is asked (multiprocessing or threading Event).
        registries: the worker's registry cache (plugin folders -> registry), so a registry the
            job builds with ``reporter.env.registry()`` is reused by the worker's later jobs.
    """
    env = task.env if registries is None else task.env.sharing(registries)
    reporter = PipeReporter(conn, cancel_event, env)
    with redirect_output(Path(task.output_file)):
        try:
            kind = task.kind.load()()
            params = kind.parse_params(task.params)
            # Checked again here: an input may have been swapped for a symlink out of the data
            # root between the submission (when it was resolved) and now.
            files = env.files()
            inputs = {name: files.resolve(Path(path)) for name, path in task.inputs.items()}
            summary = kind.run(params, inputs, Path(task.workdir), reporter)
            if not isinstance(summary, dict):
                raise TypeError(f"job kind {kind.name!r}: run() must return a dict, got {type(summary).__name__}")
            reporter.flush()
            # Round trip: what the parent stores is exactly what JSON can hold.
            return ("done", orjson.loads(orjson.dumps(summary, option=orjson.OPT_SERIALIZE_NUMPY)))
        except JobCancelled as e:
            reporter.flush()
            return ("cancelled", e.message)
        except OdovizError as e:
            reporter.flush()
            reporter.log(f"{type(e).__name__}: {e.message}")
            return ("error", f"{type(e).__name__}: {e.message}")
        except BaseException as e:  # a bug in the kind, or SystemExit: the job fails, the worker lives
            reporter.flush()
            text = "".join(traceback.format_exception(e))
            sys.stderr.write(text)
            for line in text.splitlines()[-20:]:
                reporter.log(line)
            return ("error", f"{type(e).__name__}: {e}")


@contextmanager
def redirect_output(path: Path) -> Iterator[None]:
    """Point fds 1 and 2 at ``path`` (appending) for the duration of the block."""
    path.parent.mkdir(parents=True, exist_ok=True)
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    saved = [os.dup(1), os.dup(2)]
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        for stream in (sys.stdout, sys.stderr):
            if stream is not None:
                stream.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)
