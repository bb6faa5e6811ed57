"""Job kinds: what a compute job does, which parameters and inputs it takes.

A kind is a :class:`JobKind` subclass registered by a plugin with ``registry.add_job_kind(cls)``
(built-in kinds are listed in :data:`BUILTIN_KINDS`). The server validates a submission in its own
process (:meth:`JobKind.parse_params`, the declared :attr:`JobKind.inputs`), and a worker process
builds a fresh instance with no arguments and calls :meth:`JobKind.run`, so a kind keeps no state
between jobs and must be importable (or loadable from its plugin file) in a child process.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.paths import resolve_in_root


class JobCancelled(OdovizError):
    """Raised inside a job (``reporter.check_cancelled()``) to stop it cooperatively."""


class Reporter(Protocol):
    """What a running job talks to (implemented in the worker process by ``executor.py``).

    Attributes:
        env: where the job runs (data root, state folder, plugin folders).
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
class JobEnv:
    """The server context a job may need; plain paths so it crosses process boundaries.

    Attributes:
        data_root: the data root the job's inputs were resolved in.
        state_dir: the server's state folder (e.g. its trajectory cache ``state_dir/"cache"``).
        plugin_dirs: plugin folders, so a job can build the same parser registry as the server.
    """

    data_root: Path
    state_dir: Path
    plugin_dirs: tuple[Path, ...] = ()

    def registry(self) -> Any:
        """The plugin registry (built once per worker process and reused by its later jobs)."""
        key = (self.plugin_dirs,)
        if key not in _REGISTRIES:
            from odoviz_server.registry import build_registry

            _REGISTRIES[key] = build_registry(self.plugin_dirs)
        return _REGISTRIES[key]


_REGISTRIES: dict[tuple[tuple[Path, ...]], Any] = {}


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


class JobKind:
    """Base of every job kind. Subclasses set the class attributes and implement :meth:`run`.

    Attributes:
        name: lower case, no spaces; the ``kind`` of a submission.
        description: one line for listings.
        params_model: a pydantic model (``extra="forbid"``) of the parameters; a kind without one
            overrides :meth:`parse_params` (and :meth:`params_schema`).
        inputs: the declared input paths.
    """

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    params_model: ClassVar[type[BaseModel] | None] = None
    inputs: ClassVar[tuple[InputSpec, ...]] = ()

    def parse_params(self, raw: Mapping[str, Any]) -> Any:
        """The validated parameters (a ``params_model`` instance).

        Raises:
            ConfError: naming each bad parameter, e.g. ``params.every_m: Input should be ...``.
        """
        if self.params_model is None:
            if raw:
                raise ConfError(f"job kind {self.name!r} takes no parameters, got {sorted(raw)}")
            return None
        try:
            return self.params_model.model_validate(dict(raw))
        except ValidationError as e:
            problems = "; ".join(f"params.{'.'.join(map(str, err['loc']))}: {err['msg']}" for err in e.errors())
            raise ConfError(f"job kind {self.name!r}: {problems}") from None

    def params_schema(self) -> dict[str, Any]:
        """JSON schema of the parameters (empty object schema when there are none)."""
        if self.params_model is None:
            return {"type": "object", "properties": {}, "additionalProperties": False}
        return self.params_model.model_json_schema()

    def describe(self) -> dict[str, Any]:
        """What ``GET /api/jobs/kinds`` lists for this kind."""
        return {"name": self.name, "description": self.description, "params_schema": self.params_schema(),
                "inputs": [spec.to_dict() for spec in self.inputs]}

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


# -- built-in: adaptive sampling -------------------------------------------------------------

class SampleParams(BaseModel):
    """Parameters of the ``sample`` kind; an omitted threshold takes the parser's default."""

    model_config = ConfigDict(extra="forbid")

    every_m: float | None = Field(default=None, ge=0, description="τ_d in metres")
    every_deg: float | None = Field(default=None, ge=0, description="τ_θ in degrees ('inf' = uniform in distance)")
    parser: str | None = Field(default=None, description="parser name (default: detect)")
    conf: dict[str, Any] | None = Field(default=None, description="parser conf")


class SampleKind(JobKind):
    """Adaptive sampling (Algorithm 1) of one trajectory; the result is the sampled-poses export record."""

    name = "sample"
    description = "adaptively sample a trajectory; writes sampled_poses.json (docs/exports.md)"
    params_model = SampleParams
    inputs = (InputSpec("trajectory", "the trajectory file, relative to the data root", type="file"),)
    output = "sampled_poses.json"

    def run(self, params: SampleParams, inputs: dict[str, Path], workdir: Path,
            reporter: Reporter) -> dict[str, Any]:
        from odoviz_server import curation
        from odoviz_server.exports import Traversal, write_export
        from odoviz_server.paths import relative_to_root
        from odoviz_server.store import TrajectoryStore

        env = reporter.env
        reporter.progress(0.0, "loading")
        store = TrajectoryStore(env.registry(), env.state_dir / "cache", data_root=env.data_root)
        loaded = store.open(inputs["trajectory"], params.parser, params.conf,
                            lambda f, m: reporter.progress(0.8 * f, m))
        reporter.check_cancelled()
        traversal = Traversal.of(loaded)
        reporter.progress(0.85, "sampling")
        kept = curation.sample(traversal, params.every_m, params.every_deg)
        write_export(workdir / self.output, curation.sampled_export(traversal, kept, env.data_root))
        shown = relative_to_root(env.data_root, inputs["trajectory"])
        reporter.log(f"{shown}: kept {len(kept.indices)} of {len(loaded.trajectory)} poses")
        reporter.progress(1.0, "done")
        return {"file": self.output, "trajectory": shown, "parser": loaded.parser.name,
                "count": len(kept.indices), "total_poses": len(loaded.trajectory),
                "every_m": kept.every_m, "every_deg": None if math.isinf(kept.every_deg) else kept.every_deg}


#: Kinds every runner offers, before the plugins' ones.
BUILTIN_KINDS: tuple[type[JobKind], ...] = (SampleKind,)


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
