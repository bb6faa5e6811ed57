"""The demo's top-k retrieval example, in the original OdoViz format (docs/methods.md §6), so the review
page has something to show on a fresh machine.

Places are spots along the RobotCar route; a place's images are the stereo-centre frames of every
traversal (day, dusk, snow) within a few metres of it, so a place is seen in three conditions.
``data.json`` maps each place label to its image paths; one ``distances_<epoch>.npz`` per "epoch"
holds a batch of slots (place, image index), their pairwise distances and the rankings. The
embeddings are synthetic: each place has a centre and each slot lies around it with a spread that
shrinks with the epoch, so the later epochs retrieve better, as training would.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.demo.robotcar import Run

FOLDER = "retrieval"
EPOCHS = (10, 100, 400)
#: Spread of the slots around their place's centre, per epoch (centres are CENTRE_SCALE·√(2·DIM) apart).
SPREAD = {10: 1.6, 100: 1.0, 400: 0.6}
CENTRE_SCALE = 0.25
N_PLACES = 8
SLOTS_PER_PLACE = 5
PLACE_RADIUS_M = 6.0
#: Most images of one place from one run (evenly spread; the car may wait at a place for seconds).
MAX_PER_RUN = 8
DIM = 16
FIRST_LABEL = 100


def place_images(runs: Sequence[Run], spot_xy: np.ndarray) -> list[str]:
    """Data-root paths of every run's stereo frames within PLACE_RADIUS_M of ``spot_xy`` (2,) m, at
    most MAX_PER_RUN per run."""
    paths = []
    for run in runs:
        near = np.linalg.norm(run.stereo_poses.xy_m - spot_xy, axis=1) <= PLACE_RADIUS_M
        times = run.stereo_us[near]
        keep = np.linspace(0, max(len(times) - 1, 0), min(len(times), MAX_PER_RUN)).astype(np.int64)
        paths += [f"oxford_robotcar/{run.folder}/stereo/centre/{t}.png" for t in times[keep].tolist()]
    return paths


def write_retrieval(root: Path, runs: Sequence[Run], rng: np.random.Generator) -> dict[str, Any]:
    """Write ``root/retrieval/{data.json, distances_<epoch>.npz}``; return a summary of the contents."""
    folder = root / FOLDER
    folder.mkdir(parents=True, exist_ok=True)
    route = runs[0].stereo_poses.xy_m
    spots = route[(np.linspace(0.05, 0.95, N_PLACES) * (len(route) - 1)).astype(np.int64)].astype(np.float64)
    index = {str(FIRST_LABEL + p): place_images(runs, spot) for p, spot in enumerate(spots)}
    labels = np.array([(FIRST_LABEL + p, i) for p, images in enumerate(index.values())
                       for i in sorted(rng.choice(len(images), min(SLOTS_PER_PLACE, len(images)),
                                                  replace=False).tolist())],
                      np.int32)
    data = {**index, "info": {"generator": "odoviz_server.demo", "places": N_PLACES,
                              "slots_per_place": SLOTS_PER_PLACE, "note": "synthetic embeddings"}}
    (folder / "data.json").write_text(json.dumps(data, indent=1) + "\n", encoding="utf-8")
    centres = CENTRE_SCALE * rng.normal(size=(N_PLACES, DIM))
    for epoch in EPOCHS:
        emb = centres[labels[:, 0] - FIRST_LABEL] + SPREAD[epoch] * rng.normal(size=(len(labels), DIM)) / np.sqrt(DIM)
        distances = np.linalg.norm(emb[:, None, :] - emb[None, :, :], axis=2).astype(np.float32)
        order = np.argsort(distances, axis=1, kind="stable")
        np.savez(folder / f"distances_{epoch:04d}.npz", labels=labels, distances=distances, top_k=labels[order])
    return {"places": N_PLACES, "images": sum(len(v) for v in index.values()), "batch": len(labels),
            "epochs": list(EPOCHS)}
