"""The training loop end to end on the demo, through the API as a user drives it: load the demo's
traversals and curate location classes → a ``train_descriptor`` job (tiny backbone, two batches) whose
epochs the review page opens → an ``embed`` job of the reference traversal with the trained model →
an ``htmap`` job on those precomputed descriptors → the HTMap plugin's overlay and evaluation.

Jobs write into the state folder and take data-root inputs, so (as a user does) the descriptor file
and the HTMap result are downloaded from the job file API into the data root before the next step
reads them. The demo is sampled sparsely (every 25 m) to keep the whole loop short on two CPUs.
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

pytest.importorskip("torch")

RUNS = ("2014-11-14-12-05-31", "2014-12-09-16-02-47")  # the day run (the reference, with a revisit), dusk
INS = [f"oxford_robotcar/{run}/gps/ins.csv" for run in RUNS]
#: The curation of the thesis (1 m / 15°, g+ = 10, g- = 5), the same in the curation API and the job.
CURATION = {"d_loc_m": 1.0, "theta_loc_deg": 15.0, "g_plus": 10, "g_minus": 5}
TRAIN = {**CURATION, "backbone": "tiny", "tiny_width": 4, "conv_blocks": 1, "block_channels": 8, "embedding_dim": 8,
         "image_width": 40, "image_height": 30, "L": 4, "n_s": 2, "epochs": 1, "batches_per_epoch": 2,
         "eval_classes": 6, "eval_per_class": 2, "device": "cpu", "threads": 1, "lr": 1e-3}
EVERY_M = 25.0
#: HTMap without geometric verification (global likelihoods of the learned descriptors).
HTMAP = {"disc_recent": 5, "t_nn": 0.7, "t_inliers": 20}
#: Ground-truth loops: an earlier image more than GT_GAP images back and within GT_RADIUS_M metres.
GT_GAP, GT_RADIUS_M = 8, 15.0
DEADLINE_S = 300


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@pytest.fixture(scope="module")
def app(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path]]:
    """A server on a data root of the demo's RobotCar runs (hard links: the session's demo stays untouched)."""
    root = tmp_path_factory.mktemp("e2e") / "data"
    for run in RUNS:
        shutil.copytree(demo_root / "oxford_robotcar" / run, root / "oxford_robotcar" / run,
                        copy_function=_link_or_copy)
    settings = Settings(data_root=root, state_dir=tmp_path_factory.mktemp("e2e-state"), tile_url=None)
    with TestClient(create_app(settings, build_registry(use_entry_points=False))) as client:
        yield client, root


def run_job(client: TestClient, kind: str, params: dict[str, Any], inputs: Any) -> dict[str, Any]:
    answer = client.post("/api/jobs", json={"kind": kind, "params": params, "inputs": inputs})
    assert answer.status_code == 202, answer.text
    deadline = time.monotonic() + DEADLINE_S
    while (record := client.get(f"/api/jobs/{answer.json()['id']}").json())["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, record
        time.sleep(0.05)
    assert record["status"] == "succeeded", (record["error"], record["log_tail"][-5:])
    return record


def download(client: TestClient, record: dict[str, Any], name: str, dest: Path) -> Path:
    """A job's result file saved into the data root (what a user does to hand it to the next job)."""
    answer = client.get(f"/api/jobs/{record['id']}/files/{name}")
    assert answer.status_code == 200, answer.text
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_bytes(answer.content)
    return dest


def write_loops_csv(path: Path, names: list[str], positions: np.ndarray) -> int:
    """``loops_*.csv`` over the images in order: image i loops with every j < i − GT_GAP within
    GT_RADIUS_M metres; returns how many images have a loop."""
    lines, looped = ["img,index,loops"], 0
    for i, name in enumerate(names):
        near = np.flatnonzero(np.linalg.norm(positions[:max(0, i - GT_GAP)] - positions[i], axis=1) < GT_RADIUS_M)
        looped += bool(len(near))
        lines.append(f"{name},{i},{';'.join(str(j) for j in near)}")
    path.write_text("\n".join(lines) + "\n")
    return looped


def test_curate_train_review_embed_map(app: tuple[TestClient, Path]) -> None:
    client, root = app
    # 1. Curate: location classes of the reference matched in the other run (the curation API).
    ids = [client.post("/api/trajectories", json={"path": p}).json()["id"] for p in INS]
    curated = client.post("/api/curation/locations", json={"reference": ids[0], "targets": ids[1:], **CURATION})
    assert curated.status_code == 200, curated.text
    classes = curated.json()["n_classes"]
    assert classes > 50 and curated.json()["matched"][0] > 0

    # 2. Train on the same classes; every evaluation is a review set the review page opens by job id.
    trained = run_job(client, "train_descriptor", TRAIN, {"reference": INS[0], "other": INS[1]})
    summary = trained["summary"]
    assert summary["data"]["classes"] == classes and summary["steps"] == 2 and summary["device"]["device"] == "cpu"
    assert summary["final"]["images"] == 12 and 0 <= summary["final"]["recall@1"] <= 1
    review = "/api/plugins/retrieval_review"
    info = client.get(f"{review}/folder", params={"job": trained["id"]}).json()
    assert [e["epoch"] for e in info["epochs"]] == [0, 2]  # the untrained model and after the 2 batches
    table = client.get(f"{review}/table", params={"job": trained["id"], "epoch": 2, "k": 3}).json()
    assert len(table["rows"]) == 12 and all((root / row["src"]).is_file() for row in table["rows"])

    # 3. Embed the reference's sampled images with the trained model.
    embedded = run_job(client, "embed", {"model_job": trained["id"], "every_m": EVERY_M, "device": "cpu",
                                         "threads": 1}, {"trajectory": INS[0]})
    descriptors = download(client, embedded, "descriptors.npz", root / "e2e" / "descriptors.npz")
    with np.load(descriptors) as z:
        paths, positions, d = [str(p) for p in z["paths"]], z["positions"], z["descriptors"]
    n = embedded["summary"]["count"]
    assert d.shape == (n, 8) and n > 100 and np.allclose(np.linalg.norm(d, axis=1), 1, atol=1e-5)
    gt = root / "e2e" / "loops_e2e.csv"
    assert write_loops_csv(gt, [Path(p).name for p in paths], positions) > 0  # the demo's revisit

    # 4. HTMap on the same sampled images with those descriptors (looked up by image path).
    mapped = run_job(client, "htmap", {"descriptor": "precomputed", "verification": False, "every_m": EVERY_M,
                                       "htmap": HTMAP},
                     {"trajectory": INS[0], "descriptors": "e2e/descriptors.npz", "ground_truth": "e2e/loops_e2e.csv"})
    assert mapped["summary"]["n_images"] == n and mapped["summary"]["descriptor"]["name"] == "precomputed"
    files = client.get(f"/api/jobs/{mapped['id']}/result").json()["files"]
    for name in files:
        if name.startswith("htmap_") and name.endswith(".txt"):
            download(client, mapped, name, root / "e2e" / "htmap" / name)

    # 5. The overlay on the loaded reference, sampled as the job sampled it, and its evaluation.
    overlay = client.post("/api/plugins/htmap/overlay", json={
        "folder": "e2e/htmap", "trajectory": ids[0], "ground_truth": "e2e/loops_e2e.csv",
        "sampling": {"every_m": mapped["summary"]["every_m"], "every_deg": mapped["summary"]["every_deg"]}})
    assert overlay.status_code == 200, overlay.text
    answer = overlay.json()
    assert answer["n_poses"] == n and len(answer["locations"]) == n
    assert answer["stats"]["n_images"] == n and answer["stats"]["n_locations"] >= 1
    evaluation = answer["evaluation"]
    assert evaluation["ground_truth"] == "e2e/loops_e2e.csv"
    assert evaluation["tp"] + evaluation["fn"] > 0  # the revisit's loops are in the ground truth
    assert evaluation["recall"] is None or 0 <= evaluation["recall"] <= 1
    # The job evaluated the same run against the same ground truth when it mapped: the same counts.
    (run,) = mapped["summary"]["runs"]
    assert {k: evaluation[k] for k in ("tp", "fp", "tn", "fn", "precision", "recall")} == \
        {k: run["evaluation"][k] for k in ("tp", "fp", "tn", "fn", "precision", "recall")}
