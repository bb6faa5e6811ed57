"""Evaluation during training: embed a fixed evaluation set, write the review page's files, score.

Each evaluation writes, into the job's folder (or a subfolder for the test set),

* ``distances_<step>.npz`` (step = batches trained so far, six digits): ``labels`` (N, 2) int32
  ``(class, index of the image in data.json[class])``, ``distances`` (N, N) float32 Euclidean distances
  of the descriptors, ``top_k`` (N, N, 2) int32: per anchor, ``labels`` sorted by distance (itself first);
* ``data.json`` (once): ``{"<class>": [image path relative to the data root, ...], "info": {...}}``,

the original OdoViz top-k format the review page reads (docs/retrieval.md), and then scores that very
file with the review's own metrics (``review.metrics.epoch_metrics``: label-based recall@k and
precision@k, ROC AUC and AP over all pairs, NMI of k-means clusters), so the curve and the review
page agree by construction.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.curation.exports import export_path
from odoviz_server.io.atomic import atomic_file, write_atomic
from odoviz_server.review.metrics import epoch_metrics
from odoviz_server.review.readers import load_epoch
from odoviz_server.training.data import EvalSet, ImageLoader
from odoviz_server.training.torch_support import require_torch

#: The columns of the thesis's tables (Table 4.3/4.5) kept in the curve, from the review metrics.
REPORTED = ("roc_auc", "average_precision", "nmi", "recall@1", "recall@3", "precision@3", "recall@1_cross")


def embed_items(model: Any, loader: ImageLoader, items: Any, device: Any, batch_size: int = 64) -> np.ndarray:
    """(N, D) float32 descriptors of ``items`` (eval mode, no augmentation, no gradients)."""
    torch = require_torch()
    was_training = model.training
    model.eval()
    out = []
    with torch.inference_mode():
        for lo in range(0, len(items), batch_size):
            x = torch.from_numpy(loader.batch(items[lo:lo + batch_size])).to(device)
            out.append(model(x).float().cpu().numpy())
    model.train(was_training)
    return np.concatenate(out) if out else np.zeros((0, 0), np.float32)


def slot_labels(eval_set: EvalSet) -> np.ndarray:
    """(N, 2) int32 (class, index within that class's list in data.json) of every evaluation item."""
    index = np.zeros(len(eval_set), np.int32)
    seen: dict[int, int] = {}
    for k, c in enumerate(eval_set.labels.tolist()):
        index[k] = seen.get(c, 0)
        seen[c] = index[k] + 1
    return np.stack([eval_set.labels.astype(np.int32), index], axis=1)


def write_image_index(folder: Path, eval_set: EvalSet, data_root: Path, info: dict[str, Any]) -> None:
    """``folder/data.json``: class label -> image paths (relative to the data root), plus ``info``."""
    data: dict[str, Any] = {}
    for c, item in zip(eval_set.labels.tolist(), eval_set.items, strict=True):
        image = Path(item.image or "")  # the curation's paths are relative to the data root already
        data.setdefault(str(c), []).append(export_path(image if image.is_absolute() else data_root / image, data_root))
    data["info"] = info
    write_atomic(folder / "data.json", (json.dumps(data, indent=1) + "\n").encode())


def descriptor_distances(descriptors: np.ndarray) -> np.ndarray:
    """(N, N) float32 Euclidean distances of (N, D) descriptors, exactly 0 on the diagonal."""
    diff = descriptors[:, None, :].astype(np.float64) - descriptors[None, :, :]
    distances = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff)).astype(np.float32)
    np.fill_diagonal(distances, 0.0)
    return distances


def write_distances(path: Path, labels: np.ndarray, distances: np.ndarray) -> None:
    """One ``distances_<step>.npz`` from the (N, 2) labels and the (N, N) distances (atomic)."""
    # The anchor's own slot first even where another slot ties at distance 0 (identical descriptors).
    order = np.argsort(np.where(np.eye(len(distances), dtype=bool), -1.0, distances), axis=1, kind="stable")
    with atomic_file(path) as f:
        np.savez(f, labels=labels, distances=distances.astype(np.float32), top_k=labels[order])


def cross_traversal_recall_at_1(distances: np.ndarray, labels: np.ndarray, traversals: np.ndarray) -> float | None:
    """Recall@1 where each anchor may only match images of *other* traversals (the harder, condition-
    crossing retrieval: a frame's own traversal neighbours are easy); None when no anchor has any."""
    other = traversals[:, None] != traversals[None, :]
    usable = other.any(axis=1)
    if not usable.any():
        return None
    nearest = np.where(other, distances, np.inf).argmin(axis=1)
    return float((labels[nearest] == labels)[usable].mean())


def score(path: Path, eval_set: EvalSet, distances: np.ndarray, seed: int = 0) -> dict[str, Any]:
    """The reported metrics of the written ``distances_<step>.npz`` (review metrics) plus the
    cross-traversal recall@1."""
    m = epoch_metrics(load_epoch(path), k_max=3, seed=seed)
    recall, precision = m["recall_at_k"], m["precision_at_k"]
    assert isinstance(recall, list) and isinstance(precision, list)
    traversals = np.array([item.traversal for item in eval_set.items])
    return {"images": len(eval_set), "classes": m["num_locations"],
            "roc_auc": m["roc_auc"], "average_precision": m["average_precision"], "nmi": m["nmi"],
            "recall@1": recall[0], "recall@3": recall[2] if len(recall) > 2 else None,
            "precision@3": precision[2] if len(precision) > 2 else None,
            "recall@1_cross": cross_traversal_recall_at_1(distances, eval_set.labels, traversals),
            "file": path.name}


def evaluate(model: Any, loader: ImageLoader, eval_set: EvalSet, device: Any, folder: Path, step: int,
             seed: int = 0) -> dict[str, Any]:
    """Embed ``eval_set``, write ``folder/distances_<step>.npz`` and score it (:func:`score`, with ``step``)."""
    folder.mkdir(parents=True, exist_ok=True)
    distances = descriptor_distances(embed_items(model, loader, eval_set.items, device))
    path = folder / f"distances_{step:06d}.npz"
    write_distances(path, slot_labels(eval_set), distances)
    return {"step": step, **score(path, eval_set, distances, seed)}
