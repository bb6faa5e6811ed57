"""Job kinds: what a compute job does, which parameters and inputs it takes.

A kind is a :class:`JobKind` subclass registered by a plugin with ``registry.add_job_kind(cls)``
(the built-in ones too, e.g. ``sample`` in ``plugins/curation_jobs.py``). The server validates a
submission in its own process (:meth:`JobKind.parse_params`, the declared :attr:`JobKind.inputs`), and a worker process
builds a fresh instance with no arguments and calls :meth:`JobKind.run`, so a kind keeps no state
between jobs and must be importable (or loadable from its plugin file) in a child process.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol

from pydantic import BaseModel, ValidationError

from odoviz_server.errors import ConfError, MissingExtraError, OdovizError
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.jobs.job_refs import JobRef
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.paths import resolve_in_root
from odoviz_server.settings import Settings

#: Optional extras of the package (pyproject ``[project.optional-dependencies]``) a kind may need,
#: with the modules each provides; :attr:`JobKind.requires_extra` names one.
EXTRA_MODULES: dict[str, tuple[str, ...]] = {"train": ("torch", "torchvision")}


def missing_extra_module(extra: str) -> str | None:
    """The first module of optional extra ``extra`` that is not installed (None: all are).

    Looks the modules up without importing them, so listing kinds stays cheap.
    """
    import importlib.util

    for module in EXTRA_MODULES.get(extra, ()):
        if importlib.util.find_spec(module) is None:
            return module
    return None


class JobCancelled(OdovizError):
    """Raised inside a job (``reporter.check_cancelled()``) to stop it cooperatively."""


class Reporter(Protocol):
    """What a running job talks to (implemented in the worker process by ``executor.py``).

    Attributes:
        env: where the job runs: the server's settings (``env.data_root``, ``env.state_dir``, ...)
            and ``env.registry()``.
    """

    env: JobEnv

    def progress(self, fraction: float, message: str = "") -> None:
        """Report ``fraction`` in [0, 1] done, with a short message; cheap to call often."""

    def log(self, line: str) -> None:
        """Append one line to the job's log."""

    def cancelled(self) -> bool:
        """True once the user asked to cancel: the job should stop soon (it is killed after a grace period)."""

    def check_cancelled(self) -> None:
        """Raise :class:`JobCancelled` when :meth:`cancelled` is true."""


@dataclass(frozen=True)
class Resources:
    """What one job of a kind needs on the node that runs it (docs/cluster.md, "Resource requests").

    The local executor ignores them (its bound is ``Settings.job_workers``); the Ray executor asks the
    cluster's scheduler for them, so a job waits for a node that has them free.

    Attributes:
        cpus: CPU cores reserved for the job (fractions allowed: Ray's logical CPUs).
        gpus: GPUs reserved (0: none; the job then sees no GPU, ``CUDA_VISIBLE_DEVICES`` empty).
        memory_mb: memory reserved for scheduling, MiB (None: no reservation; nothing enforces it).
        gpu_if_available: ask for ``gpus`` only when the cluster has GPUs at all, else run on CPU
            (``device: auto``); False: ``gpus`` is a hard requirement (``device: cuda``).
    """

    cpus: float = 1.0
    gpus: float = 0.0
    memory_mb: int | None = None
    gpu_if_available: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {"cpus": self.cpus, "gpus": self.gpus, "memory_mb": self.memory_mb,
                "gpu_if_available": self.gpu_if_available}

    @classmethod
    def for_device(cls, device: str, cpus: float = 1.0, memory_mb: int | None = None) -> Resources:
        """A PyTorch job's request for its ``device`` parameter: ``cuda`` (or ``cuda:N``) needs a GPU,
        ``auto`` takes one when the cluster has any (as locally it takes CUDA when present), else none."""
        if device.startswith("cuda"):
            return cls(cpus, 1.0, memory_mb)
        if device == "auto":
            return cls(cpus, 1.0, memory_mb, gpu_if_available=True)
        return cls(cpus, 0.0, memory_mb)


#: ``map(fn, items, chunk_size, cancelled) -> iterator of fn(chunk)``, in chunk order (see
#: :meth:`JobEnv.map_chunks`). A distributed executor puts its own into the env a job sees.
ChunkMap = Callable[[Callable[[list[Any]], Any], Sequence[Any], int, Callable[[], bool] | None], Iterator[Any]]


def map_in_process(fn: Callable[[list[Any]], Any], items: Sequence[Any], chunk_size: int,
                   cancelled: Callable[[], bool] | None = None) -> Iterator[Any]:
    """The plain :data:`ChunkMap`: ``fn`` over consecutive chunks of ``items`` in this process; stops
    (yields no more) once ``cancelled()`` is true."""
    if chunk_size < 1:
        raise ConfError(f"chunk_size must be >= 1, got {chunk_size}")
    for lo in range(0, len(items), chunk_size):
        if cancelled is not None and cancelled():
            return
        yield fn(list(items[lo:lo + chunk_size]))


#: ``factory(plugin_dirs) -> Registry``: builds the plugin registry a job uses. It crosses into the
#: worker process by pickling, so it must be a module-level function (the app passes
#: ``odoviz_server.registry.build_registry``; the job framework sits below the registry and never imports it).
RegistryFactory = Callable[[Sequence[Path]], Any]


@dataclass(frozen=True)
class JobEnv:
    """The server context a job may need: the server's settings and how to build its plugin registry.

    Plain, picklable data, so it crosses process boundaries with the task (docs/jobs.md).

    Attributes:
        settings: the server's :class:`~odoviz_server.settings.Settings` (data root, state folder,
            plugin folders, ...), exactly as the runner was given them.
        registry_factory: builds the registry from ``settings.plugin_dirs``; None when the runner
            gives its jobs none (then :meth:`registry` raises).
        registry_cache: plugin folders -> the registry built for them. The worker process hands every
            job an env sharing one cache, so the registry is built once per worker, not once per job.
    """

    settings: Settings
    registry_factory: RegistryFactory | None = None
    registry_cache: dict[tuple[Path, ...], Any] = field(default_factory=dict, compare=False, repr=False)
    chunk_map: ChunkMap | None = field(default=None, compare=False, repr=False)
    #: The store :meth:`store` built: one per env, i.e. per job in a worker (:meth:`sharing` starts empty).
    store_cache: dict[str, TrajectoryStore] = field(default_factory=dict, compare=False, repr=False)

    @property
    def distributed(self) -> bool:
        """Whether :meth:`map_chunks` spreads chunks over other processes or machines (the Ray executor)."""
        return self.chunk_map is not None

    def map_chunks(self, fn: Callable[[list[Any]], Any], items: Sequence[Any], chunk_size: int,
                   cancelled: Callable[[], bool] | None = None) -> Iterator[Any]:
        """``fn(chunk)`` for consecutive chunks of ``items`` (``chunk_size`` items each, the last
        shorter), yielded in chunk order: with the Ray executor the chunks run as cluster tasks (``fn``
        must be picklable: a module-level function or a ``functools.partial`` of one), otherwise one
        after the other in this process. Either way the results are the same, in the same order.

        Args:
            cancelled: polled between chunks; once true no more results are yielded.
        """
        mapper = self.chunk_map or map_in_process
        return mapper(fn, items, chunk_size, cancelled)

    @property
    def data_root(self) -> Path:
        """The data root the job's inputs were resolved in."""
        return self.settings.data_root

    def files(self) -> ConfinedFiles:
        """The opener a job reads data-root files through (docs/parsers.md, "Opening files"): a
        symlink leading outside the data root is refused with PathError, never read."""
        return ConfinedFiles(self.data_root)

    @property
    def state_dir(self) -> Path:
        """The server's state folder (its trajectory cache is ``state_dir/"cache"``)."""
        return self.settings.state_dir

    @property
    def plugin_dirs(self) -> tuple[Path, ...]:
        """The plugin folders the server loaded, so a job can build the same registry."""
        return tuple(self.settings.plugin_dirs)

    def registry(self) -> Any:
        """The plugin registry for :attr:`plugin_dirs` (built on first use, then reused from the cache).

        Raises:
            ConfError: the runner was given no ``registry_factory``.
        """
        key = self.plugin_dirs
        if key not in self.registry_cache:
            if self.registry_factory is None:
                raise ConfError("this job runner gives its jobs no plugin registry "
                                "(build it with JobRunner(..., registry_factory=build_registry))")
            self.registry_cache[key] = self.registry_factory(key)
        return self.registry_cache[key]

    def store(self) -> TrajectoryStore:
        """The trajectory store a job loads through, built from the server's settings like the app's
        (:meth:`TrajectoryStore.from_settings`: its disk cache, data root, memory bounds and parser
        input limits), so a job refuses what the server refuses. Built on first use, then reused.

        Raises:
            ConfError: the runner was given no ``registry_factory`` (from :meth:`registry`).
        """
        if "store" not in self.store_cache:
            self.store_cache["store"] = TrajectoryStore.from_settings(self.registry(), self.settings)
        return self.store_cache["store"]

    def sharing(self, cache: dict[tuple[Path, ...], Any]) -> JobEnv:
        """This env with ``cache`` as its registry cache (the worker's one per process) and a store of its own."""
        return replace(self, registry_cache=cache, store_cache={})


@dataclass(frozen=True)
class InputSpec:
    """One declared input of a kind: a path relative to the data root.

    Attributes:
        name: the input's key in a submission's ``inputs``.
        description: shown by ``GET /api/jobs/kinds`` and ``odoviz jobs kinds``.
        required: whether a submission must give it.
        type: ``"file"``, ``"dir"`` or ``"any"``: what the path must be.
    """

    name: str
    description: str = ""
    required: bool = True
    type: Literal["file", "dir", "any"] = "any"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "description": self.description, "required": self.required,
                "type": self.type}


def numbered_file_inputs(name: str, first: str, more: str, count: int) -> tuple[InputSpec, ...]:
    """File inputs for a kind that takes 1 to ``count`` of the same thing: ``name`` (required,
    described by ``first``), then the optional ``name_2`` .. ``name_<count>`` (described by ``more``)."""
    extra = tuple(InputSpec(f"{name}_{k}", more, required=False, type="file") for k in range(2, count + 1))
    return (InputSpec(name, first, type="file"), *extra)


class JobKind:
    """Base of every job kind. Subclasses set the class attributes and implement :meth:`run`.

    Attributes:
        name: lower case, no spaces; the ``kind`` of a submission.
        description: one line for listings.
        params_model: a pydantic model (``extra="forbid"``) of the parameters; a kind without one
            overrides :meth:`parse_params` (and :meth:`params_schema`).
        inputs: the declared input paths.
        requires_extra: the optional extra the kind needs (a key of :data:`EXTRA_MODULES`, e.g.
            ``"train"`` for PyTorch), or None. Without it installed the kind is still listed, with
            ``available: false``, and a submission raises :class:`MissingExtraError`.
        job_refs: parameters that name an earlier job whose result file the job reads (a job
            as another job's input); checked at submission.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    params_model: ClassVar[type[BaseModel] | None] = None
    inputs: ClassVar[tuple[InputSpec, ...]] = ()
    requires_extra: ClassVar[str | None] = None
    #: What a job needs on the node that runs it (the Ray executor requests it; docs/cluster.md).
    resources: ClassVar[Resources] = Resources()
    #: Whether running the job again from an empty work folder gives the same result and has no
    #: effect beyond it: then a job whose node died is retried once (docs/cluster.md, "Faults").
    idempotent: ClassVar[bool] = False
    #: Parameters naming an earlier job whose result the job reads (``job_refs.py``); the runner
    #: checks them at submission.
    job_refs: ClassVar[tuple[JobRef, ...]] = ()

    def check_available(self) -> None:
        """Raise :class:`MissingExtraError` when the kind's optional extra is not installed."""
        if self.requires_extra is not None:
            missing = missing_extra_module(self.requires_extra)
            if missing is not None:
                raise MissingExtraError(self.requires_extra, f"job kind {self.name!r}", missing)

    def parse_params(self, raw: Mapping[str, Any]) -> Any:
        """The validated parameters (a ``params_model`` instance).

        Raises:
            ConfError: naming each bad parameter, e.g. ``params.every_m: Input should be ...``.
            MissingExtraError: the kind's :attr:`requires_extra` is not installed (checked first, so a
                submission without it fails at once, naming the extra).
        """
        self.check_available()
        if self.params_model is None:
            if raw:
                raise ConfError(f"job kind {self.name!r} takes no parameters, got {sorted(raw)}")
            return None
        try:
            return self.params_model.model_validate(dict(raw))
        except ValidationError as e:
            problems = "; ".join(f"params.{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
            raise ConfError(f"job kind {self.name!r}: {problems}") from None

    def resources_for(self, params: Any) -> Resources:
        """The resources a job with these (parsed) parameters needs. By default :attr:`resources`;
        for parameters with a ``device`` field (the PyTorch kinds' ``auto``/``cpu``/``cuda``) a GPU
        as :meth:`Resources.for_device` says, so a cuda job waits for a GPU node. A kind may override it.
        """
        device = getattr(params, "device", None)
        if isinstance(device, str) and self.resources.gpus == 0:
            return Resources.for_device(device, self.resources.cpus, self.resources.memory_mb)
        return self.resources

    def params_schema(self) -> dict[str, Any]:
        """JSON schema of the parameters (empty object schema when there are none)."""
        if self.params_model is None:
            return {"type": "object", "properties": {}, "additionalProperties": False}
        return self.params_model.model_json_schema()

    def describe(self) -> dict[str, Any]:
        """What ``GET /api/jobs/kinds`` lists for this kind."""
        extra = self.requires_extra
        return {"name": self.name, "description": self.description, "params_schema": self.params_schema(),
                "inputs": [spec.to_dict() for spec in self.inputs], "requires_extra": extra,
                "available": extra is None or missing_extra_module(extra) is None,
                "job_refs": [ref.to_dict() for ref in self.job_refs],
                "resources": self.resources.to_dict(), "idempotent": self.idempotent}

    def run(self, params: Any, inputs: dict[str, Path], workdir: Path, reporter: Reporter) -> dict[str, Any]:
        """Do the work in ``workdir`` (an empty folder that becomes the result on success).

        Args:
            params: what :meth:`parse_params` returned.
            inputs: declared input name -> absolute path inside the data root (optional ones absent).
            workdir: write result files here; it is renamed to ``result/`` only when this returns.
            reporter: progress, log, cancellation.
        Returns:
            A JSON-able summary (stored in the job record, ``GET /api/jobs/{id}/result``).
        """
        raise NotImplementedError(f"job kind {self.name!r} does not implement run()")


def resolve_inputs(kind: JobKind, inputs: Mapping[str, str] | Sequence[str] | None,
                   data_root: Path) -> tuple[dict[str, str], dict[str, str]]:
    """(name -> relative path as given, name -> absolute path) of a submission's inputs.

    Raises:
        ConfError: unknown or missing input, too many positional ones, wrong type (file/dir).
        PathError / NotFoundError: from :func:`resolve_in_root`.
    """
    specs = {spec.name: spec for spec in kind.inputs}
    if inputs is None:
        given: dict[str, str] = {}
    elif isinstance(inputs, Mapping):
        given = {str(k): str(v) for k, v in inputs.items()}
    else:
        if len(inputs) > len(kind.inputs):
            raise ConfError(f"inputs: kind {kind.name!r} takes at most {len(kind.inputs)} inputs, got {len(inputs)}")
        given = {spec.name: str(path) for spec, path in zip(kind.inputs, inputs, strict=False)}
    unknown = sorted(set(given) - set(specs))
    if unknown:
        raise ConfError(f"inputs: unknown {unknown} (kind {kind.name!r} takes: {', '.join(specs) or 'none'})")
    missing = [name for name, spec in specs.items() if spec.required and name not in given]
    if missing:
        raise ConfError(f"inputs.{missing[0]}: required by kind {kind.name!r} ({specs[missing[0]].description})")
    absolute = {}
    for name, relative in given.items():
        path = resolve_in_root(data_root, relative)
        wanted = specs[name].type
        if (wanted == "file" and not path.is_file()) or (wanted == "dir" and not path.is_dir()):
            raise ConfError(f"inputs.{name}: {relative!r} is not a {'folder' if wanted == 'dir' else wanted}")
        absolute[name] = str(path)
    return given, absolute


def plain_params(value: Any) -> Any:
    """Parameters as stored: JSON has no infinity, so ±inf and nan become the strings pydantic reads back."""
    if isinstance(value, float) and (value != value or value in (float("inf"), float("-inf"))):
        return str(value)
    if isinstance(value, Mapping):
        return {str(k): plain_params(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain_params(v) for v in value]
    return value


def check_kind(kind: Any) -> type[JobKind]:
    """``kind`` if it is a usable JobKind subclass; PluginError-free check used by the registry.

    Raises:
        ConfError: not a JobKind subclass, or a bad name.
    """
    if not (isinstance(kind, type) and issubclass(kind, JobKind)):
        raise ConfError(f"a job kind must be a JobKind subclass, got {kind!r}")
    name = kind.name
    if not name or name != name.lower() or " " in name or "/" in name:
        raise ConfError(f"job kind name {name!r} must be lower case without spaces or '/'")
    return kind
