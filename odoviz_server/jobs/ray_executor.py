"""Jobs on a Ray cluster: :class:`RayExecutor`, the same interface as the local executor (docs/cluster.md).

Each job runs in its own Ray **actor** (``JobActor``): detached and named ``odoviz-job-<id>``, so it
outlives the server process and a restarted server finds it again (:meth:`RayExecutor.reattach`).
The actor requests the kind's :class:`~odoviz_server.jobs.kinds.Resources` (CPUs, GPUs, memory),
so Ray's scheduler places it on a node that has them; until then the job stays ``queued``. In the
actor the job runs exactly as in a local worker process (``worker.run_task``), its reporter writing
progress and log lines into the actor's buffer instead of a pipe. A follower thread per job in the
server polls that buffer (every ``POLL_S``) and feeds the runner's event sink, so the records,
the SQLite file, the ``work/ -> result/`` rename and the API stay the server's.

Cancel sets the actor's flag (``reporter.cancelled()``) and kills the actor ``grace_s`` later.
When an actor dies, the follower asks the cluster whether its node died: then the job is run once
more on another node if the kind is ``idempotent`` (its work folder emptied first), else it fails
with ``node lost``; a dead actor on a live node is a dead worker process, as locally.

``ray`` is imported only here and only when this executor is built (``odoviz-server[cluster]``).
"""

from __future__ import annotations

import contextlib
import faulthandler
import logging
import os
import shutil
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

from odoviz_server.jobs.executor import ClusterUnavailableError, EventSink, JobHandle, Outcome, TaskSpec
from odoviz_server.jobs.kinds import Resources, map_in_process

log = logging.getLogger("odoviz_server.jobs")
NAMESPACE = "odoviz"
POLL_S = 0.2  # how often the server asks a running job's actor for news
CALL_TIMEOUT_S = 2.0  # one poll may wait this long (an actor still waiting for a node never answers)
NODE_DEATH_WAIT_S = 45.0  # after an actor died: how long to wait for the cluster to say if its node died
ORPHAN_S = 600.0  # a finished job actor that nobody collects (the server is gone) exits after this
CONNECT_TIMEOUT_S = 5.0


def actor_name(job_id: str, attempt: int) -> str:
    """The actor of a job's ``attempt`` (1, or 2 after a lost node)."""
    return f"odoviz-job-{job_id}" + ("" if attempt == 1 else f"-attempt{attempt}")


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ClusterUnavailableError("ODOVIZ_EXECUTOR=ray needs the optional extra: pip install "
                                      "'odoviz-server[cluster]'") from None
    return ray


# -- the worker side: one actor per job ----------------------------------------------------------------
class _Buffer:
    """The job's channel (``worker.Channel``): keeps the messages until the server polls them."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.lines: list[str] = []
        self.progress: tuple[float, str] | None = None

    def send(self, message: Any) -> None:
        with self.lock:
            if message[0] == "progress":
                self.progress = (float(message[1]), str(message[2]))
            elif message[0] == "log":
                self.lines.append(str(message[1]))


class JobActor:
    """Runs one job on a Ray node (wrapped with ``ray.remote`` by :class:`RayExecutor`).

    The job starts in a thread of the constructor, not in a method call: a detached actor's creation
    belongs to the cluster, whereas a call would belong to the server process that made it (and be
    dropped with it if that server died while the actor still waited for a node). ``poll`` and
    ``cancel`` answer on the actor's other threads (``max_concurrency`` > 1).
    """

    def __init__(self, task: TaskSpec) -> None:
        import ray

        faulthandler.enable()  # a segfault's traceback goes to fd 2: the job's output.txt while it runs
        self._buffer = _Buffer()
        self._cancel = threading.Event()
        self._closing: tuple[str, Any] | None = None
        self._last_poll = time.monotonic()
        context = ray.get_runtime_context()
        self._where = {"node_id": context.get_node_id(), "ip": ray.util.get_node_ip_address(),
                       "host": socket.gethostname(), "pid": os.getpid()}
        threading.Thread(target=self._orphan_watch, daemon=True).start()
        threading.Thread(target=self._run, args=(task,), name="odoviz-job", daemon=True).start()

    def _run(self, task: TaskSpec) -> None:
        """Sets the job's closing message (``done``/``cancelled``/``error``), as ``worker.run_task`` makes it."""
        from odoviz_server.jobs.worker import run_task

        missing = [p for p in (task.workdir, *task.inputs.values()) if not os.path.exists(p)]
        if missing:
            closing: tuple[str, Any] = ("error", f"node {self._where['host']} does not see {missing[0]}: the data "
                                        "root and state folder must be on a shared filesystem at the same path "
                                        "on every node (docs/cluster.md)")
        else:
            chunk_map = RayChunkMap(task.resources, lambda line: self._buffer.send(("log", line)))
            env = replace(task.env, chunk_map=chunk_map)
            try:
                closing = run_task(self._buffer, self._cancel, replace(task, env=env), {})
            except BaseException as e:  # e.g. output.txt not writable: still a closing message
                closing = ("error", f"{type(e).__name__}: {e}")
        self._closing = closing

    def poll(self, cursor: int) -> tuple[list[str], tuple[float, str] | None, tuple[str, Any] | None, dict[str, Any]]:
        """(log lines from number ``cursor`` on, the latest progress, the closing message or None, where)."""
        self._last_poll = time.monotonic()
        with self._buffer.lock:
            return self._buffer.lines[cursor:], self._buffer.progress, self._closing, self._where

    def cancel(self) -> None:
        self._cancel.set()

    def _orphan_watch(self) -> None:
        # A detached actor lives until killed. The server kills it once it has the result; if the
        # server never comes back for it, free the node's resources after ORPHAN_S without a poll.
        while True:
            time.sleep(10.0)
            if time.monotonic() - self._last_poll > ORPHAN_S and (self._closing is not None or self._cancel.is_set()):
                os._exit(0)


def _call_chunk(fn: Callable[[list[Any]], Any], chunk: list[Any]) -> Any:
    return fn(chunk)


class RayChunkMap:
    """:data:`~odoviz_server.jobs.kinds.ChunkMap` over the cluster (``env.map_chunks`` in a Ray job).

    Chunks go to Ray tasks with the job's own resources, at most one per free slot of the cluster,
    while a thread of the job's actor works through chunks too (it holds its node's CPUs anyway).
    Results come back in chunk order. When no remote task runs (a full cluster), the thread also
    computes chunks already handed out, the first result winning: ``fn`` is pure, so the output is the
    same either way and a busy cluster never stalls the job (two jobs holding a 2-CPU cluster's CPUs
    while waiting for their chunk tasks would otherwise wait for each other forever).

    Args:
        resources: each chunk task's request (the job's own).
        log: receives one line per map (how many chunks cluster tasks computed).
        help_locally: whether the calling process computes chunks too (the job's actor: yes; False
            leaves every chunk to cluster tasks, at least one in flight).
    """

    def __init__(self, resources: Resources, log: Callable[[str], None] = lambda line: None,
                 help_locally: bool = True) -> None:
        self.resources, self.log, self.help_locally = resources, log, help_locally

    def __call__(self, fn: Callable[[list[Any]], Any], items: Sequence[Any], chunk_size: int,
                 cancelled: Callable[[], bool] | None = None) -> Iterator[Any]:
        chunks = [list(items[lo:lo + chunk_size]) for lo in range(0, len(items), max(chunk_size, 1))]
        slots = self._remote_slots() if self.help_locally else max(self._remote_slots(), 1)
        if self.help_locally and (len(chunks) <= 1 or slots == 0):
            yield from map_in_process(fn, items, chunk_size, cancelled)
            return
        ordered = _Ordered(fn, chunks, slots, self.resources, cancelled or (lambda: False), self.help_locally)
        yield from ordered.results()
        self.log(f"map_chunks: {len(chunks)} chunks, {ordered.remote_results} from cluster tasks "
                 f"({slots} slot(s)), the rest in the job's own process")

    def _remote_slots(self) -> int:
        import ray

        total = ray.cluster_resources()
        r = self.resources
        fits = [(total.get("CPU", 0.0) - r.cpus) / r.cpus] if r.cpus > 0 else []
        if r.gpus > 0:
            fits.append((total.get("GPU", 0.0) - r.gpus) / r.gpus)
        return max(0, int(min(fits))) if fits else 1


class _Ordered:
    """One ordered map: remote tasks plus the local thread, a bounded window ahead of the consumer."""

    def __init__(self, fn: Callable[[list[Any]], Any], chunks: list[list[Any]], slots: int, resources: Resources,
                 cancelled: Callable[[], bool], local: bool) -> None:
        import ray

        self.fn, self.chunks, self.slots, self.cancelled, self.local = fn, chunks, slots, cancelled, local
        self.window = 2 * (slots + 1)
        self.remote = ray.remote(_call_chunk).options(num_cpus=resources.cpus, num_gpus=resources.gpus)
        self.cond = threading.Condition()
        self.done: dict[int, tuple[bool, Any]] = {}
        self.next_new = 0  # the first chunk nobody took yet
        self.want = 0  # the chunk the consumer waits for
        self.stop = False
        self.remote_results = 0  # chunks whose result came from a Ray task (the rest: the local thread)

    def results(self) -> Iterator[Any]:
        import ray

        if self.local:
            threading.Thread(target=self._local, daemon=True).start()
        pending: dict[Any, int] = {}
        try:
            for want in range(len(self.chunks)):
                with self.cond:
                    self.want = want
                    self.cond.notify_all()
                while True:
                    with self.cond:
                        if want in self.done:
                            ok, value = self.done.pop(want)
                            break
                    if self.cancelled():
                        return
                    while len(pending) < self.slots:
                        index = self._take(remote=True)
                        if index is None:
                            break
                        pending[self.remote.remote(self.fn, self.chunks[index])] = index
                    if not pending:
                        with self.cond:
                            self.cond.wait(0.1)
                        continue
                    ready, _ = ray.wait(list(pending), num_returns=1, timeout=0.1)
                    for ref in ready:
                        self._put(pending.pop(ref), *_fetch(ray, ref), remote=True)
                if not ok:
                    raise value
                yield value
        finally:
            with self.cond:
                self.stop = True
                self.cond.notify_all()
            for ref in pending:
                with contextlib.suppress(Exception):
                    ray.cancel(ref, force=True)

    def _take(self, remote: bool) -> int | None:
        with self.cond:
            if self.next_new < len(self.chunks) and self.next_new < self.want + self.window:
                self.next_new += 1
                return self.next_new - 1
            if remote:
                return None
            # Nothing new within the window: help with the oldest chunk still out (first result wins).
            return next((i for i in range(self.want, self.next_new) if i not in self.done), None)

    def _put(self, index: int, ok: bool, value: Any, remote: bool = False) -> None:
        with self.cond:
            if index >= self.want and index not in self.done:
                self.done[index] = (ok, value)
                self.remote_results += remote
            self.cond.notify_all()

    def _local(self) -> None:
        while True:
            with self.cond:
                if self.stop or self.cancelled():
                    return
            index = self._take(remote=False)
            if index is None:
                with self.cond:
                    self.cond.wait(0.1)
                continue
            try:
                self._put(index, True, self.fn(self.chunks[index]))
            except BaseException as e:  # handed to the consumer, which raises it in the job
                self._put(index, False, e)


def _fetch(ray: Any, ref: Any) -> tuple[bool, Any]:
    try:
        return True, ray.get(ref)
    except ray.exceptions.RayTaskError as e:
        cause = e.cause if isinstance(getattr(e, "cause", None), BaseException) else RuntimeError(str(e))
        return False, cause
    except Exception as e:  # the task's node died twice over, or it was cancelled
        return False, RuntimeError(f"a chunk task failed: {type(e).__name__}: {e}")


# -- the server side ---------------------------------------------------------------------------------
@dataclass
class _Job:
    task: TaskSpec
    attempt: int = 1
    cancel_at: float | None = None


class RayExecutor:
    """The :class:`~odoviz_server.jobs.executor.Executor` on a Ray cluster (see the module docstring).

    Args:
        sink: receives the events.
        address: the cluster (``host:port`` of its GCS, ``ray://host:10001``, or None/``auto``: the one
            started on this machine with ``ray start``).
        grace_s: seconds between a cancel request and killing the job's actor.
        resources: extra custom Ray resources every job requests, e.g. ``{"odoviz": 0.01}`` so that
            only nodes started with ``--resources '{"odoviz": 1}'`` take the server's jobs.
    Attributes:
        name: ``ray``, the records' ``executor``.
        detaches_on_shutdown: the runner leaves running jobs running on stop (a restart re-attaches).
    """

    name = "ray"
    detaches_on_shutdown = True

    def __init__(self, sink: EventSink, address: str | None = None, grace_s: float = 5.0,
                 resources: dict[str, float] | None = None) -> None:
        self.sink, self.address, self.grace_s = sink, address or "auto", grace_s
        self.extra_resources = dict(resources or {})
        self._lock = threading.Lock()
        self._jobs: dict[str, _Job] = {}
        self._threads: dict[str, threading.Thread] = {}
        self._closed = False
        self._actor_class: Any = None
        with contextlib.suppress(ClusterUnavailableError):  # reported at the first submission instead
            self._connect()

    # -- connection ------------------------------------------------------------------------------
    def _connect(self) -> Any:
        """``ray``, connected; ClusterUnavailableError (503) with the reason when the cluster is not there."""
        ray = _ray()
        with self._lock:
            if not ray.is_initialized():
                _probe(self.address)
                try:
                    ray.init(address=self.address, namespace=NAMESPACE, log_to_driver=False,
                             logging_level=logging.WARNING)
                except Exception as e:  # ConnectionError, RuntimeError: no cluster at that address
                    raise ClusterUnavailableError(f"Ray cluster {self.address!r} unreachable: {e}") from None
            else:
                gcs = getattr(ray.get_runtime_context(), "gcs_address", None)  # None with Ray Client
                if gcs:
                    _probe(gcs)  # connected earlier: is the head still there? (fails fast, not after minutes)
            if self._actor_class is None:
                self._actor_class = ray.remote(JobActor)
        return ray

    def cluster(self) -> dict[str, Any]:
        """The cluster's nodes and totals: ``{"address", "nodes": [{node_id, ip, alive, resources}], "total"}``."""
        ray = self._connect()
        nodes = [{"node_id": n["NodeID"], "ip": n["NodeManagerAddress"], "alive": bool(n["Alive"]),
                  "resources": n.get("Resources", {})} for n in ray.nodes()]
        return {"address": self.address, "nodes": nodes, "total": ray.cluster_resources()}

    # -- interface -------------------------------------------------------------------------------
    def submit(self, job_id: str, task: TaskSpec) -> JobHandle:
        """Start the job's actor (it waits in Ray's queue for a node with the resources).

        Raises:
            ClusterUnavailableError: the cluster is unreachable (nothing was queued).
        """
        ray = self._connect()
        with self._lock:
            if self._closed:
                raise RuntimeError("executor is shut down")
            self._jobs[job_id] = _Job(task)
        actor = self._start_actor(ray, job_id, task, 1)
        self._follow_in_thread(job_id, actor, cursor=0)
        return JobHandle(job_id)

    def reattach(self, job_id: str, task: TaskSpec, cursor: int) -> bool:
        """Follow a job a previous server started, if its actor still exists (running, waiting for a node,
        or finished with its result not yet collected).

        Args:
            cursor: how many of its log lines the record already has (``log.txt``'s line count).
        Returns:
            Whether the job is followed again (False: gone; the runner marks it interrupted).
        """
        try:
            ray = self._connect()
        except ClusterUnavailableError:
            return False
        for attempt in (2, 1):
            try:
                actor = ray.get_actor(actor_name(job_id, attempt), namespace=NAMESPACE)
            except ValueError:
                continue
            with self._lock:
                self._jobs[job_id] = _Job(task, attempt=attempt)
            self._follow_in_thread(job_id, actor, cursor)
            return True
        return False

    def cancel(self, handle: JobHandle) -> None:
        with self._lock:
            job = self._jobs.get(handle.job_id)
            if job is not None and job.cancel_at is None:
                job.cancel_at = time.monotonic()

    def shutdown(self) -> None:
        """Stop following; the jobs' actors keep running (a restarted server re-attaches to them)."""
        with self._lock:
            self._closed = True
            threads = list(self._threads.values())
        for thread in threads:
            thread.join(timeout=CALL_TIMEOUT_S + 1.0)

    # -- following -------------------------------------------------------------------------------
    def _start_actor(self, ray: Any, job_id: str, task: TaskSpec, attempt: int) -> Any:
        r = self._resolve(ray, task.resources)
        options: dict[str, Any] = {"name": actor_name(job_id, attempt), "namespace": NAMESPACE,
                                   "lifetime": "detached", "max_concurrency": 4, "max_restarts": 0,
                                   "num_cpus": r.cpus, "num_gpus": r.gpus}
        if r.memory_mb:
            options["memory"] = int(r.memory_mb) << 20
        if self.extra_resources:
            options["resources"] = dict(self.extra_resources)
        return self._actor_class.options(**options).remote(replace(task, resources=r))

    def _resolve(self, ray: Any, wanted: Resources) -> Resources:
        """The request as made: ``gpu_if_available`` becomes ``gpus`` or 0 by whether the cluster has GPUs."""
        if wanted.gpu_if_available:
            has_gpu = ray.cluster_resources().get("GPU", 0.0) > 0
            return replace(wanted, gpus=wanted.gpus if has_gpu else 0.0, gpu_if_available=False)
        return wanted

    def _follow_in_thread(self, job_id: str, actor: Any, cursor: int) -> None:
        thread = threading.Thread(target=self._follow, args=(job_id, actor, cursor), name=f"odoviz-ray-{job_id[:8]}",
                                  daemon=True)
        with self._lock:
            self._threads[job_id] = thread
        thread.start()

    def _follow(self, job_id: str, actor: Any, cursor: int) -> None:
        try:
            outcome = self._watch(job_id, actor, cursor)
        except Exception as e:  # never lose a job: a bug here still ends it
            log.exception("job %s: following its Ray actor failed", job_id)
            outcome = Outcome("failed", error=f"executor error: {type(e).__name__}: {e}")
        with self._lock:
            self._threads.pop(job_id, None)
            if outcome is None:  # shut down: the actor keeps running for the next server
                return
            self._jobs.pop(job_id, None)
        try:
            self.sink.finished(job_id, outcome)
        except Exception:
            log.exception("job %s: recording its end failed", job_id)

    def _watch(self, job_id: str, actor: Any, cursor: int) -> Outcome | None:
        ray = _ray()
        job = self._jobs[job_id]
        where: dict[str, Any] | None = None
        cancel_sent = False
        while True:
            if self._closed:
                return None
            if job.cancel_at is not None:
                if where is None:
                    _kill(ray, actor)
                    return Outcome("cancelled", error="cancelled before it started")
                if not cancel_sent:
                    actor.cancel.remote()
                    cancel_sent = True
                if time.monotonic() > job.cancel_at + self.grace_s:
                    _kill(ray, actor)
                    return Outcome("cancelled", error=f"killed {self.grace_s:g} s after the cancel request")
            try:
                lines, progress, closing, at = ray.get(actor.poll.remote(cursor), timeout=CALL_TIMEOUT_S)
            except ray.exceptions.GetTimeoutError:
                continue  # waiting for a node with the resources, or a node too busy to answer
            except ray.exceptions.ActorUnavailableError:
                time.sleep(POLL_S)  # its node is unreachable: dead (then ActorDiedError follows) or back soon
                continue
            except ray.exceptions.RayActorError as e:
                _kill(ray, actor)
                return self._actor_died(ray, job_id, job, where, e)
            if where is None:
                where = at
                self.sink.started(job_id, f"{at['ip']} ({at['host']})")
            for line in lines:
                self.sink.log(job_id, line)
            cursor += len(lines)
            if progress is not None:
                self.sink.progress(job_id, *progress)
            if closing is not None:
                _kill(ray, actor)
                return _closing_outcome(closing, job.cancel_at is not None)
            time.sleep(POLL_S)

    def _actor_died(self, ray: Any, job_id: str, job: _Job, where: dict[str, Any] | None,
                    error: Exception) -> Outcome | None:
        if job.cancel_at is not None:
            return Outcome("cancelled", error="the job's actor ended after the cancel request")
        node = where["node_id"] if where else None
        if node is None or not _node_died(ray, node, str(error)):
            first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
            return Outcome("failed", error=f"worker process died: {first}")
        host = f"{where['ip']} ({where['host']})" if where else "?"
        if not job.task.idempotent or job.attempt > 1:
            return Outcome("failed", error=f"node lost: {host} left the cluster while the job ran")
        self.sink.log(job_id, f"node lost: {host} left the cluster; running the job again (its kind is idempotent)")
        work = Path(job.task.workdir)
        shutil.rmtree(work, ignore_errors=True)  # the retry starts from an empty work folder, like the first try
        work.mkdir(parents=True, exist_ok=True)
        job.attempt += 1
        actor = self._start_actor(ray, job_id, job.task, job.attempt)
        return self._watch(job_id, actor, cursor=0)


def _closing_outcome(closing: tuple[str, Any], cancel_asked: bool) -> Outcome:
    """The outcome of a job's closing message, as the local executor reads it (cancel wins)."""
    tag, value = closing
    status: Literal["failed", "cancelled"] = "cancelled" if cancel_asked else "failed"
    if tag == "done":
        if cancel_asked:
            return Outcome("cancelled", error="cancelled (the job had finished; its result was discarded)")
        return Outcome("succeeded", summary=value)
    if tag == "cancelled":
        return Outcome("cancelled", error=str(value))
    return Outcome(status, error=str(value))


def _node_died(ray: Any, node_id: str, error_text: str) -> bool:
    """Whether node ``node_id`` left the cluster (asking until the cluster's health check has decided)."""
    deadline = time.monotonic() + (0.0 if "worker process has died" in error_text else NODE_DEATH_WAIT_S)
    while True:
        alive = {n["NodeID"]: bool(n["Alive"]) for n in ray.nodes()}
        if not alive.get(node_id, False):
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.5)


def _kill(ray: Any, actor: Any) -> None:
    with contextlib.suppress(Exception):
        ray.kill(actor, no_restart=True)


def _probe(address: str) -> None:
    """Fail fast (ClusterUnavailableError) when nothing listens at ``host:port`` (``ray://`` too);
    ``auto`` is left to ``ray.init``, which fails at once when no cluster runs on this machine."""
    if address in ("", "auto", "local"):
        return
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise ClusterUnavailableError(f"ODOVIZ_RAY_ADDRESS {address!r}: give host:port, ray://host:port or auto")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as e:
        raise ClusterUnavailableError(f"Ray cluster {address!r} unreachable: {e.strerror or e}") from None
