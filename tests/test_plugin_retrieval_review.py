"""The retrieval_review plugin: its API on the real epochs, the data-root image endpoint (thumbnails,
placeholders, Bayer), hostile and broken inputs, form (b) end to end on generated descriptors, its
viewer panel on the stand-in client of test_viewer_offsets_panel.py, and the review of training jobs
(finished, running, cancelled; ids that are not jobs) run through the job runner."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import test_viewer_offsets_panel as stand_in
from fastapi.testclient import TestClient
from test_api_images import decode
from test_images import blocks_rgb

from odoviz_server.app import create_app
from odoviz_server.model.memo import Memo
from odoviz_server.registry import build_registry
from odoviz_server.review import review_service as svc
from odoviz_server.review.metrics import epoch_metrics
from odoviz_server.review.readers import anchor_top_k, find_epochs, load_epoch, load_image_index
from odoviz_server.settings import Settings
from odoviz_server.viewer.session import Session, ViewerContext

API = "/api/plugins/retrieval_review"
FOLDER = "oxford_robotcar/odoviz_robotcar_embeddings"


def make_client(root: Path, state: Path) -> TestClient:
    app = create_app(Settings(data_root=root, state_dir=state), build_registry(use_entry_points=False))
    return TestClient(app, raise_server_exceptions=False)


@pytest.fixture(scope="module")
def real(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> TestClient:
    return make_client(shared_data, tmp_path_factory.mktemp("state"))


# -- form (a) on the real files ------------------------------------------------------------------
def test_discover_and_folder(real: TestClient) -> None:
    found = real.get(f"{API}/discover").json()
    assert {"folder": FOLDER, "epoch_files": 7, "has_data_json": True} in found["folders"]
    info = real.get(f"{API}/folder", params={"folder": FOLDER}).json()
    assert [e["epoch"] for e in info["epochs"]] == [50, 1490, 2560, 3650, 4000, 5440, 6520]
    assert {e["batch_size"] for e in info["epochs"]} == {100} and info["has_data_json"] and info["max_k"] == 25


@pytest.mark.parametrize("keep_twins", [True, False])
def test_metrics_are_epoch_metrics(real: TestClient, shared_data: Path, keep_twins: bool) -> None:
    r = real.get(f"{API}/metrics", params={"folder": FOLDER, "k_max": 25, "keep_twins": keep_twins})
    assert r.status_code == 200
    want = [epoch_metrics(load_epoch(p), 25, keep_twins=keep_twins) for p in find_epochs(shared_data / FOLDER)]
    assert r.json()["epochs"] == want


def test_table_has_b_rows_of_k_items(real: TestClient, shared_data: Path) -> None:
    r = real.get(f"{API}/table", params={"folder": FOLDER, "epoch": 6520, "k": 25})
    table = r.json()
    assert r.status_code == 200 and table["epoch"] == 6520 and table["keep_twins"]
    assert len(table["rows"]) == 100 and all(len(row["items"]) == 25 for row in table["rows"])
    epoch = load_epoch(shared_data / FOLDER / "distances_6520.npz")
    index = load_image_index(shared_data / FOLDER / "data.json")
    for a in (0, 57, 99):
        row = table["rows"][a]
        assert (row["label"], row["image_index"]) == tuple(epoch.labels[a].tolist())
        assert row["path"] == index[row["label"]][row["image_index"]]
        want = anchor_top_k(epoch, index, a, 25)
        assert [(i["label"], i["image_index"], i["path"], i["is_match"]) for i in row["items"]] == \
               [(w.label, w.image, w.path, w.is_match) for w in want]
        assert [i["distance"] for i in row["items"]] == pytest.approx([w.distance for w in want])
    # no such image in the shared data: the data-root reading is kept (docs/review.md)
    assert table["rows"][0]["src"] == table["rows"][0]["path"]
    dropped = real.get(f"{API}/table", params={"folder": FOLDER, "epoch": 6520, "keep_twins": False}).json()
    assert dropped["rows"] != table["rows"]
    assert all((i["label"], i["image_index"]) != (row["label"], row["image_index"])
               for row in dropped["rows"] for i in row["items"])


def test_missing_real_image_is_a_placeholder(real: TestClient) -> None:
    row = real.get(f"{API}/table", params={"folder": FOLDER, "epoch": 50, "k": 1}).json()["rows"][0]
    r = real.get(f"/api/images/{row['src']}", params={"max_size": 160})
    assert r.status_code == 200 and r.headers["x-odoviz-placeholder"] == "1"
    assert r.headers["content-type"] == "image/jpeg" and max(decode(r.content).shape[:2]) == 160
    assert real.get(f"/api/images/{row['src']}", params={"placeholder": False}).status_code == 404


def test_unknown_epoch_and_bad_folders(real: TestClient) -> None:
    r = real.get(f"{API}/table", params={"folder": FOLDER, "epoch": 7})
    assert r.status_code == 404 and "1490" in r.json()["message"]
    assert real.get(f"{API}/folder", params={"folder": "kitti_odometry"}).status_code == 404
    assert real.get(f"{API}/folder", params={"folder": "no/such"}).status_code == 404
    for hostile in ("../etc", "/etc", "%2e%2e/etc", "a\\..\\b"):
        assert real.get(f"{API}/folder", params={"folder": hostile}).status_code == 403, hostile
    assert real.get("/api/images/%2e%2e/%2e%2e/etc/passwd").status_code == 403


# -- images of the data root ---------------------------------------------------------------------
def test_image_paths_resolve_next_to_the_file_first(image_root: Path) -> None:
    root = image_root
    (root / "set" / "pics").mkdir(parents=True)
    shutil.copy(root / "pics" / "blocks.jpg", root / "set" / "pics" / "blocks.jpg")
    assert svc.resolve_image(root, root / "set", "pics/blocks.jpg") == "set/pics/blocks.jpg"
    assert svc.resolve_image(root, root / "other", "pics/blocks.jpg") == "pics/blocks.jpg"
    assert svc.resolve_image(root, root / "set", "pics/none.jpg") == "pics/none.jpg"
    assert svc.resolve_image(root, root / "set", "../../etc/passwd") is None


# -- broken inputs --------------------------------------------------------------------------------
def test_broken_npz_is_a_clear_error_and_the_server_goes_on(shared_data: Path, tmp_path: Path) -> None:
    root = tmp_path / "data"
    (root / "bad").mkdir(parents=True)
    shutil.copy(shared_data / FOLDER / "distances_0050.npz", root / "bad" / "distances_0050.npz")
    shutil.copy(shared_data / FOLDER / "data.json", root / "bad" / "data.json")
    blob = (shared_data / FOLDER / "distances_1490.npz").read_bytes()
    (root / "bad" / "distances_1490.npz").write_bytes(blob[: len(blob) // 2])
    client = make_client(root, tmp_path / "state")
    for what in ("folder", "metrics"):
        r = client.get(f"{API}/{what}", params={"folder": "bad"})
        assert r.status_code == 422 and r.json()["file"] == "bad/distances_1490.npz", r.text
    (root / "bad" / "distances_1490.npz").unlink()
    assert client.get(f"{API}/folder", params={"folder": "bad"}).status_code == 200
    (root / "bad" / "data.json").write_text("{\"1\": [\"a.jpg\"]}")
    r = client.get(f"{API}/table", params={"folder": "bad", "epoch": 50})
    assert r.status_code == 422 and r.json()["file"] == "bad/distances_0050.npz"


# -- form (b) -------------------------------------------------------------------------------------
POSES = 80


def write_form_b(root: Path, tied: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A TUM trajectory along x (2 m per pose, 1 s apart) and descriptors of its poses: database all
    poses, queries 30 of them with noise. Returns (query desc, db desc, query xyz, db xyz)."""
    rng = np.random.default_rng(3)
    (root / "tum").mkdir(parents=True, exist_ok=True)
    xyz = np.c_[np.arange(POSES) * 2.0, np.zeros(POSES), np.zeros(POSES)]
    (root / "tum" / "run.txt").write_text("# timestamp tx ty tz qx qy qz qw\n" + "".join(
        f"{100 + i}.0 {x} 0 0 0 0 0 1\n" for i, x in enumerate(xyz[:, 0])))
    code = rng.normal(size=(POSES, 16)).astype(np.float32)
    db = np.cumsum(code, axis=0) / 4  # nearby poses have nearby descriptors
    q_poses = rng.choice(POSES, 30, replace=False)
    q = db[q_poses] + rng.normal(scale=0.3, size=(30, 16)).astype(np.float32)
    (root / "desc").mkdir(exist_ok=True)
    extra: dict[str, np.ndarray] = {}
    if tied:
        np.savez(root / "desc" / "q.npz", descriptors=q, poses=q_poses,
                 paths=np.array([f"img/{i}.png" for i in q_poses]))
        np.savez(root / "desc" / "db.npz", descriptors=db, poses=np.arange(POSES), **extra)
    else:
        np.savez(root / "desc" / "q.npz", descriptors=q, positions=xyz[q_poses])
        np.save(root / "desc" / "db.npy", db)
    return q, db, xyz[q_poses], xyz


def brute_force(q: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    d = np.sqrt(((q[:, None, :].astype(np.float64) - db[None].astype(np.float64)) ** 2).sum(axis=2))
    order = np.argsort(d, axis=1, kind="stable")[:, :k]
    return order, np.take_along_axis(d, order, axis=1)


def test_form_b_end_to_end(tmp_path: Path) -> None:
    root = tmp_path / "data"
    q, db, q_xyz, db_xyz = write_form_b(root, tied=True)
    pose4, pose5 = int(q_xyz[4, 0] / 2), int(q_xyz[5, 0] / 2)
    (root / "desc" / "img").mkdir()
    cv2.imwrite(str(root / "desc" / "img" / f"{pose4}.png"), blocks_rgb())  # next to the descriptors
    client = make_client(root, tmp_path / "state")
    body = {"query": "desc/q.npz", "database": "desc/db.npz", "k": 10, "threshold_m": 5.0, "trajectory": "tum/run.txt"}
    r = client.post(f"{API}/reviews", json=body)
    assert r.status_code == 200, r.text
    summary = r.json()
    assert summary["num_queries"] == 30 and summary["num_database"] == POSES and summary["has_positions"]
    assert client.post(f"{API}/reviews", json=body).json()["id"] == summary["id"]  # same inputs, same review
    table = client.get(f"{API}/reviews/{summary['id']}", params={"k": 10}).json()
    idx, dist = brute_force(q, db, 10)
    assert [[i["index"] for i in row["items"]] for row in table["rows"]] == idx.tolist()
    assert np.allclose([[i["distance"] for i in row["items"]] for row in table["rows"]], dist, rtol=1e-5)
    within = np.linalg.norm(db_xyz[idx] - q_xyz[:, None], axis=2) <= 5.0
    assert [[i["is_match"] for i in row["items"]] for row in table["rows"]] == within.tolist()
    m = table["metrics"]
    assert m["recall_at_k"] == pytest.approx(np.cumsum(within, axis=1).clip(max=1).mean(axis=0).tolist())
    assert m["threshold_m"] == 5.0 and m["num_queries"] == 30
    row = table["rows"][4]
    assert row["position"] == pytest.approx(q_xyz[4].tolist()) and row["src"] == f"desc/img/{pose4}.png"
    assert table["rows"][5]["src"] == f"img/{pose5}.png"  # found nowhere: the data-root reading
    assert len(table["map"]["database_xy"]) == POSES and len(client.get(f"{API}/reviews").json()) == 1
    paged = client.get(f"{API}/reviews/{summary['id']}", params={"k": 3, "offset": 28, "limit": 10}).json()
    assert [r["anchor"] for r in paged["rows"]] == [28, 29] and paged["rows"][0]["items"] == [
        {**i} for i in table["rows"][28]["items"][:3]]


def test_form_b_untied_and_errors(tmp_path: Path) -> None:
    root = tmp_path / "data"
    q, db, _, _ = write_form_b(root, tied=False)
    client = make_client(root, tmp_path / "state")
    r = client.post(f"{API}/reviews", json={"query": "desc/q.npz", "database": "desc/db.npy", "k": 4,
                                            "metric": "cosine"})
    assert r.status_code == 200 and not r.json()["has_positions"]  # the database has no positions
    table = client.get(f"{API}/reviews/{r.json()['id']}").json()
    assert table["metrics"] is None and table["map"] is None and len(table["rows"][0]["items"]) == 4
    with_traj = {"query": "desc/q.npz", "database": "desc/db.npy", "trajectory": "tum/run.txt"}
    r = client.post(f"{API}/reviews", json=with_traj)
    assert r.status_code == 422 and r.json()["field"] == "poses" and r.json()["file"] == "desc/q.npz"
    (root / "desc" / "bad.npz").write_bytes(b"PK\x03\x04 not really")
    r = client.post(f"{API}/reviews", json={"query": "desc/bad.npz", "database": "desc/db.npy"})
    assert r.status_code == 422 and r.json()["file"] == "desc/bad.npz"
    assert client.post(f"{API}/reviews", json={"query": "../q.npz", "database": "desc/db.npy"}).status_code == 403
    assert client.post(f"{API}/reviews", json={"query": "desc/q.npz", "database": "desc/none.npy"}).status_code == 404
    assert client.post(f"{API}/reviews", json={"query": "desc/q.npz", "database": "desc/db.npy",
                                               "bogus": 1}).status_code == 422
    assert client.get(f"{API}/reviews/0123456789abcdef").status_code == 404
    assert client.get(f"{API}/discover").status_code == 200  # still serving


# -- the viewer panel -----------------------------------------------------------------------------
@pytest.fixture()
def panel_session(tmp_path: Path) -> Iterator[tuple[Session, TestClient]]:
    root = tmp_path / "data"
    write_form_b(root, tied=True)
    client = make_client(root, tmp_path / "state")
    app = client.app
    ctx = ViewerContext(app.state.store, app.state.registry, root, app.state.memo)  # type: ignore[attr-defined]
    with stand_in.stand_in_session(ctx) as session:
        yield session, client


def test_panel_draws_anchor_and_top_k_following_time_on_z(panel_session: tuple[Session, TestClient]) -> None:
    session, client = panel_session
    panel = session.plugin_panels["retrieval_review"]
    assert panel.review.options == ("(none)",) and panel._nodes == []
    layer = session.load("tum/run.txt")
    assert layer is not None
    rid = client.post(f"{API}/reviews", json={"query": "desc/q.npz", "database": "desc/db.npz", "k": 10,
                                              "threshold_m": 5.0, "trajectory": layer.loaded.id}).json()["id"]
    assert panel.chosen() is not None and panel.chosen().id == rid  # the panel heard of the new review
    panel.anchor.value, panel.k.value = 3, 4
    review = panel.chosen()
    lines, matches, anchor = panel._nodes
    np.testing.assert_allclose(anchor.points[0], layer.positions[review.query.poses[3]])
    np.testing.assert_allclose(matches.points, layer.positions[review.database.poses[review.indices[3, :4]]])
    assert lines.points.shape == (4, 2, 3) and "Anchor 3:" in panel.status.content
    z = float(anchor.points[0, 2])
    session.set_view("time", 2.0)  # time on z: the panel's nodes move with the poses
    _, matches, anchor = panel._nodes
    assert float(anchor.points[0, 2]) != z
    np.testing.assert_allclose(anchor.points[0], layer.positions[review.query.poses[3]])
    session.remove(layer.label)
    assert panel._nodes == [] and "Load the review's trajectory" in panel.status.content


def test_panel_without_a_tied_review(panel_session: tuple[Session, TestClient]) -> None:
    session, client = panel_session
    panel = session.plugin_panels["retrieval_review"]
    np.save(Path(session.context.data_root) / "desc" / "plain.npy", np.eye(5, dtype=np.float32))
    client.post(f"{API}/reviews", json={"query": "desc/plain.npy", "database": "desc/plain.npy", "k": 2})
    assert panel._nodes == [] and "not tied to a trajectory" in panel.status.content


def test_folder_memo_follows_file_stamps(shared_data: Path, tmp_path: Path) -> None:
    folder = tmp_path / "f"
    folder.mkdir()
    shutil.copy(shared_data / FOLDER / "distances_0050.npz", folder / "distances_0050.npz")
    memo = Memo()
    first = svc.load_folder(memo, folder)
    assert svc.load_folder(memo, folder) is first and first.index is None
    shutil.copy(shared_data / FOLDER / "distances_1490.npz", folder / "distances_1490.npz")
    assert [e.epoch for e in svc.load_folder(memo, folder).epochs] == [50, 1490]


# -- a training job's review (train_descriptor through the runner) -------------------------------
TINY_TRAIN = {"backbone": "tiny", "tiny_width": 4, "conv_blocks": 1, "block_channels": 8, "embedding_dim": 8,
              "image_width": 32, "image_height": 32, "g_plus": 2, "g_minus": 1, "L": 4, "n_s": 2,
              "test_fraction": 0.2, "val_fraction": 0.25, "eval_classes": 8, "eval_per_class": 2,
              "device": "cpu", "threads": 1}
JOB_DEADLINE_S = 300


def wait_job(client: TestClient, job_id: str, done: Any) -> dict[str, Any]:
    """Poll the job's record until ``done(record)``; fails past the deadline (never a timing threshold)."""
    deadline = time.monotonic() + JOB_DEADLINE_S
    while True:
        record = client.get(f"/api/jobs/{job_id}").json()
        if done(record):
            return record
        assert time.monotonic() < deadline, record
        time.sleep(0.05)


@pytest.fixture(scope="module")
def training(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, Path, dict[str, Any], str]]:
    """An app on a tiny synthetic route with a finished 2-epoch train_descriptor job (``record``) and
    a second one still running (``running_id``; it runs 500 epochs until a test cancels it)."""
    pytest.importorskip("torch")
    from odoviz_server.training.synthetic import write_route

    root = tmp_path_factory.mktemp("route")
    paths = write_route(root)
    settings = Settings(data_root=root, state_dir=tmp_path_factory.mktemp("jobs-state"), tile_url=None)
    with TestClient(create_app(settings, build_registry(use_entry_points=False)),
                    raise_server_exceptions=False) as client:
        ids = [client.post("/api/jobs", json={"kind": "train_descriptor", "params": {**TINY_TRAIN, "epochs": epochs},
                                              "inputs": paths}).json()["id"] for epochs in (2, 500)]
        record = wait_job(client, ids[0], lambda r: r["status"] not in ("queued", "running"))
        assert record["status"] == "succeeded", record
        yield client, settings.state_dir, record, ids[1]
        client.post(f"/api/jobs/{ids[1]}/cancel")
        wait_job(client, ids[1], lambda r: r["status"] not in ("queued", "running"))


def test_a_finished_job_opens_in_the_review(training: tuple[TestClient, Path, dict[str, Any], str]) -> None:
    client, state, record, _ = training
    job = record["id"]
    entries = [e for e in client.get(f"{API}/discover").json()["jobs"] if e["job"] == job]
    assert [(e["set"], e["kind"], e["status"], e["epoch_files"]) for e in entries] == \
        [("val", "train_descriptor", "succeeded", 3), ("test", "train_descriptor", "succeeded", 1)]
    assert job[:8] in entries[0]["label"] and "succeeded" in entries[0]["label"]
    info = client.get(f"{API}/folder", params={"job": job}).json()
    assert [e["epoch"] for e in info["epochs"]] == [0, 4, 8] and info["has_data_json"]  # steps of each evaluation
    assert info["job"] == job and info["set"] == "val" and info["folder"] is None
    assert info["job_record"]["status"] == "succeeded"
    assert state.as_posix() not in str(info)  # answers never name where the server keeps its state
    result = state / record["result_path"]
    metrics = client.get(f"{API}/metrics", params={"job": job, "k_max": 5}).json()["epochs"]
    assert metrics == [epoch_metrics(load_epoch(p), 5) for p in find_epochs(result)]
    # The job's own curve scored the very same files.
    curve = json.loads((result / "curve.json").read_text())["curve"]
    assert [m["recall_at_k"][0] for m in metrics] == pytest.approx([c["val"]["recall@1"] for c in curve])
    table = client.get(f"{API}/table", params={"job": job, "epoch": 8, "k": 3}).json()
    epoch = load_epoch(result / "distances_000008.npz")
    assert len(table["rows"]) == epoch.size and all(len(row["items"]) == 3 for row in table["rows"])
    index = load_image_index(result / "data.json")
    for row in table["rows"][:5]:  # data.json names data-root images: they open through /api/images
        assert row["src"] == row["path"] == index[row["label"]][row["image_index"]]
        assert client.get(f"/api/images/{row['src']}", params={"placeholder": False}).status_code == 200
    test_set = client.get(f"{API}/folder", params={"job": job, "set": "test"}).json()
    assert [e["epoch"] for e in test_set["epochs"]] == [8]


def test_a_running_job_shows_its_evaluations_so_far(training: tuple[TestClient, Path, dict[str, Any], str]) -> None:
    client, state, _, job = training
    work = state / "jobs" / job / "work"
    wait_job(client, job, lambda r: r["status"] == "running" and (work / "distances_000004.npz").is_file())
    (entry,) = [e for e in client.get(f"{API}/discover").json()["jobs"] if e["job"] == job]
    assert entry["status"] == "running" and entry["set"] == "val" and "running" in entry["label"]
    info = client.get(f"{API}/folder", params={"job": job}).json()
    assert info["job_record"]["status"] == "running" and [e["epoch"] for e in info["epochs"]][:2] == [0, 4]
    assert client.get(f"{API}/table", params={"job": job, "epoch": 4, "k": 2}).status_code == 200
    # Cancelled, its work folder goes; the review reads the mirror beside its checkpoint.
    client.post(f"/api/jobs/{job}/cancel")
    wait_job(client, job, lambda r: r["status"] == "cancelled")
    assert not work.exists()
    info = client.get(f"{API}/folder", params={"job": job}).json()
    assert info["job_record"]["status"] == "cancelled" and [e["epoch"] for e in info["epochs"]][:2] == [0, 4]


def test_job_reviews_refuse_what_is_not_a_job(training: tuple[TestClient, Path, dict[str, Any], str]) -> None:
    client, state, record, _ = training
    for bad in ("0" * 32, "../../etc", record["id"][:8], record["id"] + "/..", "%2e%2e"):
        for route in ("folder", "metrics"):
            r = client.get(f"{API}/{route}", params={"job": bad})
            assert r.status_code == 404 and r.json()["error"] == "NotFoundError", (bad, r.text)
    r = client.get(f"{API}/folder", params={"job": record["id"], "set": "../work"})
    assert r.status_code == 404 and "sets: val, test" in r.json()["message"]
    r = client.get(f"{API}/folder", params={"job": record["id"], "folder": "kitti"})
    assert r.status_code == 422 and "exactly one of" in r.json()["message"]
    assert client.get(f"{API}/folder").status_code == 422
    # A job without review files (an embed job that failed at once) is a 404 naming it.
    failed = client.post("/api/jobs", json={"kind": "embed", "params": {"device": "cpu"},
                                            "inputs": {"trajectory": "kitti/poses/00.txt"}}).json()["id"]
    wait_job(client, failed, lambda r: r["status"] == "failed")
    r = client.get(f"{API}/folder", params={"job": failed})
    assert r.status_code == 404 and "no review files" in r.json()["message"]
    assert failed not in {e["job"] for e in client.get(f"{API}/discover").json()["jobs"]}
    # A planted link out of the job's folder is refused by the confined opener, never read.
    outside = state.parent / "outside.npz"
    shutil.copy(state / record["result_path"] / "distances_000000.npz", outside)
    link = state / record["result_path"] / "distances_000099.npz"
    link.symlink_to(outside)
    try:
        r = client.get(f"{API}/folder", params={"job": record["id"]})
        assert r.status_code == 403 and r.json()["error"] == "PathError" and "outside.npz" not in r.text
        found = client.get(f"{API}/discover")  # the discovery leaves that job out and goes on
        assert found.status_code == 200 and record["id"] not in {e["job"] for e in found.json()["jobs"]}
    finally:
        link.unlink()
