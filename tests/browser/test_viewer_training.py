"""The Training folder in a real browser, on the demo (rendered images of one route in several
conditions): two runs are loaded, the folder is opened, a tiny train_descriptor job (tiny backbone,
one epoch of two batches, 40×30 images) is submitted with the second run as the other traversal; its
status follows the job with the loss, and the finished job links its review page."""

from __future__ import annotations

import re
from collections.abc import Iterator
from typing import Any

import pytest
from viewer_ui import INS, choose, field, load, open_folder, set_number

pytestmark = pytest.mark.browser
pytest.importorskip("torch")

DUSK = "oxford_robotcar/2014-12-09-16-02-47/gps/ins.csv"
#: What the folder has no widget for: small evaluation sets, Eq. 4.3 batches of 4 classes × 2 images.
EXTRA = ('{"tiny_width": 4, "block_channels": 8, "L": 4, "n_s": 2, "eval_classes": 6, "eval_per_class": 2, '
         '"threads": 1}')
JOB_MS = 600_000
#: How long any step may wait: the folder runs a training job beside the server on a shared machine.
STEP_MS = 120_000


@pytest.fixture()
def page(browser: Any, viewer_url: str) -> Iterator[Any]:
    """The viewer in a new browser context (as ``open_viewer``), with waits sized for a machine busy
    training: the job's worker process competes with the server and the browser for the CPUs."""
    context = browser.new_context(viewport={"width": 1200, "height": 800})
    opened = context.new_page()
    opened.set_default_timeout(STEP_MS)
    opened.goto(viewer_url)
    opened.get_by_text("Loaded: none").wait_for()
    yield opened
    context.close()


def test_train_a_descriptor_from_the_training_folder(page: Any) -> None:
    load(page, INS)
    load(page, DUSK)
    open_folder(page, "Training")
    choose(page, "Reference", f"1: {INS}")
    checkbox = page.get_by_label(f"2: {DUSK}", exact=True)
    assert checkbox.is_checked()  # the other loaded run is an other traversal by default
    choose(page, "Backbone", "tiny")
    choose(page, "Device", "cpu")
    for label, value in (("Epochs", 1), ("Batches per epoch", 2), ("Embedding size", 8), ("Image width", 40),
                         ("Image height", 30)):
        set_number(page, label, value)
    extra = field(page, "Extra params")
    extra.fill(EXTRA)
    extra.press("Enter")
    page.get_by_role("button", name="Submit training job", exact=True).click()
    page.get_by_text(re.compile(r"^Job \w{8} \(train_descriptor\) (queued|running)")).wait_for()
    link = page.get_by_role("link", name=re.compile(r"^Review page of job \w{8}$"))
    job = re.search(r"job=([0-9a-f]{32})", link.get_attribute("href") or "")
    assert job is not None
    page.get_by_text(re.compile(r"^Job \w{8} \(train_descriptor\) succeeded")).wait_for(timeout=JOB_MS)
    page.get_by_text(re.compile(r"epoch 1: loss \d")).wait_for()  # the log lines under the status
    assert page.get_by_role("link", name="Result files").get_attribute("href") == f"/api/jobs/{job.group(1)}/result"
    # What the linked page shows: the job's evaluations, the untrained model and after the two batches.
    base = page.url.split("/viewer/")[0]
    info = page.request.get(f"{base}/api/plugins/retrieval_review/folder?job={job.group(1)}").json()
    assert [e["epoch"] for e in info["epochs"]] == [0, 2]
    assert (link.get_attribute("href") or "").startswith("/plugins/retrieval_review/review.html?job=")
