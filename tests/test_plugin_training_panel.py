"""The training plugin's viewer panel (plugins/training/training_panel.py, the **Training** folder) with
a stand-in client on a tiny synthetic route (three KITTI traversals, 32×32 images): it offers the
tab's traversals, turns its widgets into each kind's submission, refuses bad ones in its markdown,
submits a tiny train_descriptor job and then an embed job of its model through the app's job runner,
follows them to the end with their loss, links the review page, and says so where torch is missing;
the HTMap folder's Run HTMap then maps the trajectory with the embed job's descriptors."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import test_viewer_offsets_panel as stand_in
from fastapi.testclient import TestClient
from test_training_cli_api import hide_torch

from odoviz_server.app import create_app
from odoviz_server.errors import ConfError
from odoviz_server.model.memo import Memo
from odoviz_server.model.trajectory_store import TrajectoryStore
from odoviz_server.plugins.training.training_form import parse_extra
from odoviz_server.plugins.training.training_panel import REVIEW_URL, links_markdown, log_markdown
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings
from odoviz_server.training.synthetic import write_route
from odoviz_server.viewer.session import Session, ViewerContext

#: Everything the folder has no widget for, for a training of seconds on two CPUs.
TINY = ('{"tiny_width": 4, "block_channels": 8, "g_plus": 2, "g_minus": 1, "L": 4, "n_s": 2, '
        '"test_fraction": 0.2, "val_fraction": 0.25, "eval_classes": 8, "eval_per_class": 2, "threads": 1}')
DEADLINE_S = 300.0


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path, list[str]]]:
    root = tmp_path_factory.mktemp("route")
    paths = write_route(root)
    settings = Settings(data_root=root, state_dir=tmp_path_factory.mktemp("state"), tile_url=None)
    with TestClient(create_app(settings, build_registry(use_entry_points=False))) as client:
        yield client, root, paths


@pytest.fixture()
def session(app: tuple[TestClient, Path, list[str]]) -> Iterator[Session]:
    client, root, _ = app
    state = client.app.state  # type: ignore[attr-defined]
    context = ViewerContext(state.store, state.registry, root, state.memo, jobs=state.jobs)
    with stand_in.stand_in_session(context) as made:
        yield made


def wait_done(panel: Any) -> None:
    end = time.monotonic() + DEADLINE_S
    while panel.job_id is not None and time.monotonic() < end:
        time.sleep(0.1)
    assert panel.job_id is None, panel.status.content


def test_widgets_make_each_kinds_submission(session: Session, app: tuple[TestClient, Path, list[str]]) -> None:
    _, _, paths = app
    panel: Any = session.plugin_panels["training"]
    form = panel.form
    assert panel.submit() is None and "load a trajectory first" in panel.status.content
    layers = [session.load(p) for p in paths]
    assert all(layer is not None for layer in layers)
    labels = [layer.label for layer in layers]  # type: ignore[union-attr]
    assert tuple(form.reference.options) == tuple(labels)
    form.reference.value = labels[0]
    assert list(form._checks) == labels[1:] and form.chosen_others() == labels[1:]
    form.epochs.value, form.batches.value, form.backbone.value = 1, 2, "tiny"
    form.embedding.value, form.loss.value, form.device.value = 8, "batch_hard", "cpu"
    form.width.value = form.height.value = 32
    params, inputs = form.submission("train_descriptor")
    assert inputs == {"reference": paths[0], "other": paths[1], "other_2": paths[2]}
    assert params == {"device": "cpu", "epochs": 1, "parser": "kitti", "batches_per_epoch": 2, "backbone": "tiny",
                      "embedding_dim": 8, "loss": "batch_hard", "image_width": 32, "image_height": 32}
    form.check(labels[2], False)
    assert form.submission("train_descriptor")[1] == {"reference": paths[0], "other": paths[1]}
    form.reference.value = labels[1]  # the reference leaves the others; the unchecked one stays unchecked
    assert list(form._checks) == [labels[0], labels[2]] and form.chosen_others() == [labels[0]]

    form.variant.value, form.vae_size.value = "dip_ii", "128"
    params, inputs = form.submission("train_vae")
    assert inputs == {"trajectory": paths[1], "trajectory_2": paths[0]}
    assert params["variant"] == "dip_ii" and params["image_size"] == 128 and params["latent_dim"] == 8
    assert "batches_per_epoch" not in params and "backbone" not in params

    with pytest.raises(ConfError, match="Model job"):
        form.submission("embed")
    form.labels.value = "labels.csv"
    with pytest.raises(ConfError, match="train_vae job"):
        form.submission("train_scene_classifier")

    form.check(labels[0], False)
    with pytest.raises(ConfError, match="at least one other traversal"):
        form.submission("train_descriptor")
    panel.kind.value = "train_descriptor"
    assert panel.submit() is None and "at least one other traversal" in panel.status.content

    form.check(labels[0], True)
    form.extra.value = "[1, 2]"
    assert panel.submit() is None and "expected a JSON object" in panel.status.content
    form.extra.value = '{"no_such": 1}'  # the kind's own validation judges what the folder sends
    assert panel.submit() is None and "params.no_such" in panel.status.content
    assert panel.job_id is None and not panel.bar.visible


def test_kinds_show_their_widgets(session: Session) -> None:
    panel: Any = session.plugin_panels["training"]
    form = panel.form
    panel.kind.value = "embed"
    assert form.model_job.visible and not form.epochs.visible and not form.others_folder.visible
    panel.kind.value = "train_vae"
    assert form.variant.visible and form.others_folder.visible and not form.loss.visible
    panel.kind.value = "train_scene_classifier"
    assert form.labels.visible and not form.reference.visible


def test_train_then_embed_from_the_folder(session: Session, app: tuple[TestClient, Path, list[str]]) -> None:
    client, _, paths = app
    panel: Any = session.plugin_panels["training"]
    form = panel.form
    for p in paths[:2]:
        assert session.load(p) is not None
    form.epochs.value, form.batches.value, form.backbone.value, form.embedding.value = 1, 2, "tiny", 8
    form.width.value = form.height.value = 32
    form.device.value, form.extra.value = "cpu", TINY
    job_id = panel.submit()
    assert job_id is not None and panel.bar.visible and panel.cancel_button.visible
    assert REVIEW_URL.format(id=job_id) in panel.links.content  # the review page opens a running job too
    assert panel.submit() is None and "is running" in panel.status.content
    wait_done(panel)
    assert "succeeded" in panel.status.content, panel.status.content
    assert panel.bar.value == pytest.approx(100.0) and not panel.cancel_button.visible
    assert "epoch 1: loss" in panel.log.content
    assert f"/api/jobs/{job_id}/result" in panel.links.content
    info = client.get("/api/plugins/retrieval_review/folder", params={"job": job_id}).json()
    assert [e["epoch"] for e in info["epochs"]] == [0, 2]  # what the linked page shows

    panel.kind.value = "embed"  # the finished job is offered as the model
    assert job_id[:8] in str(form.model_job.value)
    layer = session.layers[0]
    form.reference.value, form.extra.value = layer.label, '{"threads": 1}'
    params, inputs = form.submission("embed")
    assert params["model_job"] == job_id and inputs == {"trajectory": paths[0]}
    assert params["every_m"] == layer.every_m  # the tab's sampling, so HTMap at it finds every image
    embed_id = panel.submit()
    assert embed_id is not None
    wait_done(panel)
    assert "succeeded" in panel.status.content, panel.status.content
    assert f"/api/jobs/{embed_id}/files/descriptors.npz" in panel.links.content
    summary = client.get(f"/api/jobs/{embed_id}").json()["summary"]
    assert summary["count"] == len(layer.sampled) and summary["model_source"] == "descriptor_model"

    # The review's descriptor form (b) reads the embed job's result, on the trajectory it embedded.
    api = "/api/plugins/retrieval_review/reviews"
    assert f"query `job:{embed_id}`" in panel.links.content
    review = client.post(api, json={"query": f"job:{embed_id}", "database": f"job:{embed_id}", "k": 3,
                                    "trajectory": paths[0]})
    assert review.status_code == 200, review.text
    assert review.json()["num_queries"] == summary["count"] and review.json()["has_positions"]
    rows = client.get(f"{api}/{review.json()['id']}", params={"k": 3}).json()["rows"]
    assert rows[0]["src"].startswith("kitti/sequences/00/")  # image paths read against the data root
    wrong = client.post(api, json={"query": f"job:{job_id}", "database": f"job:{embed_id}"})
    assert wrong.status_code == 422 and "embed jobs" in wrong.json()["message"]
    missing = client.post(api, json={"query": "job:" + "0" * 32, "database": f"job:{embed_id}"})
    assert missing.status_code == 404

    # HTMap's Run folder maps the active trajectory with that embed job's descriptors.
    htmap: Any = session.plugin_panels["htmap"]
    run = htmap.run
    session.activate(layer.label)
    run.descriptor.value = "embed job"  # offers the finished embed jobs
    assert embed_id[:8] in str(run.embed_job.value)
    run.verification.value, run.disc_recent.value, run.t_nn.value = False, 5, 0.7
    params, inputs = run.submission()
    assert params["descriptor"] == "precomputed" and params["descriptors_job"] == embed_id
    assert inputs == {"trajectory": paths[0]} and params["every_m"] == summary["every_m"]
    assert run.run() is not None
    end = time.monotonic() + DEADLINE_S
    while htmap.shown is None and time.monotonic() < end and "failed" not in run.status.content:
        time.sleep(0.1)
    assert htmap.shown is not None, run.status.content
    assert len(htmap._cloud.points) == summary["count"]  # every embedded image is mapped
    session.activate(session.layers[1].label)  # another trajectory: that embed job does not fit it
    with pytest.raises(ConfError, match="not the active trajectory"):
        run.submission()


def test_progress_shows_the_current_loss(session: Session) -> None:
    panel: Any = session.plugin_panels["training"]
    running = SimpleNamespace(id="ab" * 16, kind="train_descriptor", status="running", progress=0.4,
                              message="epoch 1/3 batch 2/4 loss 0.6931", error=None, summary=None,
                              log_tail=["120 location classes", "epoch 0: untrained, recall@1 0.10"])
    assert panel.show(running) is False
    assert "running: 40 % — epoch 1/3 batch 2/4 loss 0.6931" in panel.status.content
    assert panel.bar.value == pytest.approx(40.0) and "recall@1 0.10" in panel.log.content
    failed = SimpleNamespace(**{**vars(running), "status": "failed", "error": "boom"})
    assert panel.show(failed) is True and "failed: boom" in panel.status.content
    assert not panel.bar.visible


def test_folder_says_so_without_torch(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_route(tmp_path / "data", traversals=1, length_m=4.0)
    settings = Settings(data_root=tmp_path / "data", state_dir=tmp_path / "state", tile_url=None)
    hide_torch(monkeypatch)
    with TestClient(create_app(settings, build_registry(use_entry_points=False))) as client:
        state = client.app.state  # type: ignore[attr-defined]
        context = ViewerContext(state.store, state.registry, settings.data_root, state.memo, jobs=state.jobs)
        with stand_in.stand_in_session(context) as made:
            panel: Any = made.plugin_panels["training"]
            assert panel.form is None and "odoviz-server[train]" in panel.status.content
            assert not hasattr(panel, "submit_button")
            made.load("kitti/poses/00.txt")  # layers_changed without a form is harmless


def test_folder_says_so_without_a_job_runner(tmp_path: Path) -> None:
    registry = build_registry(use_entry_points=False)
    context = ViewerContext(TrajectoryStore(registry, tmp_path / "cache"), registry, tmp_path, Memo())
    with stand_in.stand_in_session(context) as made:
        panel: Any = made.plugin_panels["training"]
        assert panel.form is None and "runs no jobs" in panel.status.content


def test_markdown_helpers() -> None:
    assert parse_extra("") == {} and parse_extra(' {"a": 1} ') == {"a": 1}
    with pytest.raises(ConfError, match="not JSON"):
        parse_extra("{a")
    assert links_markdown("train_vae", "c" * 32, None) == ""
    assert log_markdown(["a", "b `x`", "c", "d"]) == "```\nb 'x'\nc\nd\n```" and log_markdown([]) == ""
