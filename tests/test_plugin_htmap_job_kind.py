"""The htmap job kind (plugins/htmap/job_kind.py) end to end on the demo's rendered images: submitted
through /api/jobs, run in a worker process, its HTMap files in the result folder; shown by the
plugin's HTMap folder (htmap_panel.py) on the trajectory it was computed for; started from its Run HTMap
sub-folder (run_folder.py) with its progress bar. The demo run 2014-11-14-12-05-31 revisits its start (sampled
images 126–154 see again what 20–50 saw), so loops are expected there."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import test_viewer_offsets_panel as stand_in
from fastapi.testclient import TestClient
from test_api_jobs import wait_final

from odoviz_server.app import create_app
from odoviz_server.errors import ConfError
from odoviz_server.jobs.kinds import JobCancelled, JobEnv
from odoviz_server.plugins.htmap.job_kind import HTMapKind, mapping_params
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings
from odoviz_server.viewer.session import Session, ViewerContext

INS = "oxford_robotcar/2014-11-14-12-05-31/gps/ins.csv"
#: The demo run is short: 288 sampled images, consecutive PHOG distances ~0.6 (docs/htmap_pipeline.md).
DEMO_HTMAP = {"disc_recent": 20, "t_nn": 0.7, "t_inliers": 20}
DEADLINE_S = 120.0


@pytest.fixture(scope="module")
def client(demo_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    settings = Settings(data_root=demo_root, state_dir=tmp_path_factory.mktemp("htmap-state"), tile_url=None)
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture(scope="module")
def finished(client: TestClient) -> dict[str, Any]:
    answer = client.post("/api/jobs", json={"kind": "htmap", "inputs": {"trajectory": INS},
                                            "params": {"htmap": DEMO_HTMAP}})
    assert answer.status_code == 202, answer.text
    record = wait_final(client, answer.json()["id"])
    assert record["status"] == "succeeded", record
    return record


def test_the_kind_is_a_plugin(client: TestClient) -> None:
    kinds = {k["name"]: k for k in client.get("/api/jobs/kinds").json()}
    assert [i["name"] for i in kinds["htmap"]["inputs"]] == ["trajectory", "descriptors", "ground_truth"]
    plugins = {p["name"]: p for p in client.get("/api/plugins").json()}
    assert "job kind:htmap" in plugins["htmap"]["provides"]


def test_htmap_job_writes_the_reference_files_with_loops_on_the_revisit(client: TestClient,
                                                                       finished: dict[str, Any]) -> None:
    summary = finished["summary"]
    assert summary["trajectory"] == INS and summary["parser"] == "robotcar_ins"
    sampled = client.get(f"/api/jobs/{finished['id']}/files/sampled_poses.json").json()
    assert summary["n_images"] == sampled["count"] == 288 and summary["sampled_poses"] == "sampled_poses.json"
    listed = client.get(f"/api/jobs/{finished['id']}/result").json()["files"]
    assert {"htmap_img2loc_20.txt", "htmap_loops_20.txt", "htmap_trace_20.jsonl", "summary.json"} <= set(listed)
    img2loc = client.get(f"/api/jobs/{finished['id']}/files/htmap_img2loc_20.txt").text.splitlines()
    assert len(img2loc) == 288 and img2loc[0] == "0\t0"
    loops = client.get(f"/api/jobs/{finished['id']}/files/htmap_loops_processed_20.txt").text.split("\n")[:-1]
    pairs = [(i, int(j)) for i, line in enumerate(loops) for j in line.split("\t") if line]
    assert pairs and all(120 <= i <= 160 and 10 <= j <= 60 for i, j in pairs), pairs


def test_bad_submissions_are_refused(client: TestClient) -> None:
    bad = client.post("/api/jobs", json={"kind": "htmap", "inputs": {"trajectory": INS},
                                         "params": {"htmap": {"disc_recent": 0}}})
    assert bad.status_code == 422 and "params.htmap" in bad.json()["message"]
    hostile = client.post("/api/jobs", json={"kind": "htmap", "inputs": {"trajectory": "../etc/passwd"}})
    assert hostile.status_code == 403
    assert client.get("/api/parsers").status_code == 200  # still serving


def test_verification_off_scores_images_by_their_global_descriptors() -> None:
    kind = HTMapKind()
    assert mapping_params(kind.parse_params({"verification": False})).image_likelihood == "global"
    assert mapping_params(kind.parse_params({})).image_likelihood == "tfidf"
    with pytest.raises(ConfError, match="params.htmap"):
        kind.parse_params({"htmap": {"no_such": 1}})


def test_cancel_inside_the_pipeline_is_a_cancelled_job(demo_root: Path, tmp_path: Path) -> None:
    env = JobEnv(Settings(data_root=demo_root, state_dir=tmp_path), build_registry)
    reporter = SimpleNamespace(env=env, progress=lambda *_: None, log=lambda *_: None, cancelled=lambda: True)
    kind = HTMapKind()
    with pytest.raises(JobCancelled):
        kind.run(kind.parse_params({"htmap": DEMO_HTMAP}), {"trajectory": demo_root / INS}, tmp_path / "work",
                 reporter)  # type: ignore[arg-type]
    assert not (tmp_path / "work" / "summary.json").exists()


@pytest.fixture()
def session(client: TestClient, demo_root: Path) -> Iterator[Session]:
    state = client.app.state  # type: ignore[attr-defined]
    context = ViewerContext(state.store, state.registry, demo_root, state.memo, jobs=state.jobs)
    with stand_in.stand_in_session(context) as made:
        yield made


def test_a_finished_job_opens_on_its_trajectory(session: Session, finished: dict[str, Any]) -> None:
    panel = session.plugin_panels["htmap"]
    panel.refresh_jobs()
    (label,) = [o for o in panel.source.options if finished["id"][:8] in o]
    panel.source.value = label
    assert panel.result.options == ("20",), panel.status.content
    assert session.layers == []
    answer = panel.show()  # loads the job's trajectory, sampled as the job sampled it
    assert answer is not None, panel.status.content
    (layer,) = session.layers
    assert layer.loaded.summary["path"] == INS
    assert len(layer.sampled) == finished["summary"]["n_images"]
    assert layer.every_m == finished["summary"]["every_m"]
    assert len(panel._cloud.points) == 288 and panel._lines is not None
    assert "Locations" in panel.status.content


def test_run_from_the_viewer_shows_progress_then_the_result(session: Session) -> None:
    panel = session.plugin_panels["htmap"]
    run = panel.run
    assert run is not None
    assert run.run() is None and "load a trajectory" in run.status.content
    layer = session.load(INS)
    assert layer is not None
    run.t_inliers.value, run.disc_recent.value, run.t_nn.value = 20, 20, 0.7
    params, inputs = run.submission()
    assert inputs == {"trajectory": INS} and params["every_m"] == layer.every_m
    assert params["htmap"] == DEMO_HTMAP and run.warning == ""
    run.disc_recent.value = 300
    run.submission()
    assert "no image can close a loop" in run.warning  # 288 sampled images
    run.disc_recent.value = 20
    job_id = run.run()
    assert job_id is not None and run.bar.visible
    end = time.monotonic() + DEADLINE_S
    while panel.shown is None and time.monotonic() < end:
        time.sleep(0.1)
    assert panel.shown is not None, run.status.content
    assert "succeeded" in run.status.content and run.bar.value == pytest.approx(100.0)
    assert job_id[:8] in str(panel.source.value)
