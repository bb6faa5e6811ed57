"""PyTorch access for the training code: a typed error without it, device choice, seeding.

Nothing in this module imports torch at import time; :func:`require_torch` does, inside a function,
so a server without the ``train`` extra can import every training module (to list the job kinds).
"""

from __future__ import annotations

import importlib.util
import os
import random
from types import ModuleType
from typing import Any, Literal

import numpy as np

from odoviz_server.errors import ConfError, MissingExtraError
from odoviz_server.training import TRAIN_EXTRA

Device = Literal["auto", "cpu", "cuda"]
#: Modules the ``train`` extra provides, in the order they are checked.
TRAIN_MODULES = ("torch", "torchvision")


def missing_train_module() -> str | None:
    """The first module of the ``train`` extra that cannot be imported, or None when all can.

    Cheap: it looks the modules up (``find_spec``) without importing them.
    """
    for name in TRAIN_MODULES:
        if importlib.util.find_spec(name) is None:
            return name
    return None


def train_available() -> bool:
    """Whether the ``train`` extra (torch and torchvision) is installed."""
    return missing_train_module() is None


def require_torch(what: str = "training") -> ModuleType:
    """The ``torch`` module.

    Args:
        what: named in the error, e.g. ``"job kind 'train_descriptor'"``.
    Raises:
        MissingExtraError: torch (or torchvision) is not installed; it names ``odoviz-server[train]``.
    """
    missing = missing_train_module()
    if missing is not None:
        raise MissingExtraError(TRAIN_EXTRA, what, missing)
    import torch

    return torch


def pick_device(device: str = "auto") -> Any:
    """The ``torch.device`` to train or embed on.

    Args:
        device: ``"auto"`` (CUDA when a GPU is visible, else the CPU), ``"cpu"`` or ``"cuda"``
            (also ``"cuda:N"`` for GPU N).
    Raises:
        ConfError: an unknown name, or CUDA asked for where torch sees no GPU (or no such GPU index).
    """
    torch = require_torch()
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if device == "cuda" or device.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ConfError(f"device {device!r}: torch sees no CUDA GPU here (torch {torch.__version__}, "
                            f"built with CUDA {torch.version.cuda or 'none'}); use device 'auto' or 'cpu'")
        index = device.partition(":")[2]
        if index and (not index.isdigit() or int(index) >= torch.cuda.device_count()):
            raise ConfError(f"device {device!r}: there are {torch.cuda.device_count()} GPUs (cuda:0 ...)")
        return torch.device(device)
    raise ConfError(f"device {device!r}: expected 'auto', 'cpu' or 'cuda'")


def describe_device(dev: Any) -> dict[str, Any]:
    """What a result records about the device: ``{"device": "cuda:0", "name": "NVIDIA H100 ..."}``."""
    torch = require_torch()
    if dev.type == "cuda":
        index = dev.index if dev.index is not None else torch.cuda.current_device()
        return {"device": f"cuda:{index}", "name": torch.cuda.get_device_name(index)}
    return {"device": "cpu", "name": "cpu", "threads": torch.get_num_threads()}


def seed_everything(seed: int) -> np.random.Generator:
    """Seed Python's, numpy's and torch's generators (all devices); returns a numpy Generator for
    the caller's own draws (batches, augmentation), so a run is repeatable from ``seed`` alone."""
    torch = require_torch()
    random.seed(seed)
    np.random.seed(seed % 2**32)  # noqa: NPY002 (third-party code may still use the global state)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def set_threads(threads: int | None = None) -> int:
    """Set torch's CPU thread count (``None``: half the CPUs, at least 1) and return it.

    Why not all CPUs: the job runner runs two jobs at once by default, and torch's thread pools spin
    while they wait, so two jobs (or a job and the server) each using every core run several times
    slower than with half each (measured: a tiny-backbone batch took 1.8 s with 2 threads and 0.5 s
    with 1 on a loaded 2-CPU machine).
    """
    torch = require_torch()
    n = threads if threads is not None else max(1, (os.cpu_count() or 1) // 2)
    torch.set_num_threads(n)
    return n
