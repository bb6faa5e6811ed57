"""The scene classifier: a linear layer (latent_dim → classes, no activation) on the frozen μ of a
trained VAE, trained with cross-entropy, labels from a CSV of image → class (docs/scene_descriptors.md).

The labels file has one ``image,class`` row per image (a first row ``image,class`` is a header; blank
lines and ``#`` lines are skipped); image paths are relative to the CSV's folder and must stay inside
it and the data root. The split is stratified: each class gives ``validation_fraction`` of its images
(at least one when it has two or more) to validation, drawn from ``seed``.
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.paths import relative_to_root, resolve_in_root
from odoviz_server.training.vae import ConvVAE, VAEEncoder, to_input
from odoviz_server.training.vae_training import BEST_FILE, WEIGHTS_FILE, EarlyStopping

DEFAULT_CLASSES = ("rural", "suburban", "urban")
_JOB_ID = re.compile(r"^[0-9a-f]{32}$")


@dataclass(frozen=True)
class LabelledImages:
    """The rows of a labels CSV: absolute image paths, their class indices, the class names."""

    paths: list[Path]
    labels: np.ndarray  # (N,) int64 indices into classes
    classes: tuple[str, ...]
    names: list[str]  # the image paths as written in the CSV


def read_labels(csv_path: Path, data_root: Path, classes: Sequence[str] = DEFAULT_CLASSES) -> LabelledImages:
    """Parse a labels CSV (see the module docstring).

    Raises:
        ParseError: a row without two fields, a class not in ``classes``, a duplicate image, no rows.
        PathError: an image path leaving the CSV's folder or the data root. NotFoundError: a missing image.
    """
    text = Path(csv_path).read_text(encoding="utf-8-sig")
    folder = relative_to_root(data_root, Path(csv_path).parent)
    index = {name: i for i, name in enumerate(classes)}
    paths, labels, names, seen = [], [], [], set()
    for line_no, row in enumerate(csv.reader(io.StringIO(text)), start=1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if len(row) < 2:
            raise ParseError(csv_path, "expected 'image,class'", line=line_no)
        image, label = row[0].strip(), row[1].strip()
        if line_no == 1 and image.lower() == "image" and label.lower() in ("class", "label"):
            continue
        if label not in index:
            raise ParseError(csv_path, f"class {label!r} is not one of {', '.join(classes)}", line=line_no,
                             field="class")
        if image in seen:
            raise ParseError(csv_path, f"image {image!r} is listed twice", line=line_no, field="image")
        seen.add(image)
        relative = image if folder == "." else f"{folder}/{image}"
        paths.append(resolve_in_root(data_root, relative))
        labels.append(index[label])
        names.append(image)
    if not paths:
        raise ParseError(csv_path, "no labelled images")
    return LabelledImages(paths, np.asarray(labels, np.int64), tuple(classes), names)


def vae_weights_of_job(state_dir: Path, job_id: str) -> Path:
    """The trained VAE of ``train_vae`` job ``job_id``: its result's weights, else (an unfinished job)
    the best weights its checkpoint folder holds.

    Raises:
        ConfError: not a job id. NotFoundError: that job has neither.
    """
    if not _JOB_ID.match(job_id):
        raise ConfError(f"vae_job {job_id!r}: not a job id (32 hex digits, as GET /api/jobs lists)")
    base = Path(state_dir) / "jobs" / job_id
    for candidate in (base / "result" / WEIGHTS_FILE, base / "checkpoint" / BEST_FILE):
        if candidate.is_file():
            return candidate
    raise NotFoundError(f"vae_job {job_id!r}: no trained VAE there (not a finished train_vae job, or deleted)")


@torch.no_grad()
def embed(vae: ConvVAE, images: np.ndarray, device: Any, batch_size: int = 256) -> np.ndarray:
    """(N, latent_dim) float32 μ of (N, S, S, 3) uint8 ``images`` through the frozen, fused encoder."""
    encoder = VAEEncoder(vae).to(device)
    out = [encoder(to_input(images[i:i + batch_size], device)).cpu().numpy()
           for i in range(0, len(images), batch_size)]
    return np.concatenate(out).astype(np.float32)


def stratified_split(labels: np.ndarray, validation_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, validation) sorted indices: per class, ``round(n·fraction)`` images (at least 1 when the
    class has 2 or more and the fraction is > 0) to validation, drawn from ``seed``.

    Raises:
        ConfError: fraction outside [0, 1).
    """
    if not 0.0 <= validation_fraction < 1.0:
        raise ConfError(f"validation_fraction must be in [0, 1), got {validation_fraction}")
    rng = np.random.default_rng(seed)
    train: list[int] = []
    val: list[int] = []
    for c in np.unique(labels):
        members = rng.permutation(np.flatnonzero(labels == c))
        n_val = 0 if validation_fraction == 0 or len(members) < 2 else max(1, round(len(members) * validation_fraction))
        val.extend(members[:n_val])
        train.extend(members[n_val:])
    return np.sort(np.asarray(train, np.int64)), np.sort(np.asarray(val, np.int64))


def confusion_matrix(true: np.ndarray, predicted: np.ndarray, n_classes: int) -> np.ndarray:
    """(C, C) int64 counts: row = true class, column = predicted class."""
    matrix = np.zeros((n_classes, n_classes), np.int64)
    np.add.at(matrix, (np.asarray(true, np.int64), np.asarray(predicted, np.int64)), 1)
    return matrix


@dataclass(frozen=True)
class HeadConfig:
    """Training of the linear head: Adam, mini-batches, early stopping on the validation loss."""

    epochs: int = 1000
    patience: int = 10
    batch_size: int = 32
    lr: float = 0.01
    seed: int = 0


@dataclass
class LinearHead:
    """The trained head as plain arrays, applied to raw μ: ``logits = μ @ weight.T + bias``.

    Attributes:
        weight: (C, D); bias: (C,); epochs: epochs trained; best_epoch: the one kept;
        curve: per-epoch train/validation loss.
    """

    weight: np.ndarray
    bias: np.ndarray
    epochs: int
    best_epoch: int
    curve: list[dict[str, float]]

    def predict(self, features: np.ndarray) -> np.ndarray:
        """(N,) class indices of (N, D) features."""
        return np.argmax(features @ self.weight.T + self.bias, axis=1)


def train_linear_head(features: np.ndarray, labels: np.ndarray, n_classes: int, split: tuple[np.ndarray, np.ndarray],
                      config: HeadConfig, cancelled: Callable[[], bool] = lambda: False) -> LinearHead:
    """Fit a linear layer (D → ``n_classes``) with cross-entropy on ``features`` (N, D) standardised
    with the training set's mean and deviation (for the optimiser; the returned weights are folded
    back so they apply to raw features). Keeps the epoch of the lowest validation loss (the training
    loss when the validation set is empty) and stops ``patience`` epochs after it.

    Raises:
        InterruptedError: ``cancelled()`` turned true (checked every epoch).
    """
    train_idx, val_idx = split
    x = torch.as_tensor(features, dtype=torch.float32)
    y = torch.as_tensor(labels, dtype=torch.int64)
    mean = x[train_idx].mean(0)
    std = x[train_idx].std(0, unbiased=False).clamp_min(1e-6)
    xs = (x - mean) / std
    generator = torch.Generator().manual_seed(config.seed)
    head = nn.Linear(x.shape[1], n_classes)
    with torch.no_grad():  # seeded initialisation, independent of the global generator
        bound = 1.0 / math.sqrt(x.shape[1])
        head.weight.uniform_(-bound, bound, generator=generator)
        head.bias.uniform_(-bound, bound, generator=generator)
    optimizer = torch.optim.Adam(head.parameters(), lr=config.lr)
    loss_fn = nn.CrossEntropyLoss()
    monitor = val_idx if len(val_idx) else train_idx
    stopper, best_state, curve = EarlyStopping(config.patience), None, []
    train_t = torch.as_tensor(train_idx)
    for epoch in range(1, config.epochs + 1):
        if cancelled():
            raise InterruptedError(f"cancelled in epoch {epoch}")
        order = train_t[torch.randperm(len(train_t), generator=generator)]
        for i in range(0, len(order), config.batch_size):
            batch = order[i:i + config.batch_size]
            optimizer.zero_grad(set_to_none=True)
            loss_fn(head(xs[batch]), y[batch]).backward()
            optimizer.step()
        with torch.no_grad():
            train_loss = float(loss_fn(head(xs[train_t]), y[train_t]))
            watched = float(loss_fn(head(xs[monitor]), y[monitor]))
        curve.append({"epoch": epoch, "train_loss": train_loss, "validation_loss": watched})
        if stopper.update(watched, epoch):
            best_state = (head.weight.detach().clone(), head.bias.detach().clone())
        if stopper.should_stop:
            break
    # A loss that was never finite (NaN features) has no best epoch: keep the last weights then.
    w, b = best_state if best_state is not None else (head.weight.detach(), head.bias.detach())
    weight = w / std  # logits = ((μ − mean)/std) Wᵀ + b = μ (W/std)ᵀ + (b − (W/std)·mean)
    bias = b - weight @ mean
    return LinearHead(weight.numpy().astype(np.float64), bias.numpy().astype(np.float64), len(curve),
                      stopper.best_epoch, curve)


def evaluate_head(head: LinearHead, features: np.ndarray, labels: np.ndarray, indices: np.ndarray,
                  classes: Sequence[str]) -> dict[str, Any]:
    """Accuracy (None for no images), the confusion matrix (rows true, columns predicted) and counts."""
    predicted = head.predict(features[indices]) if len(indices) else np.zeros(0, np.int64)
    matrix = confusion_matrix(labels[indices], predicted, len(classes))
    return {"images": int(len(indices)),
            "accuracy": float(np.trace(matrix) / len(indices)) if len(indices) else None,
            "confusion_matrix": matrix.tolist(), "classes": list(classes),
            "per_class": {c: int(matrix[i].sum()) for i, c in enumerate(classes)}}
