"""A job's result as another job's input (odoviz_server/jobs/job_refs.py): ``embed``'s ``model_job``
names a finished train_descriptor or train_vae job, ``htmap``'s ``descriptors_job`` a finished embed
job. A reference that is not a job id, names no job, a job of another kind or one that has not
succeeded is refused at submission with a typed error; the file is read from that job's result
folder and nowhere else. On the tiny synthetic route (32×32 images, tiny models)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_training_job import TINY, run, small_registry

from odoviz_server.errors import ConfError, NotFoundError, PathError
from odoviz_server.jobs.job_refs import job_result_file
from odoviz_server.jobs.job_store import JobStateError
from odoviz_server.settings import Settings

pytest.importorskip("torch")

from odoviz_server.jobs import JobRunner  # noqa: E402
from odoviz_server.plugins.htmap.job_kind import HTMapKind  # noqa: E402
from odoviz_server.plugins.training.descriptor_jobs import EmbedKind, TrainDescriptorKind  # noqa: E402
from odoviz_server.plugins.training.scene_jobs import TrainVAEKind  # noqa: E402
from odoviz_server.training.synthetic import write_route  # noqa: E402

EMBED = {"every_m": 2.0, "device": "cpu", "threads": 1}
VAE = {"image_size": 64, "width": 4, "latent_dim": 8, "epochs": 1, "batch_size": 16, "device": "cpu", "threads": 1,
       "every_m": 2.0, "workers": 1}
HTMAP = {"descriptor": "precomputed", "verification": False, "every_m": 2.0,
         "htmap": {"disc_recent": 5, "t_nn": 0.7}}


@pytest.fixture(scope="module")
def setup(tmp_path_factory: pytest.TempPathFactory) -> Any:
    root = tmp_path_factory.mktemp("data")
    paths = write_route(root, traversals=2)
    state = tmp_path_factory.mktemp("state")
    runner = JobRunner(Settings(data_root=root, state_dir=state, job_workers=1),
                       [TrainDescriptorKind, EmbedKind, TrainVAEKind, HTMapKind], registry_factory=small_registry)
    runner.start()
    trained = run(runner, "train_descriptor", {**TINY, "epochs": 1, "batches_per_epoch": 2, "threads": 1}, paths)
    embedded = run(runner, "embed", {**EMBED, "model_job": trained.id}, {"trajectory": paths[0]})
    yield runner, root, paths, trained, embedded
    runner.stop()


def test_bad_references_are_refused_at_submission(setup: Any) -> None:
    runner, _, paths, trained, embedded = setup
    traj = {"trajectory": paths[0]}
    with pytest.raises(ConfError, match="params.model_job: 'x' is not a job id"):
        runner.submit("embed", {"model_job": "x"}, traj)
    with pytest.raises(NotFoundError, match="params.model_job: no job") as missing:
        runner.submit("embed", {"model_job": "0" * 32}, traj)
    assert missing.value.http_status == 404
    with pytest.raises(ConfError, match="is a 'embed' job; this parameter takes 'train_descriptor' or 'train_vae'"):
        runner.submit("embed", {"model_job": embedded.id}, traj)
    with pytest.raises(ConfError, match="is a 'train_descriptor' job; this parameter takes 'embed'"):
        runner.submit("htmap", {**HTMAP, "descriptors_job": trained.id}, traj)
    with pytest.raises(ConfError, match="descriptors_job needs descriptor 'precomputed'"):
        runner.submit("htmap", {"descriptors_job": embedded.id}, traj)
    before = len(runner.list(limit=1000))
    # A job that has not succeeded (here: failed, having no model) has no result to read.
    failed = runner.wait(runner.submit("embed", {"device": "cpu"}, traj).id, timeout=120, poll_s=0.05)
    assert failed.status == "failed" and "exactly one of" in (failed.error or "")
    with pytest.raises(JobStateError, match="is failed, not succeeded") as unfinished:
        runner.submit("htmap", {**HTMAP, "descriptors_job": failed.id}, traj)
    assert unfinished.value.http_status == 409
    assert len(runner.list(limit=1000)) == before + 1  # the refused ones were never queued


def test_a_running_job_is_not_yet_a_model(setup: Any) -> None:
    runner, _, paths, _, _ = setup
    job = runner.submit("train_descriptor", {**TINY, "epochs": 500}, paths)
    try:
        with pytest.raises(JobStateError, match=r"is (queued|running), not succeeded"):
            runner.submit("embed", {**EMBED, "model_job": job.id}, {"trajectory": paths[0]})
    finally:
        runner.cancel(job.id)
        runner.wait(job.id, timeout=120, poll_s=0.05)


def test_htmap_maps_with_an_embed_jobs_descriptors(setup: Any) -> None:
    runner, _, paths, _, embedded = setup
    mapped = run(runner, "htmap", {**HTMAP, "descriptors_job": embedded.id}, {"trajectory": paths[0]})
    summary = mapped.summary
    assert summary["descriptors_job"] == embedded.id and summary["descriptor"]["name"] == "precomputed"
    assert summary["n_images"] == embedded.summary["count"]
    with pytest.raises(ConfError, match="exactly one of the input 'descriptors'"):
        kind = HTMapKind()
        from odoviz_server.plugins.htmap.job_kind import precomputed_file

        precomputed_file(kind.parse_params({"descriptor": "precomputed"}), {}, runner.state_dir)


def test_embed_with_a_train_vae_jobs_encoder(setup: Any) -> None:
    from odoviz_server.review.descriptors import load_descriptors

    runner, _, paths, _, _ = setup
    vae = run(runner, "train_vae", VAE, {"trajectory": paths[0]})
    embedded = run(runner, "embed", {**EMBED, "model_job": vae.id}, {"trajectory": paths[1]})
    assert embedded.summary["model_source"] == "vae_encoder" and embedded.summary["dim"] == 8
    assert embedded.summary["model_info"]["image_size"] == 64
    found = load_descriptors(runner.result_dir(embedded.id) / "descriptors.npz")
    assert found.descriptors.shape == (embedded.summary["count"], 8)
    assert np.allclose(np.linalg.norm(found.descriptors, axis=1), 1, atol=1e-5)  # μ scaled to unit length


def test_result_files_stay_in_the_result_folder(setup: Any, tmp_path: Path) -> None:
    runner, _, _, trained, _ = setup
    state = runner.state_dir
    assert job_result_file(state, trained.id, "model.pt") == runner.result_dir(trained.id) / "model.pt"
    with pytest.raises(ConfError, match="not a job id"):
        job_result_file(state, "../jobs", "model.pt")
    with pytest.raises(PathError):
        job_result_file(state, trained.id, "../log.txt")
    outside = tmp_path / "secret.npz"
    outside.write_bytes(b"x")
    link = runner.result_dir(trained.id) / "planted.npz"
    os.symlink(outside, link)
    try:
        with pytest.raises(PathError):
            job_result_file(state, trained.id, "planted.npz")
    finally:
        link.unlink()
    with pytest.raises(NotFoundError, match="has no result file 'descriptors.npz'"):
        job_result_file(state, trained.id, "descriptors.npz")
