"""Training checkpoints: atomic save and load of a whole training state, and finding the
checkpoint of an earlier job to resume from.

A checkpoint is one ``torch.save`` file (a dict of tensors and plain Python values only, so it loads
with ``weights_only=True``) holding:

* ``model`` / ``optimizer`` / ``scheduler``: the ``state_dict()`` of each (the last two may be None);
* ``epoch``: epochs completed; ``step``: batches trained so far (the review files' step numbers);
* ``curve``: the per-epoch records so far (loss, learning rate, validation metrics), so a resumed
  job continues the same curve;
* ``config``: how to rebuild the model (its constructor's parameters) and what it was trained on;
* ``rng``: the state of torch's, numpy's (the caller's Generator) and Python's generators, so the
  resumed run draws what the uninterrupted run would have drawn;
* ``extra``: anything else the caller wants back (e.g. early-stopping counters).

It is written to a temp file next to the target and renamed over it (``io/atomic.py``), so a crash
during the save leaves the previous checkpoint whole.

Where: a job keeps its checkpoint in ``state_dir/jobs/<id>/checkpoint/`` beside (not inside) its work
folder, because the job runner removes the work folder of a cancelled job and a cancelled job must
stay resumable (docs/training.md, "Checkpoints and resume").
"""

from __future__ import annotations

import random
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, NotFoundError
from odoviz_server.io.atomic import atomic_file
from odoviz_server.training.torch_support import require_torch

CHECKPOINT_DIR = "checkpoint"
CHECKPOINT_FILE = "last.pt"
FORMAT = "odoviz-training-checkpoint/1"
JOB_ID = re.compile(r"^[0-9a-f]{32}$")


@dataclass
class Checkpoint:
    """A loaded checkpoint (see the module docstring for the fields)."""

    model: dict[str, Any]
    epoch: int
    step: int
    curve: list[dict[str, Any]]
    config: dict[str, Any]
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None
    rng: dict[str, Any] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)


def rng_state(generator: np.random.Generator | None = None) -> dict[str, Any]:
    """The state of torch's CPU (and CUDA) generators, Python's ``random`` and ``generator``."""
    torch = require_torch()
    state: dict[str, Any] = {"torch": torch.get_rng_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    if generator is not None:
        state["numpy"] = generator.bit_generator.state
    return state


def restore_rng(state: dict[str, Any], generator: np.random.Generator | None = None) -> None:
    """Put back what :func:`rng_state` saved (CUDA states only where the GPUs are still there)."""
    torch = require_torch()
    if "torch" in state:
        torch.set_rng_state(state["torch"])
    if "python" in state:
        random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all(state["cuda"])
    if generator is not None and "numpy" in state:
        generator.bit_generator.state = state["numpy"]


def save_checkpoint(path: Path, *, model: Any, epoch: int, step: int, curve: list[dict[str, Any]],
                    config: dict[str, Any], optimizer: Any = None, scheduler: Any = None,
                    generator: np.random.Generator | None = None, extra: dict[str, Any] | None = None) -> None:
    """Write the training state to ``path`` atomically (temp file + rename, flushed to disk).

    Args:
        path: the checkpoint file (its folder is created).
        model, optimizer, scheduler: torch objects with ``state_dict()`` (the last two optional).
        epoch: epochs completed; step: batches trained so far.
        curve: per-epoch records (JSON-able dicts).
        config: plain values that rebuild the model and describe the run.
        generator: the numpy Generator the training draws from (its state is saved).
        extra: more plain values to get back on resume.
    """
    torch = require_torch()
    payload = {
        "format": FORMAT, "model": _cpu(model.state_dict()), "epoch": int(epoch), "step": int(step),
        "curve": list(curve), "config": dict(config),
        "optimizer": None if optimizer is None else optimizer.state_dict(),
        "scheduler": None if scheduler is None else scheduler.state_dict(),
        "rng": rng_state(generator), "extra": dict(extra or {}),
    }
    with atomic_file(Path(path), fsync=True) as f:
        torch.save(payload, f)


def load_checkpoint(path: Path, map_location: Any = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        NotFoundError: no such file.
        ConfError: the file is not such a checkpoint (corrupt, or another format).
    """
    torch = require_torch()
    path = Path(path)
    if not path.is_file():
        raise NotFoundError(f"checkpoint {path.name}: no such file")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # pickle, zip and torch's own errors: all mean "not a usable checkpoint"
        raise ConfError(f"checkpoint {path.name}: cannot be read ({type(e).__name__}: {e})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ConfError(f"checkpoint {path.name}: not an odoviz training checkpoint (format {FORMAT})")
    return Checkpoint(model=payload["model"], epoch=payload["epoch"], step=payload["step"],
                      curve=list(payload["curve"]), config=dict(payload["config"]),
                      optimizer=payload["optimizer"], scheduler=payload["scheduler"],
                      rng=dict(payload["rng"]), extra=dict(payload["extra"]))


def resume_into(checkpoint: Checkpoint, *, model: Any, optimizer: Any = None, scheduler: Any = None,
                generator: np.random.Generator | None = None) -> None:
    """Load the states of ``checkpoint`` into freshly built objects and restore the generators.

    Raises:
        ConfError: the model's layers do not match (e.g. resumed with another architecture).
    """
    try:
        model.load_state_dict(checkpoint.model)
    except RuntimeError as e:
        raise ConfError(f"resume: the checkpoint's weights do not fit this model ({str(e).splitlines()[0]})") from None
    if optimizer is not None and checkpoint.optimizer is not None:
        optimizer.load_state_dict(checkpoint.optimizer)
    if scheduler is not None and checkpoint.scheduler is not None:
        scheduler.load_state_dict(checkpoint.scheduler)
    restore_rng(checkpoint.rng, generator)


def job_checkpoint_path(workdir: Path) -> Path:
    """Where the job whose work folder is ``workdir`` keeps its checkpoint (beside ``work/``)."""
    return Path(workdir).parent / CHECKPOINT_DIR / CHECKPOINT_FILE


def find_job_checkpoint(state_dir: Path, job_id: str) -> Path:
    """The last checkpoint of job ``job_id`` (any final state: succeeded, failed, cancelled, interrupted).

    Raises:
        ConfError: ``job_id`` is not a job id (32 lower-case hex digits).
        NotFoundError: that job has no checkpoint (it never finished an epoch, or was deleted).
    """
    if not JOB_ID.match(job_id):
        raise ConfError(f"resume_from {job_id!r}: not a job id (32 hex digits, as GET /api/jobs lists)")
    path = Path(state_dir) / "jobs" / job_id / CHECKPOINT_DIR / CHECKPOINT_FILE
    if not path.is_file():
        raise NotFoundError(f"resume_from {job_id!r}: that job has no checkpoint (it finished no epoch, "
                            f"or it was deleted)")
    return path


def job_folders(state_dir: Path, job_id: str) -> list[Path]:
    """The folders of job ``job_id`` that may hold its output files: ``result/`` then ``work/``."""
    base = Path(state_dir) / "jobs" / job_id
    return [p for p in (base / "result", base / "work") if p.is_dir()]


def _cpu(state: dict[str, Any]) -> dict[str, Any]:
    """A state dict with every tensor on the CPU, so a GPU checkpoint resumes on a CPU-only machine."""
    return {k: v.detach().cpu() if hasattr(v, "detach") else v for k, v in state.items()}
