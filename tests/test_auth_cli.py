"""``odoviz users add|list|remove|passwd|token``, ``odoviz jobs --server`` sending a token, and
``odoviz serve`` refusing ``--auth none`` on a non-loopback host unless forced."""

from __future__ import annotations

import io
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import orjson
import pytest
import uvicorn

from odoviz_server.app import create_app
from odoviz_server.auth import UserStore, users_path
from odoviz_server.cli.main import main
from odoviz_server.settings import Settings


def run(argv: list[str], capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
        stdin: str = "") -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_users_add_list_passwd_remove(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    state = ["--state-dir", str(tmp_path)]
    assert run(["users", "add", "ann", "--role", "admin", "--password-stdin", *state], capsys, monkeypatch,
               "ann's password\n")[0] == 0
    assert run(["users", "add", "bob", "--password-stdin", *state], capsys, monkeypatch, "bob's password\n")[0] == 0
    code, out, _ = run(["users", "list", "--json", *state], capsys, monkeypatch)
    assert code == 0 and [(u["name"], u["role"]) for u in orjson.loads(out)] == [("ann", "admin"), ("bob", "user")]
    assert "password" not in out
    store = UserStore(users_path(tmp_path))
    assert store.authenticate("bob", "bob's password").role == "user"
    code, _, err = run(["users", "add", "bob", "--password-stdin", *state], capsys, monkeypatch, "another one\n")
    assert code == 2 and "already exists" in err
    code, _, err = run(["users", "add", "carl", "--password-stdin", *state], capsys, monkeypatch, "short\n")
    assert code == 2 and "8 to 1024" in err
    assert run(["users", "passwd", "bob", "--password-stdin", *state], capsys, monkeypatch, "bob's new one\n")[0] == 0
    assert store.authenticate("bob", "bob's new one").name == "bob"
    assert run(["users", "remove", "bob", *state], capsys, monkeypatch)[0] == 0
    assert [u.name for u in store.list()] == ["ann"]
    code, _, err = run(["users", "remove", "bob", *state], capsys, monkeypatch)
    assert code == 2 and "no user 'bob'" in err
    store.close()


def test_users_add_without_a_terminal_asks_for_password_stdin(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    code, _, err = run(["users", "add", "ann", "--state-dir", str(tmp_path)], capsys, monkeypatch)
    assert code == 2 and "--password-stdin" in err


def test_users_token_make_list_revoke(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    state = ["--state-dir", str(tmp_path)]
    run(["users", "add", "bob", "--password-stdin", *state], capsys, monkeypatch, "bob's password\n")
    code, out, err = run(["users", "token", "bob", "--label", "laptop", *state], capsys, monkeypatch)
    token = out.strip()
    assert code == 0 and token.startswith("odv_") and "shown once" in err
    store = UserStore(users_path(tmp_path))
    assert store.user_for_token(token).name == "bob"  # type: ignore[union-attr]
    code, out, _ = run(["users", "token", "bob", "--list", *state], capsys, monkeypatch)
    token_id = out.split()[0]
    assert code == 0 and "laptop" in out and token not in out
    assert run(["users", "token", "bob", "--revoke", token_id, *state], capsys, monkeypatch)[0] == 0
    assert store.user_for_token(token) is None
    store.close()


@pytest.fixture()
def server(tmp_path: Path) -> Iterator[tuple[str, str]]:
    """(URL, bob's token) of a password-mode server under uvicorn in a thread."""
    root, state = tmp_path / "data", tmp_path / "state"
    root.mkdir()
    store = UserStore(users_path(state))
    store.add("bob", "bob's password")
    token = store.create_token("bob")[1]
    store.close()
    app = create_app(Settings(data_root=root, state_dir=state, auth="password"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    uv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=uv.run, daemon=True)
    thread.start()
    while not uv.started:
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}", token
    finally:
        uv.should_exit = True
        thread.join(10)


def test_jobs_with_server_send_the_token(server: tuple[str, str], capsys: Any, monkeypatch: Any) -> None:
    url, token = server
    monkeypatch.delenv("ODOVIZ_TOKEN", raising=False)
    code, _, err = run(["jobs", "kinds", "--server", url], capsys, monkeypatch)
    assert code == 2 and "401" in err and "log in first" in err
    code, out, _ = run(["jobs", "kinds", "--server", url, "--token", token, "--json"], capsys, monkeypatch)
    assert code == 0 and "sample" in {k["name"] for k in orjson.loads(out)}
    code, _, err = run(["jobs", "list", "--server", url, "--token", "odv_wrong"], capsys, monkeypatch)
    assert code == 2 and "invalid or revoked API token" in err
    monkeypatch.setenv("ODOVIZ_TOKEN", token)
    assert run(["jobs", "list", "--server", url, "--json"], capsys, monkeypatch)[0] == 0


def test_serve_refuses_auth_none_on_a_non_loopback_host(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    started: list[dict[str, Any]] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: started.append({"app": app, **kw}))
    monkeypatch.delenv("ODOVIZ_AUTH", raising=False)
    base = ["serve", "--data", str(tmp_path), "--state-dir", str(tmp_path / "state"), "--host", "0.0.0.0"]
    code, _, err = run([*base, "--auth", "none"], capsys, monkeypatch)
    assert code == 2 and "--force-no-auth" in err and not started
    code, _, err = run(base, capsys, monkeypatch)  # auto without users on a public interface
    assert code == 2 and "odoviz users add" in err and not started
    code, _, err = run([*base, "--auth", "none", "--force-no-auth"], capsys, monkeypatch)
    assert code == 0 and "accounts: off" in err and started[0]["app"].state.auth.mode == "none"
    assert started[0]["forwarded_allow_ips"] == ["127.0.0.1", "::1"]


def test_serve_picks_password_once_a_user_exists(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    started: list[Any] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: started.append(app))
    monkeypatch.delenv("ODOVIZ_AUTH", raising=False)
    base = ["serve", "--data", str(tmp_path), "--state-dir", str(tmp_path / "state")]
    assert run(base, capsys, monkeypatch)[0] == 0 and started[-1].state.auth.mode == "none"  # fresh: no setup
    run(["users", "add", "ann", "--role", "admin", "--password-stdin", "--state-dir", str(tmp_path / "state")],
        capsys, monkeypatch, "ann's password\n")
    code, _, err = run(base, capsys, monkeypatch)
    assert code == 0 and "accounts: on" in err and started[-1].state.auth.mode == "password"


def test_serve_runs_uvicorn_with_a_short_gil_switch_and_httptools(tmp_path: Path, capsys: Any, monkeypatch: Any) -> None:
    """docs/decisions.md: 1 ms GIL switch interval while serving (restored after), HTTP parsed by httptools."""
    from odoviz_server.cli.main import GIL_SWITCH_INTERVAL_S

    seen: list[float] = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: seen.append(sys.getswitchinterval()))
    before = sys.getswitchinterval()
    assert run(["serve", "--data", str(tmp_path), "--state-dir", str(tmp_path / "state")], capsys, monkeypatch)[0] == 0
    assert seen == [GIL_SWITCH_INTERVAL_S] and sys.getswitchinterval() == before != GIL_SWITCH_INTERVAL_S
    config = uvicorn.Config(create_app(Settings(data_root=tmp_path, state_dir=tmp_path / "state2")))
    config.load()  # what `http="auto"` picks: the dependency's compiled parser, not h11
    assert config.http_protocol_class.__name__ == "HttpToolsProtocol"
