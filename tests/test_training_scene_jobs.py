"""The ``train_vae`` and ``train_scene_classifier`` job kinds (plugins/training/scene_jobs.py) through
the JobRunner and a real worker process, on a tiny KITTI data root written here: two traversals of
12 colour images each. A short train_vae job writes weights, curve and reconstruction PNGs; a second
job resumes it and continues the same curve; a classifier job runs on the resumed job's VAE."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from odoviz_server.errors import ConfError
from odoviz_server.jobs import JobRunner
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

pytest.importorskip("torch")

DEADLINE_S = 300.0  # only so that a broken job fails the test instead of hanging it
POSES = 12
#: The smallest VAE that still has the six blocks (channels 2 … 64), one torch thread, two epochs.
TINY = {"width": 2, "latent_dim": 8, "epochs": 2, "batch_size": 6, "sample": False, "camera": "cam_2",
        "validation_fraction": 0.25, "threads": 1, "device": "cpu", "samples": 4}


def _write_sequence(root: Path, seq: str, colour: tuple[int, int, int]) -> None:
    """poses/<seq>.txt (12 poses, 2 m apart along z) and sequences/<seq>/image_2/*.png (blobs of one colour)."""
    (root / "kitti" / "poses").mkdir(parents=True, exist_ok=True)
    rows = [f"1 0 0 0 0 1 0 0 0 0 1 {2.0 * i:.1f}" for i in range(POSES)]
    (root / "kitti" / "poses" / f"{seq}.txt").write_text("\n".join(rows) + "\n")
    folder = root / "kitti" / "sequences" / seq / "image_2"
    folder.mkdir(parents=True)
    rng = np.random.default_rng(int(seq))
    yy, xx = np.mgrid[0:48, 0:80]
    for i in range(POSES):
        cx, cy = rng.uniform(10, 70), rng.uniform(10, 38)
        blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / 120.0)[..., None]
        cv2.imwrite(str(folder / f"{i:06d}.png"), (blob * np.array(colour)).astype(np.uint8))


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("scene-data")
    _write_sequence(root, "00", (40, 60, 250))  # BGR: a red scene
    _write_sequence(root, "01", (250, 80, 30))  # and a blue one
    rows = ["image,class"] + [f"kitti/sequences/{seq}/image_2/{i:06d}.png,{cls}"
                              for seq, cls in (("00", "rural"), ("01", "urban")) for i in range(POSES)]
    (root / "scenes.csv").write_text("\n".join(rows) + "\n")
    return root


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory, data_root: Path) -> Iterator[JobRunner]:
    settings = Settings(data_root=data_root, state_dir=tmp_path_factory.mktemp("scene-state"), job_workers=1)
    kinds = build_registry(use_entry_points=False).job_kinds.values()
    r = JobRunner(settings, kinds, registry_factory=build_registry)
    r.start()
    yield r
    r.stop()


def _succeeded(runner: JobRunner, job_id: str) -> dict:
    record = runner.wait(job_id, timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "succeeded", (record.status, record.error, record.log_tail)
    return record.summary


@pytest.fixture(scope="module")
def first(runner: JobRunner) -> tuple[str, dict]:
    record = runner.submit("train_vae", TINY, {"trajectory": "kitti/poses/00.txt", "trajectory_2": "kitti/poses/01.txt"})
    return record.id, _succeeded(runner, record.id)


def test_kinds_list_their_parameters(runner: JobRunner):
    kinds = {k["name"]: k for k in runner.kinds()}
    vae = kinds["train_vae"]["params_schema"]["properties"]
    assert {"variant", "lambda_od", "lambda_d", "image_size", "epochs", "patience", "lr", "device",
            "resume_from"} <= set(vae)
    assert vae["lr"]["default"] == 0.005 and vae["latent_dim"]["default"] == 128
    classifier = kinds["train_scene_classifier"]
    assert [i["name"] for i in classifier["inputs"]] == ["labels", "vae_weights"]
    assert classifier["params_schema"]["properties"]["classes"]["default"] == ["rural", "suburban", "urban"]


def test_bad_submissions_are_refused(runner: JobRunner):
    with pytest.raises(ConfError, match="params.image_size"):
        runner.submit("train_vae", {"image_size": 96}, {"trajectory": "kitti/poses/00.txt"})
    with pytest.raises(ConfError, match="params.variant"):
        runner.submit("train_vae", {"variant": "beta"}, {"trajectory": "kitti/poses/00.txt"})
    with pytest.raises(ConfError, match="params.classes"):
        runner.submit("train_scene_classifier", {"classes": ["urban", "urban"]}, {"labels": "scenes.csv"})


def test_train_vae_job_writes_weights_curve_and_reconstructions(runner: JobRunner, first: tuple[str, dict]):
    job_id, summary = first
    assert summary["images"] == 2 * POSES and summary["validation_images"] == 6
    assert summary["epochs"] == 2 and summary["device"]["device"] == "cpu"
    assert summary["variant"] == "dip_i" and summary["lambda_d"] == 100.0  # 10·λ_od for DIP-I
    assert [t["trajectory"] for t in summary["traversals"]] == ["kitti/poses/00.txt", "kitti/poses/01.txt"]
    files = runner.result_files(job_id)
    assert {"vae.pt", "curve.json", "images.csv", "reconstructions_train.png",
            "reconstructions_validation.png"} <= set(files)
    png = cv2.imread(str(runner.result_file(job_id, "reconstructions_validation.png")))
    assert png.shape == (2 * 128, 4 * 128, 3)
    assert (runner.job_dir(job_id) / "checkpoint" / "last.pt").is_file()
    assert any(line.startswith("epoch 2/2: train") for line in runner.get(job_id).log_tail)


def test_a_resumed_job_continues_the_curve_and_feeds_the_classifier(runner: JobRunner, first: tuple[str, dict]):
    job_id, _ = first
    again = runner.submit("train_vae", {**TINY, "epochs": 3, "resume_from": job_id},
                          {"trajectory": "kitti/poses/00.txt", "trajectory_2": "kitti/poses/01.txt"})
    summary = _succeeded(runner, again.id)
    before = json.loads(runner.result_file(job_id, "curve.json").read_text())
    after = json.loads(runner.result_file(again.id, "curve.json").read_text())
    assert [r["epoch"] for r in after] == [1, 2, 3] and after[:2] == before
    assert summary["epochs"] == 3 and summary["resumed_from"] == job_id

    job = runner.submit("train_scene_classifier", {"vae_job": again.id, "threads": 1, "device": "cpu",
                                                   "classes": ["rural", "urban"], "validation_fraction": 0.25},
                        {"labels": "scenes.csv"})
    result = _succeeded(runner, job.id)
    matrix = np.array(result["confusion_matrix"])
    assert matrix.shape == (2, 2) and matrix.sum(1).tolist() == [3, 3] and result["validation_images"] == 6
    assert result["accuracy"] == pytest.approx(np.trace(matrix) / 6)
    record = json.loads(runner.result_file(job.id, "classifier.json").read_text())
    assert np.array(record["weight"]).shape == (2, 8) and record["classes"] == ["rural", "urban"]
    predictions = runner.result_file(job.id, "predictions.csv").read_text().splitlines()
    assert predictions[0] == "image,class,predicted,split" and len(predictions) == 1 + 2 * POSES


def test_a_classifier_without_a_vae_fails_saying_so(runner: JobRunner):
    job = runner.submit("train_scene_classifier", {"threads": 1}, {"labels": "scenes.csv"})
    record = runner.wait(job.id, timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "failed" and "vae_job" in (record.error or "")
