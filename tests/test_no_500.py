"""No input answers 500, and no error breaks a keep-alive connection (issue 12, item 5).

Integers beyond 64 bits in job params, over-long paths, invalid JSON, unknown routes; submissions
that would fail later in a worker (unknown parser, conf key, camera, a sweep the mapper refuses)
are refused at submit; the queue per user and the size of params are capped; job errors show
data-root paths; a KITTI file cut inside its last number is an error naming the line.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import Request
from fastapi.testclient import TestClient
from live_server import live_server
from test_jobs_runner import StepsKind

from odoviz_server.api import deps
from odoviz_server.app import create_app
from odoviz_server.auth.store import User
from odoviz_server.registry import build_registry
from odoviz_server.settings import Settings

KITTI = "kitti/poses/00.txt"
LONG_NAME = "a" * 300
LONG_PATH = "/".join(["abcdefghij"] * 500)  # 5499 characters, over PATH_MAX


def kitti_text(n: int) -> str:
    return "".join(f"1.000000e+00 0.000000e+00 0.000000e+00 {i:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 "
                   f"0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 {2 * i:.6e}\n" for i in range(n))


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    folder = tmp_path / "data"
    (folder / "kitti" / "poses").mkdir(parents=True)
    (folder / "kitti" / "poses" / "00.txt").write_text(kitti_text(30))
    return folder


def make_client(root: Path, tmp_path: Path, **settings: Any) -> TestClient:
    registry = build_registry(use_entry_points=False)
    registry.job_kinds["steps"] = StepsKind
    app = create_app(Settings(data_root=root, state_dir=tmp_path / "state", **settings), registry)
    return TestClient(app, raise_server_exceptions=False)


@pytest.fixture()
def client(root: Path, tmp_path: Path) -> TestClient:
    return make_client(root, tmp_path)


def assert_error(answer: httpx.Response, status: int, error: str | tuple[str, ...]) -> dict[str, Any]:
    body = answer.json()
    assert answer.status_code == status, body
    assert body["error"] in ((error,) if isinstance(error, str) else error), body
    assert "message" in body
    return body


# -- integers beyond 64 bits -------------------------------------------------------------------------
@pytest.mark.parametrize("params", [{"every_m": 2**70}, {"every_m": -(2**64)}, {"conf": {"frame_period_s": 2**65}},
                                    {"conf": {"deep": [1, {"x": 2**100}]}}])
def test_huge_integers_in_job_params_are_422(client: TestClient, params: dict[str, Any]) -> None:
    answer = client.post("/api/jobs", json={"kind": "sample", "params": params, "inputs": {"trajectory": KITTI}})
    body = assert_error(answer, 422, "ConfError")
    assert "64" in body["message"]
    assert client.get("/api/jobs").json() == []


def test_huge_integers_elsewhere_are_not_500(client: TestClient) -> None:
    for path, body in [("/api/trajectories", {"path": KITTI, "conf": {"frame_period_s": 2**70}}),
                       ("/api/jobs", {"kind": "steps", "params": {"n": 2**70}}),
                       ("/api/curation/match", {"reference": "x", "params": {"tau_loss": 2**70}}),
                       ("/api/plugins/retrieval_review/reviews", {"query": "a", "database": "b", "k": 2**70})]:
        answer = client.post(path, json=body)
        assert answer.status_code < 500, (path, answer.text)
        assert answer.status_code < 400 or "error" in answer.json()


# -- over-long paths ---------------------------------------------------------------------------------
@pytest.mark.parametrize("path", [LONG_NAME, f"kitti/{LONG_NAME}.png", LONG_PATH, f"kitti/poses/{LONG_NAME}/x"])
def test_over_long_image_paths_are_4xx(client: TestClient, path: str) -> None:
    for query in ("", "?placeholder=false", "?max_size=64"):
        answer = client.get(f"/api/images/{path}{query}")
        assert answer.status_code in (403, 404), answer.text
        assert_error(answer, answer.status_code, ("PathError", "NotFoundError"))
        assert str(client.app.state.settings.data_root) not in answer.text  # type: ignore[attr-defined]


@pytest.mark.parametrize("path", [LONG_NAME, LONG_PATH])
def test_over_long_paths_are_4xx_on_every_route(client: TestClient, path: str) -> None:
    answers = [client.get(f"/api/files/{path}"), client.get(f"/files/{path}"),
               client.post("/api/trajectories", json={"path": path}),
               client.post("/api/jobs", json={"kind": "sample", "inputs": {"trajectory": path}}),
               client.get("/api/plugins/htmap/results", params={"folder": path}),
               client.get("/api/plugins/retrieval_review/folder", params={"folder": path}),
               client.post("/api/plugins/retrieval_review/reviews", json={"query": path, "database": path})]
    for answer in answers:
        assert 400 <= answer.status_code < 500, (answer.request.url, answer.text)
        assert "error" in answer.json()


# -- the {"error": ...} shape ------------------------------------------------------------------------
def json_body_routes(client: TestClient) -> list[tuple[str, str]]:
    spec = client.get("/openapi.json").json()
    return [(method.upper(), path) for path, ops in spec["paths"].items() for method, op in ops.items()
            if "application/json" in op.get("requestBody", {}).get("content", {})]


def test_invalid_json_answers_the_error_shape_on_every_route(client: TestClient) -> None:
    routes = json_body_routes(client)
    assert ("POST", "/api/jobs") in routes and len(routes) >= 6
    for method, path in routes:
        url = path.replace("{rid}", "0" * 16).replace("{job_id}", "0" * 32)
        for bad in (b"{bad", b'{"kind": "sample",', b"\xff\xfe", b""):
            answer = client.request(method, url, content=bad, headers={"content-type": "application/json"})
            body = assert_error(answer, 422, ("ValidationError", "ConfError"))  # ConfError: the login form
            assert set(body) >= {"error", "message"}, (path, body)
        if path == "/api/jobs":
            assert "invalid JSON at character" in client.post(url, content=b"{bad", headers={
                "content-type": "application/json"}).json()["message"]


def test_unknown_routes_and_methods_answer_the_error_shape(client: TestClient) -> None:
    assert_error(client.get("/api/no/such/route"), 404, "NotFound")
    answer = client.delete("/api/parsers")
    assert_error(answer, 405, "MethodNotAllowed")
    assert "GET" in answer.headers["allow"]
    assert_error(client.get("/static/no-such-file.js"), 404, "NotFound")


# -- validated at submit -----------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "params", "error", "words"), [
    ("sample", {"parser": "no_such_parser"}, "UnknownParserError", "no_such_parser"),
    ("sample", {"conf": {"no_such_key": 1}}, "ConfError", "no_such_key"),
    ("sample", {"parser": "kitti", "conf": {"frame_period_s": "fast"}}, "ConfError", "frame_period_s"),
    ("htmap", {"camera": "cam_9"}, "ConfError", "cam_9"),
    ("htmap", {"parser": "new_college", "camera": "cam_0"}, "ConfError", "cam_0"),
    ("htmap", {"sweep_param": "t_loop", "sweep": [0.5, 0.6]}, "ConfError", "t_loop"),
    ("htmap", {"sweep_param": "t_inliers", "verification": False, "sweep": [5, 6]}, "ConfError", "t_inliers"),
    ("htmap", {"sweep": [5, 5]}, "ConfError", "distinct"),
    ("htmap", {"sweep_param": "no_such_param"}, "ConfError", "sweep_param"),
])
def test_a_job_bound_to_fail_is_refused_at_submit(client: TestClient, kind: str, params: dict[str, Any],
                                                  error: str, words: str) -> None:
    answer = client.post("/api/jobs", json={"kind": kind, "params": params, "inputs": {"trajectory": KITTI}})
    assert words in assert_error(answer, 422, error)["message"]
    assert client.get("/api/jobs").json() == []  # nothing was queued


def test_an_undetectable_trajectory_is_refused_at_submit(client: TestClient, root: Path) -> None:
    (root / "notes.txt").write_text("nothing a parser knows\n")
    answer = client.post("/api/jobs", json={"kind": "sample", "params": {"conf": {}}, "inputs": {"trajectory": "notes.txt"}})
    assert_error(answer, 422, "UnknownParserError")


def test_good_parser_params_still_pass(client: TestClient) -> None:
    answer = client.post("/api/jobs", json={"kind": "sample", "params": {"parser": "kitti", "conf": {
        "frame_period_s": 0.2}}, "inputs": {"trajectory": KITTI}})
    assert answer.status_code == 202, answer.text


def test_params_over_the_size_limit_are_413(root: Path, tmp_path: Path) -> None:
    client = make_client(root, tmp_path, max_job_params_bytes=200)
    answer = client.post("/api/jobs", json={"kind": "steps", "params": {"n": 1, "pad": "x" * 300}})
    body = assert_error(answer, 413, "LimitError")
    assert body["setting"] == "max_job_params_bytes" and body["variable"] == "ODOVIZ_MAX_JOB_PARAMS_BYTES"


def blocked(client: TestClient, user: str | None = None) -> httpx.Response:
    headers = {} if user is None else {"x-test-user": user}
    return client.post("/api/jobs", json={"kind": "steps", "params": {"n": 2, "block": True}}, headers=headers)


def blocked_running(client: TestClient, user: str | None = None) -> httpx.Response:
    """:func:`blocked`, returned once that job runs: it no longer counts as queued, so the
    submissions after it meet the queue cap in a known order (CI once saw the worker take the first
    job only after the second had been refused, and then accept the third)."""
    answer = blocked(client, user)
    deadline = time.monotonic() + 60
    while client.get(f"/api/jobs/{answer.json()['id']}").json()["status"] == "queued":
        assert time.monotonic() < deadline, "the first job never started"
        time.sleep(0.02)
    return answer


def test_queued_jobs_are_capped_per_user(root: Path, tmp_path: Path) -> None:
    client = make_client(root, tmp_path, max_queued_jobs=2, job_workers=1)

    def user_of(request: Request) -> User | None:
        name = request.headers.get("x-test-user")
        return None if name is None else User(name=name, role="user", created_at=0.0)

    client.app.dependency_overrides[deps.current_user] = user_of  # type: ignore[attr-defined]
    with client:
        # One runs, two queue, the fourth is refused.
        answers = [blocked_running(client, "ada")] + [blocked(client, "ada") for _ in range(3)]
        refused = answers[-1]
        body = assert_error(refused, 429, "QueueFullError")
        assert body["setting"] == "max_queued_jobs" and body["limit"] == 2 and "'ada'" in body["message"]
        assert all(a.status_code == 202 for a in answers[:2])
        assert blocked(client, "grace").status_code == 202  # another user's queue is their own
        assert blocked(client).status_code == 202  # so is the shared one of requests without an account
        for record in client.get("/api/jobs").json():
            client.post(f"/api/jobs/{record['id']}/cancel")


def test_without_accounts_everyone_shares_one_queue(root: Path, tmp_path: Path) -> None:
    client = make_client(root, tmp_path, max_queued_jobs=1, job_workers=1)
    with client:
        answers = [blocked_running(client)] + [blocked(client) for _ in range(2)]
        assert answers[0].status_code == 202
        assert_error(answers[-1], 429, "QueueFullError")
        for record in client.get("/api/jobs").json():
            client.post(f"/api/jobs/{record['id']}/cancel")


# -- job errors show data-root paths -----------------------------------------------------------------
def test_job_errors_show_data_root_paths(root: Path, tmp_path: Path) -> None:
    bad = root / "kitti" / "poses" / "01.txt"
    bad.write_text(kitti_text(5) + "1 0 0 oops 0 1 0 0 0 0 1 0\n")
    with make_client(root, tmp_path) as client:
        job = client.post("/api/jobs", json={"kind": "sample", "params": {"parser": "kitti"},
                                             "inputs": {"trajectory": "kitti/poses/01.txt"}}).json()
        deadline = time.monotonic() + 60
        while (record := client.get(f"/api/jobs/{job['id']}").json())["status"] in ("queued", "running"):
            assert time.monotonic() < deadline, record
            time.sleep(0.05)
    assert record["status"] == "failed"
    assert "kitti/poses/01.txt:6" in record["error"], record["error"]
    shown = record["error"] + "\n".join(record["log_tail"])
    assert str(root) not in shown and str(tmp_path) not in shown


# -- KITTI cut inside its last number ----------------------------------------------------------------
@pytest.mark.parametrize(("cut", "words"), [(1, "written shorter"), (3, "written shorter"),
                                            (40, "fields where the lines above have 12")])
def test_a_kitti_file_cut_inside_its_last_line_is_refused(client: TestClient, root: Path, cut: int,
                                                          words: str) -> None:
    (root / "kitti" / "poses" / "00.txt").write_text(kitti_text(30).rstrip("\n")[:-cut])
    body = assert_error(client.post("/api/trajectories", json={"path": KITTI}), 422, "ParseError")
    assert body["line"] == 30 and words in body["message"] and "cut short" in body["message"]


def test_a_kitti_file_without_a_final_newline_still_loads(client: TestClient, root: Path) -> None:
    (root / "kitti" / "poses" / "00.txt").write_text(kitti_text(30).rstrip("\n"))
    answer = client.post("/api/trajectories", json={"path": KITTI})
    assert answer.status_code == 200 and answer.json()["poses"] == 30, answer.text


def test_a_cut_kitti_times_file_is_refused(client: TestClient, root: Path) -> None:
    times = root / "kitti" / "sequences" / "00" / "times.txt"
    times.parent.mkdir(parents=True)
    times.write_text("".join(f"{i * 0.1:.6e}\n" for i in range(30)).rstrip("\n")[:-2])
    body = assert_error(client.post("/api/trajectories", json={"path": KITTI}), 422, "ParseError")
    assert body["file"] == "kitti/sequences/00/times.txt" and body["line"] == 30


# -- keep-alive after errors (a real server, one connection) -----------------------------------------
def test_errors_never_break_the_keep_alive_connection(root: Path, tmp_path: Path) -> None:
    (tmp_path / "state").mkdir()
    former_500s = [("GET", f"/api/images/{LONG_NAME}", None, None),
                   ("POST", "/api/jobs", {"kind": "sample", "params": {"every_m": 2**70},
                                          "inputs": {"trajectory": KITTI}}, None),
                   ("POST", "/api/jobs", None, b"{not json"),
                   ("GET", "/test/boom", None, None),  # a real bug: 500, answered and survived
                   ("GET", "/api/no/such/route", None, None)]
    with live_server({"data_root": str(root), "state_dir": str(tmp_path / "state")}, boom=True) as server, \
            httpx.Client(base_url=server.url, limits=httpx.Limits(max_connections=1)) as http:
        first = http.get("/api/parsers")
        local = first.extensions["network_stream"].get_extra_info("client_addr")
        for method, url, json_body, content in former_500s:
            answer = http.request(method, url, json=json_body, content=content,
                                  headers={"content-type": "application/json"} if content else None)
            assert "error" in answer.json(), answer.text
            assert (answer.status_code >= 500) == (url == "/test/boom"), answer.text
            after = http.get("/api/parsers")
            assert after.status_code == 200
            assert after.extensions["network_stream"].get_extra_info("client_addr") == local, \
                f"the connection was replaced after {method} {url}"
        boom = http.get("/test/boom")
        assert boom.status_code == 500 and boom.json()["error"] == "InternalError"
        assert "a bug in a route" not in boom.text  # the traceback goes to the log, not the client


def test_a_lone_surrogate_in_a_path_is_4xx(client: TestClient) -> None:
    """An ASGI server that decodes invalid UTF-8 with surrogateescape hands the app lone surrogates:
    the file system cannot encode them (UnicodeEncodeError), which must not be a 500."""
    from test_traversal_suite import raw_request

    code, body = raw_request(client.app, "GET", "/api/images/\udcc0\udcae/x.png",  # type: ignore[arg-type]
                             query="placeholder=false")
    assert code == 403 and b"PathError" in body, body
    answer = client.post("/api/trajectories", content=b'{"path": "kitti/\\ud800.txt"}',
                         headers={"content-type": "application/json"})
    assert answer.status_code == 403 and answer.json()["error"] == "PathError"
