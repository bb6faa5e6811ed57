"""The retrieval review page on the real epochs (a real `odoviz serve` of ../shared/data): rows,
colours, selecting an anchor and a match, the k and epoch sliders, keyboard, failures filter. The
real data.json names images that are not there, so the images are placeholders and must change."""

from __future__ import annotations

from typing import Any

import pytest

pytestmark = pytest.mark.browser

PAGE = "/plugins/retrieval_review/review.html?folder=oxford_robotcar/odoviz_robotcar_embeddings"
YELLOW, BLUE = "rgb(255, 204, 0)", "rgb(51, 153, 255)"


def open_review(open_real_page: Any) -> Any:
    page = open_real_page(PAGE)
    page.locator("#anchors tbody tr").nth(99).wait_for()
    page.wait_for_function("document.getElementById('anchor-img').dataset.placeholder === '1'")
    return page


def slide(page: Any, selector: str, value: int) -> None:
    page.eval_on_selector(selector, "(el, v) => { el.value = String(v); el.dispatchEvent(new Event('input')); }",
                          value)


def colour(page: Any, selector: str) -> str:
    return str(page.eval_on_selector(selector, "el => getComputedStyle(el).color"))


def test_select_rows_and_matches(open_real_page: Any) -> None:
    page = open_review(open_real_page)
    assert page.locator("#epoch-label").text_content() == "50"
    assert page.locator("#anchors thead th").count() == 6  # anchor + k = 5
    assert colour(page, "#anchors td.gt:not(.sel)") == YELLOW
    first = page.locator("#anchor-img").get_attribute("data-src")
    page.locator("#anchors tbody tr[data-anchor='7'] td").first.click()
    page.wait_for_function(f"document.getElementById('anchor-img').dataset.src !== {first!r}")
    page.wait_for_function("document.getElementById('anchor-img').dataset.placeholder === '1'")
    assert page.locator("#anchors tr.current").get_attribute("data-anchor") == "7"
    assert page.locator("#anchor-caption").text_content().startswith("anchor slot 7")
    page.locator("#anchors tr.current td").nth(3).click()  # the third match of anchor 7
    assert colour(page, "#anchors tr.current td.sel") == BLUE
    assert page.locator("#match-caption").text_content().startswith("match 3")
    page.locator("#strip figure").nth(1).click()  # thumbnails select too
    assert page.locator("#match-caption").text_content().startswith("match 2")
    page.keyboard.press("ArrowDown")
    assert page.locator("#anchors tr.current").get_attribute("data-anchor") == "8"
    page.keyboard.press("ArrowRight")
    assert page.locator("#match-caption").text_content().startswith("match 3")
    border = page.eval_on_selector("#anchor-img", "el => getComputedStyle(el).borderTopColor")
    assert border == YELLOW
    assert page.eval_on_selector("#match-img", "el => getComputedStyle(el).borderTopColor") == BLUE


def test_k_and_epoch_sliders(open_real_page: Any) -> None:
    page = open_review(open_real_page)
    numbers = page.locator("#metric-numbers").text_content()
    slide(page, "#k", 10)
    page.locator("#anchors thead th").nth(10).wait_for()
    assert page.locator("#k-label").text_content() == "10" and page.locator("#strip figure").count() == 10
    assert "recall@10" in page.locator("#metric-numbers").text_content()
    src = page.locator("#anchor-img").get_attribute("data-src")
    slide(page, "#epoch", 6)
    page.wait_for_function("document.getElementById('epoch-label').textContent === '6520'")
    page.wait_for_function(f"document.getElementById('anchor-img').dataset.src !== {src!r}")
    assert "epoch 6520" in page.locator("#metric-numbers").text_content()
    assert page.locator("#metric-numbers").text_content() != numbers
    page.keyboard.press("[")
    page.wait_for_function("document.getElementById('epoch-label').textContent === '5440'")
    page.keyboard.press("PageDown")
    page.wait_for_function("document.getElementById('epoch-label').textContent === '6520'")


def test_failures_filter_and_twins(open_real_page: Any) -> None:
    page = open_review(open_real_page)
    slide(page, "#k", 1)
    page.locator("#failures").check()
    page.wait_for_function("document.querySelectorAll('#anchors tbody tr').length < 100")
    rows = page.locator("#anchors tbody tr").count()
    assert rows == 20  # epoch 50: recall@1 = 0.80 with twins kept
    assert page.locator("#anchors tbody td.gt").count() == 0  # every shown anchor misses at k = 1
    assert "20 of 100 anchors · twins kept" in page.locator("#shown").text_content()
    page.locator("#twins").uncheck()
    page.wait_for_function("document.getElementById('shown').textContent.includes('twins dropped')")
    assert page.locator("#anchors tbody tr").count() >= rows


def test_demo_example_shows_real_pictures(browser: Any, viewer_url: str) -> None:
    """On the embedded demo the page finds its retrieval example by itself and shows the rendered
    stereo frames (demosaiced on the server), not placeholders."""
    context = browser.new_context(viewport={"width": 1200, "height": 800})
    try:
        page = context.new_page()
        page.set_default_timeout(20_000)
        page.goto(viewer_url.removesuffix("/viewer/") + "/plugins/retrieval_review/review.html")
        page.locator("#anchors tbody tr").nth(39).wait_for()  # 8 places x 5 slots
        page.wait_for_function("document.getElementById('anchor-img').dataset.placeholder === '0'")
        assert page.locator("#epoch-label").text_content() == "10"
        width = page.eval_on_selector("#anchor-img", "el => el.naturalWidth")
        assert width > 0
    finally:
        context.close()


TINY_TRAIN = {"backbone": "tiny", "tiny_width": 4, "conv_blocks": 1, "block_channels": 8, "embedding_dim": 8,
              "image_width": 32, "image_height": 32, "g_plus": 2, "g_minus": 1, "L": 4, "n_s": 2,
              "test_fraction": 0.2, "val_fraction": 0.25, "eval_classes": 8, "eval_per_class": 2,
              "device": "cpu", "threads": 1}


def test_training_jobs_are_in_the_folder_list_and_open(browser: Any, tiles: Any, tmp_path: Any) -> None:
    """A finished train_descriptor job is offered in the folder list (labelled by kind and state) and
    opens with its epochs; a running one gains its new evaluations while the page is open."""
    pytest.importorskip("torch")
    import time

    import httpx
    from conftest import serve

    from odoviz_server.training.synthetic import write_route

    paths = write_route(tmp_path / "data")
    with serve(tmp_path / "data", tmp_path / "state", tiles) as url:
        base = url.removesuffix("/viewer/")
        ids = [httpx.post(f"{base}/api/jobs", json={"kind": "train_descriptor", "inputs": paths,
                                                    "params": {**TINY_TRAIN, "epochs": epochs}}).json()["id"]
               for epochs in (2, 500)]
        finished, running = ids
        deadline = time.monotonic() + 300
        while httpx.get(f"{base}/api/jobs/{finished}").json()["status"] in ("queued", "running"):
            assert time.monotonic() < deadline
            time.sleep(0.2)
        context = browser.new_context(viewport={"width": 1200, "height": 800})
        try:
            page = context.new_page()
            page.set_default_timeout(30_000)
            page.goto(f"{base}/plugins/retrieval_review/review.html")  # no data-root folder: the newest job
            page.wait_for_function(f"[...document.querySelectorAll('#folders option')].some(o => o.value === "
                                   f"'job:{finished}' && o.label.includes('train_descriptor'))")
            option = page.locator(f"#folders option[value='job:{finished}/test']")
            assert "succeeded" in (option.text_content() or "")
            page.goto(f"{base}/plugins/retrieval_review/review.html?job={finished}")
            page.locator("#anchors tbody tr").first.wait_for()
            page.wait_for_function("document.getElementById('status').textContent.includes('train_descriptor, "
                                   "succeeded')")
            assert page.locator("#epoch-label").text_content() == "8"  # a job opens at its newest evaluation
            slide(page, "#epoch", 0)
            page.wait_for_function("document.getElementById('epoch-label').textContent === '0'")
            page.locator("#folder").fill(f"job:{finished}/test")
            page.locator("#folder-form button").click()
            page.wait_for_function("document.getElementById('status').textContent.includes('test: 1 epochs')")
            # The running job: opened at its first evaluation, it follows the new ones.
            while httpx.get(f"{base}/api/plugins/retrieval_review/folder", params={"job": running}).status_code != 200:
                assert time.monotonic() < deadline
                time.sleep(0.2)
            page.goto(f"{base}/plugins/retrieval_review/review.html?job={running}")
            page.locator("#anchors tbody tr").first.wait_for()
            page.wait_for_function("document.getElementById('status').textContent.includes('running')")
            shown = page.locator("#epoch-label").text_content()
            page.wait_for_function(f"document.getElementById('epoch-label').textContent !== {shown!r}",
                                   timeout=120_000)  # the poll found a newer evaluation and moved to it
            assert int(page.locator("#epoch").get_attribute("max") or 0) >= 1
        finally:
            context.close()
            httpx.post(f"{base}/api/jobs/{running}/cancel")
