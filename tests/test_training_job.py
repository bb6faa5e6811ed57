"""train_descriptor and embed through the job runner on a tiny synthetic route (32×32 images, the tiny
backbone): review files the review page reads, a checkpoint beside the work folder, resume
continuing the same curve, and an embed job writing descriptors the review and HTMap read."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from odoviz_server.settings import Settings

pytest.importorskip("torch")

from odoviz_server.jobs import JobRunner  # noqa: E402
from odoviz_server.plugins.training.descriptor_jobs import EmbedKind, TrainDescriptorKind  # noqa: E402
from odoviz_server.training.synthetic import write_route  # noqa: E402

TINY = {"backbone": "tiny", "tiny_width": 4, "conv_blocks": 1, "block_channels": 16, "embedding_dim": 16,
        "image_width": 32, "image_height": 32, "g_plus": 2, "g_minus": 1, "L": 4, "n_s": 2,
        "test_fraction": 0.2, "val_fraction": 0.25, "eval_classes": 8, "eval_per_class": 2,
        "device": "cpu", "lr": 3e-3}
DEADLINE_S = 300


def small_registry(plugin_dirs: Sequence[Path]) -> Any:
    """The KITTI parser and the training plugin only (what these jobs use)."""
    import odoviz_server.parsers.kitti as kitti
    import odoviz_server.plugins.training as training
    from odoviz_server.registry import Registry

    registry = Registry()
    registry.load_module(kitti, "kitti", "builtin")
    registry.load_module(training, "training", "builtin")
    return registry


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    paths = write_route(root)
    state = tmp_path_factory.mktemp("state")
    runner = JobRunner(Settings(data_root=root, state_dir=state, job_workers=1), [TrainDescriptorKind, EmbedKind],
                       registry_factory=small_registry)
    runner.start()
    yield runner, root, paths
    runner.stop()


def run(runner: JobRunner, kind: str, params: dict[str, Any], inputs: Any) -> Any:
    record = runner.wait(runner.submit(kind, params, inputs).id, timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "succeeded", (record.status, record.error, record.log_tail[-5:])
    return record


@pytest.fixture(scope="module")
def trained(setup):
    runner, _, paths = setup
    return run(runner, "train_descriptor", {**TINY, "epochs": 2}, paths)


def test_training_writes_the_review_files_curve_and_model(setup, trained):
    from odoviz_server.review.readers import check_epoch_images, find_epochs, load_epoch, load_image_index

    runner, root, _ = setup
    result = runner.result_dir(trained.id)
    summary = trained.summary
    assert summary["epochs"] == 2 and summary["steps"] == 8  # 16 training classes / L = 4: 4 batches per epoch
    assert summary["device"]["device"] == "cpu"
    assert summary["data"]["classes"] == 30 and summary["data"]["splits"]["test"]["count"] == 6
    epochs = [load_epoch(p) for p in find_epochs(result)]
    assert [e.epoch for e in epochs] == [0, 4, 8]  # the untrained model, then after each epoch (steps)
    index = load_image_index(result / "data.json")
    for epoch in epochs:
        check_epoch_images(epoch, index)
    assert all((root / p).is_file() for paths in index.values() for p in paths)
    assert [e.epoch for e in (load_epoch(p) for p in find_epochs(result / "test"))] == [8]
    curve = __import__("json").loads((result / "curve.json").read_text())["curve"]
    assert [c["epoch"] for c in curve] == [0, 1, 2] and curve[0]["loss"] is None
    for key in ("roc_auc", "average_precision", "nmi", "recall@1", "recall@3", "precision@3"):
        assert 0 <= curve[-1]["val"][key] <= 1
    assert (result / "model.pt").is_file()
    assert (runner.job_dir(trained.id) / "checkpoint" / "last.pt").is_file()


def test_resume_continues_the_same_curve(setup, trained):
    runner, _, paths = setup
    first = run(runner, "train_descriptor", {**TINY, "epochs": 1}, paths)
    resumed = run(runner, "train_descriptor", {**TINY, "epochs": 2, "resume_from": first.id}, paths)
    straight = __import__("json").loads((runner.result_dir(trained.id) / "curve.json").read_text())["curve"]
    continued = __import__("json").loads((runner.result_dir(resumed.id) / "curve.json").read_text())["curve"]
    assert [c["step"] for c in continued] == [c["step"] for c in straight]
    assert [c["loss"] for c in continued[1:]] == pytest.approx([c["loss"] for c in straight[1:]], rel=1e-5)
    assert continued[-1]["val"]["roc_auc"] == pytest.approx(straight[-1]["val"]["roc_auc"], abs=1e-9)
    # The resumed job's folder shows the whole curve to the review page.
    assert sorted(p.name for p in runner.result_dir(resumed.id).glob("distances_*.npz")) == \
        ["distances_000000.npz", "distances_000004.npz", "distances_000008.npz"]
    assert resumed.summary["resumed_from"] == first.id


def test_resume_with_another_model_is_refused(setup, trained):
    runner, _, paths = setup
    record = runner.wait(runner.submit("train_descriptor", {**TINY, "embedding_dim": 8, "epochs": 3,
                                                            "resume_from": trained.id}, paths).id,
                         timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "failed" and "model parameters differ" in (record.error or "")


def test_embed_writes_descriptors_that_the_review_and_htmap_read(setup, trained):
    from odoviz_server.htmap.global_descriptors import PrecomputedDescriptor
    from odoviz_server.review.descriptors import load_descriptors

    runner, root, paths = setup
    record = run(runner, "embed", {"model_job": trained.id, "every_m": 2.0, "device": "cpu"},
                 {"trajectory": paths[1]})
    out = runner.result_dir(record.id) / "descriptors.npz"
    found = load_descriptors(out)
    n = record.summary["count"]
    assert found.descriptors.shape == (n, 16) and n >= 25  # 60 m sampled every 2 m
    assert np.allclose(np.linalg.norm(found.descriptors, axis=1), 1, atol=1e-5)
    assert found.paths is not None and found.positions is not None and found.positions.shape == (n, 3)
    assert all((root / p).is_file() for p in found.paths)
    htmap = PrecomputedDescriptor(out)
    first = Path(found.paths[0])
    assert np.allclose(htmap.describe(None, name=str(root / first)), found.descriptors[0])
    assert record.summary["model_s_per_image"] > 0 and record.summary["decode_resize_s_per_image"] > 0
    # HTMap maps the same sampled images with these descriptors (precomputed, looked up by path).
    from odoviz_server.htmap.htmap_params import LAUNCH_DEFAULTS, HTMapParams
    from odoviz_server.htmap.pipeline import run_htmap

    params = HTMapParams.from_dict({"verification": False, "image_likelihood": "global"}, LAUNCH_DEFAULTS)
    mapped = run_htmap([str(root / p) for p in found.paths], descriptor={"name": "precomputed", "path": str(out)},
                       params=params, workdir=runner.state_dir / "htmap-check")
    assert mapped["n_images"] == n and mapped["descriptor"]["name"] == "precomputed"


def test_embed_needs_a_model(setup):
    from odoviz_server.errors import ConfError

    runner, _, paths = setup
    record = runner.wait(runner.submit("embed", {"device": "cpu"}, {"trajectory": paths[0]}).id,
                         timeout=DEADLINE_S, poll_s=0.05)
    assert record.status == "failed" and "exactly one of" in (record.error or "")
    with pytest.raises(ConfError, match="params.batch_size"):
        runner.submit("embed", {"batch_size": 0}, {"trajectory": paths[0]})


def test_a_cancelled_job_resumes_from_its_last_checkpoint(setup):
    import time

    from odoviz_server.training.checkpoints import load_checkpoint

    runner, _, paths = setup
    job = runner.submit("train_descriptor", {**TINY, "epochs": 500}, paths)
    checkpoint = runner.job_dir(job.id) / "checkpoint" / "last.pt"
    deadline = time.monotonic() + DEADLINE_S
    while not (checkpoint.is_file() and load_checkpoint(checkpoint).epoch >= 1):
        assert time.monotonic() < deadline and runner.get(job.id).status in ("queued", "running")
        time.sleep(0.05)
    runner.cancel(job.id)
    assert runner.wait(job.id, timeout=DEADLINE_S, poll_s=0.05).status == "cancelled"
    assert not (runner.job_dir(job.id) / "work").exists()  # the runner removed it; the checkpoint stays
    done = load_checkpoint(checkpoint).epoch
    resumed = run(runner, "train_descriptor", {**TINY, "epochs": done + 1, "resume_from": job.id}, paths)
    assert resumed.summary["epochs"] == done + 1
    curve = __import__("json").loads((runner.result_dir(resumed.id) / "curve.json").read_text())["curve"]
    assert [c["epoch"] for c in curve] == list(range(done + 2))  # epoch 0 (untrained) to done + 1
    steps = sorted(int(p.stem.split("_")[1]) for p in runner.result_dir(resumed.id).glob("distances_*.npz"))
    assert steps == [c["step"] for c in curve] and steps[-1] == resumed.summary["steps"]
