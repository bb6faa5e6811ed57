"""GET /api/plugins, and what the plugins registered mounted: static folders under /plugins/<name>/
(confined to the folder: no traversal, no symlink out, 404 for missing), the home page's links to
plugin pages, and the redirects of moved URLs (the review page, the HTMap API's old prefix)."""

from __future__ import annotations

from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from odoviz_server.app import create_app
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

PLUGIN = '''
from pathlib import Path

def register(registry):
    registry.add_static(Path(__file__).parent / "lab_static", page="page.html")
'''


@pytest.fixture()
def client(tmp_path: Path) -> TestClient:
    plugins, data = tmp_path / "plugins", tmp_path / "data"
    static = plugins / "lab_static"
    (static / "img").mkdir(parents=True)
    data.mkdir()
    (plugins / "lab.py").write_text(PLUGIN)
    (static / "page.html").write_text('<link rel="stylesheet" href="page.css"><p>lab page</p>')
    (static / "page.css").write_text("p { color: red; }")
    (static / "index.html").write_text("<p>lab index</p>")
    (static / "img" / "dot.svg").write_text("<svg xmlns='http://www.w3.org/2000/svg'/>")
    (plugins / "secret.txt").write_text("outside the static folder")
    (static / "leak.txt").symlink_to(plugins / "secret.txt")
    (static / "inside.css").symlink_to(static / "page.css")
    settings = Settings(data_root=data, state_dir=tmp_path / "state", plugin_dirs=[plugins], tile_url=None)
    return TestClient(create_app(settings, build_registry([plugins], use_entry_points=False)))


def test_a_plugin_folder_is_served_under_its_name(client: TestClient) -> None:
    page = client.get("/plugins/lab/page.html")
    assert page.status_code == 200 and "lab page" in page.text and page.headers["content-type"].startswith("text/html")
    assert client.get("/plugins/lab/page.css").headers["content-type"].startswith("text/css")
    assert client.get("/plugins/lab/img/dot.svg").status_code == 200
    assert "lab index" in client.get("/plugins/lab/").text  # a folder serves its index.html
    assert client.get("/plugins/lab/inside.css").text == "p { color: red; }"  # a symlink within the folder


@pytest.mark.parametrize("path", ["/plugins/lab/missing.html", "/plugins/lab/leak.txt", "/plugins/lab/..%2fsecret.txt",
                                  "/plugins/lab/img/..%2f..%2fsecret.txt", "/plugins/lab/%2e%2e/secret.txt",
                                  "/plugins/lab/img/", "/plugins/nobody/page.html"])
def test_nothing_outside_the_folder_is_served(client: TestClient, path: str) -> None:
    answer = client.get(path)
    assert answer.status_code == 404 and "outside the static folder" not in answer.text


def test_the_plugin_list_names_its_static_url_and_page(client: TestClient) -> None:
    plugins = {p["name"]: p for p in client.get("/api/plugins").json()}
    assert plugins["lab"]["provides"] == ["static"]
    assert plugins["lab"]["static_url"] == "/plugins/lab/" and plugins["lab"]["page"] == "/plugins/lab/page.html"
    review = plugins["retrieval_review"]
    assert review["page"] == "/plugins/retrieval_review/review.html"
    assert plugins["htmap"]["static_url"] == "" and plugins["htmap"]["page"] == ""


def test_the_home_page_links_plugin_pages_from_the_plugin_list(client: TestClient) -> None:
    """No built-in page is hard-wired into the home page: app.js links every plugin's ``page``."""
    home = client.get("/").text
    assert 'id="plugin-pages"' in home and "review.html" not in home
    script = client.get("/static/app.js").text
    assert 'getJSON("/api/plugins")' in script and "plugin.page" in script


def test_the_review_page_is_the_plugins_and_its_old_url_redirects(client: TestClient) -> None:
    page = client.get("/plugins/retrieval_review/review.html")
    assert page.status_code == 200 and "Top-k retrieval review" in page.text
    assert 'src="review.js"' in page.text and 'href="review.css"' in page.text  # relative: location-free
    for name in ("review.js", "review.css", "review_charts.js", "review_view.js"):
        assert client.get(f"/plugins/retrieval_review/{name}").status_code == 200, name
    old = client.get("/static/review.html?folder=a/b&epoch=2", follow_redirects=False)
    assert old.status_code == 308
    assert old.headers["location"] == "/plugins/retrieval_review/review.html?folder=a/b&epoch=2"
    assert "Top-k retrieval review" in client.get("/static/review.html").text
    assert client.get("/static/review.js").status_code == 404  # the scripts live with the plugin only


def test_the_htmap_apis_old_prefix_redirects_keeping_the_method(client: TestClient) -> None:
    old = client.get("/api/plugins/htmap_overlay/folders?under=x", follow_redirects=False)
    assert old.status_code == 308 and old.headers["location"] == "/api/plugins/htmap/folders?under=x"
    posted = client.post("/api/plugins/htmap_overlay/overlay", json={"folder": "x"}, follow_redirects=False)
    assert posted.status_code == 308 and posted.headers["location"] == "/api/plugins/htmap/overlay"
    followed = client.get("/api/plugins/htmap_overlay/folders")
    assert followed.status_code == 200 and followed.json()["folders"] == []
