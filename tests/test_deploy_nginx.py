"""deploy/nginx.conf, run for real: nginx (one unprivileged-style process, loopback ports, a
throwaway self-signed certificate made with openssl) in front of `odoviz serve`; a page, the API and
the viewer websocket go through it over TLS, and the server's checks still see the right Host,
Origin and scheme. Skipped when nginx or openssl is missing, except in CI (CI=true), which installs
nginx (.ci/run) and must run it."""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
import viser
import websockets

REPO = Path(__file__).resolve().parents[1]
SITE = REPO / "deploy" / "nginx.conf"
KITTI = "kitti/poses/00.txt"


def _tool(name: str) -> str:
    found = shutil.which(name) or next((p for p in (f"/usr/sbin/{name}", f"/sbin/{name}") if Path(p).is_file()), None)
    if found is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"CI=true but {name} is not installed (apt-get install -y {name})")
        pytest.skip(f"{name} is not installed (apt-get install -y {name})")
    return found


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_for_port(port: int, process: subprocess.Popen[bytes], what: str, log: Path | None = None) -> None:
    """Until something accepts on 127.0.0.1:``port`` (bounded: 60 s); fails if ``process`` exits."""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if process.poll() is not None:
            detail = log.read_text(errors="replace")[-2000:] if log and log.is_file() else ""
            pytest.fail(f"{what} exited with {process.returncode}: {detail}")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.1)
    pytest.fail(f"{what} did not listen on port {port}")


def stop(process: subprocess.Popen[bytes]) -> None:
    process.terminate()
    try:
        process.wait(15)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)


def render_site(text: str, app_port: int, http_port: int, https_port: int, cert: Path, key: Path) -> str:
    """The shipped site file with loopback ports and the test certificate; every replaced line must
    be there, so a change to the shipped file that this test no longer covers fails it."""
    replacements = [("server 127.0.0.1:8000;", f"server 127.0.0.1:{app_port};"),
                    ("listen 80;", f"listen 127.0.0.1:{http_port};"), ("listen [::]:80;", ""),
                    ("listen 443 ssl;", f"listen 127.0.0.1:{https_port} ssl;"), ("listen [::]:443 ssl;", ""),
                    ("/etc/letsencrypt/live/odoviz.example.org/fullchain.pem", str(cert)),
                    ("/etc/letsencrypt/live/odoviz.example.org/privkey.pem", str(key))]
    for old, new in replacements:
        assert old in text, f"deploy/nginx.conf no longer has {old!r}: update this test with it"
        text = text.replace(old, new)
    return text


@dataclass
class Proxied:
    https: str  # https://127.0.0.1:<port>
    http: str  # http://127.0.0.1:<port> (redirects)
    tls: ssl.SSLContext  # trusts the test certificate only


@pytest.fixture(scope="module")
def proxied(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Proxied]:
    nginx, openssl = _tool("nginx"), _tool("openssl")
    tmp = tmp_path_factory.mktemp("nginx")
    root = tmp / "data"
    (root / "kitti" / "poses").mkdir(parents=True)
    (root / KITTI).write_text("".join(f"1 0 0 {i} 0 1 0 0 0 0 1 0\n" for i in range(5)))

    cert, key = tmp / "cert.pem", tmp / "key.pem"
    subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                    "-nodes", "-keyout", str(key), "-out", str(cert), "-days", "2", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True)

    app_port, http_port, https_port = free_port(), free_port(), free_port()
    env = {**os.environ, "ODOVIZ_TILES": "off"}
    server_log = tmp / "server.log"
    with server_log.open("wb") as log:
        server = subprocess.Popen([sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(root),
                                   "--host", "127.0.0.1", "--port", str(app_port), "--state-dir", str(tmp / "state")],
                                  env=env, stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_port(app_port, server, "odoviz serve", server_log)
        site = tmp / "odoviz.conf"
        site.write_text(render_site(SITE.read_text(), app_port, http_port, https_port, cert, key))
        # Foreground, one process (no master/worker switch to another user): runs as whoever runs
        # the test, every path under tmp.
        (tmp / "nginx.conf").write_text(f"""
daemon off;
master_process off;
pid {tmp}/nginx.pid;
error_log {tmp}/error.log warn;
events {{ worker_connections 512; }}
http {{
    access_log {tmp}/access.log;
    client_body_temp_path {tmp}/client_body;
    proxy_temp_path {tmp}/proxy;
    fastcgi_temp_path {tmp}/fastcgi;
    uwsgi_temp_path {tmp}/uwsgi;
    scgi_temp_path {tmp}/scgi;
    include {site};
}}
""")
        args = [nginx, "-p", str(tmp), "-e", str(tmp / "error.log"), "-c", str(tmp / "nginx.conf")]
        checked = subprocess.run([*args, "-t"], capture_output=True, text=True)
        assert checked.returncode == 0, checked.stderr
        proxy = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
        try:
            wait_for_port(https_port, proxy, "nginx", tmp / "error.log")
            yield Proxied(f"https://127.0.0.1:{https_port}", f"http://127.0.0.1:{http_port}",
                          ssl.create_default_context(cafile=str(cert)))
        finally:
            stop(proxy)
    finally:
        stop(server)


def test_a_page_over_tls_with_hsts_because_the_proxy_says_https(proxied):
    r = httpx.get(f"{proxied.https}/", verify=proxied.tls)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    # uvicorn trusts X-Forwarded-Proto from 127.0.0.1 (its default): the app knows it is behind TLS.
    assert r.headers["strict-transport-security"] == "max-age=31536000"
    assert "script-src 'self'" in r.headers["content-security-policy"]


def test_plain_http_redirects_to_https(proxied):
    r = httpx.get(f"{proxied.http}/api/files/?x=1")
    assert r.status_code == 301 and r.headers["location"] == "https://127.0.0.1/api/files/?x=1"


def test_the_api_through_the_proxy_with_same_origin_and_without_origin(proxied):
    with httpx.Client(base_url=proxied.https, verify=proxied.tls) as c:
        assert [e["name"] for e in c.get("/api/files/").json()] == ["kitti"]
        same = c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": proxied.https})
        assert same.status_code == 200 and same.json()["poses"] == 5
        assert c.post("/api/trajectories", json={"path": KITTI}).status_code == 200  # a script: no Origin
        poses = c.get(f"/api/trajectories/{same.json()['id']}/poses", params={"fields": "position"})
        assert poses.status_code == 200 and poses.json()["n"] == 5


def test_the_servers_checks_see_through_the_proxy(proxied):
    with httpx.Client(base_url=proxied.https, verify=proxied.tls) as c:
        evil = c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": "https://evil.example"})
        assert evil.status_code == 403 and evil.json()["error"] == "CrossOriginRequest"
        # An origin on the proxy's host but another port (the plain-http one) is another origin.
        assert c.post("/api/trajectories", json={"path": KITTI}, headers={"origin": proxied.http}).status_code == 403
        rebound = c.get("/api/files/", headers={"host": "attacker.example"})
        assert rebound.status_code == 400 and rebound.json()["error"] == "InvalidHost"


def test_bodies_over_the_proxy_limit_stop_at_nginx(proxied):
    r = httpx.post(f"{proxied.https}/api/trajectories", content=b" " * (17 << 20), verify=proxied.tls,
                   headers={"content-type": "application/json"})
    assert r.status_code == 413


def test_the_viewer_page_and_its_websocket_through_the_proxy(proxied):
    page = httpx.get(f"{proxied.https}/viewer/", verify=proxied.tls, timeout=60)
    assert page.status_code == 200 and "wasm-unsafe-eval" in page.headers["content-security-policy"]
    url = proxied.https.replace("https://", "wss://") + "/viewer"
    protocol = [websockets.Subprotocol(f"viser-v{viser.__version__}")]

    async def first_message(origin: str) -> object:
        async with websockets.connect(url, ssl=proxied.tls, subprotocols=protocol, open_timeout=60,
                                      origin=websockets.Origin(origin), max_size=64 << 20) as ws:
            return await asyncio.wait_for(ws.recv(), 60)

    assert asyncio.run(first_message(proxied.https))  # viser's first frame came through nginx
    with pytest.raises(websockets.InvalidStatus) as refused:
        asyncio.run(first_message("https://evil.example"))
    assert refused.value.response.status_code == 403


# -- the systemd unit ---------------------------------------------------------------------------------

UNIT = REPO / "deploy" / "odoviz.service"


def unit_entries() -> dict[str, list[str]]:
    """``Section.Key`` -> its values in file order (Environment= repeats)."""
    entries: dict[str, list[str]] = {}
    section = ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
        elif line and not line.startswith("#"):
            key, _, value = line.partition("=")
            entries.setdefault(f"{section}.{key}", []).append(value)
    return entries


def test_the_unit_runs_serve_on_loopback_with_settings_the_server_knows():
    from odoviz_server.cli.main import build_parser
    from odoviz_server.settings import ENV_NAMES, settings_from_env

    entries = unit_entries()
    command = entries["Service.ExecStart"][0].split()
    assert command[0].endswith("/odoviz") and command[1] == "serve"
    args = build_parser().parse_args(command[1:])
    assert args.host == "127.0.0.1" and args.auth == "password"  # nginx is the one way in, users log in
    env = dict(item.split("=", 1) for item in entries["Service.Environment"])
    assert set(env) <= set(ENV_NAMES.values()), "an Environment= variable the server does not read"
    settings = settings_from_env(env, data_root=REPO, host=args.host, port=args.port)  # valid values
    assert settings.allowed_hosts == ["odoviz.example.org"]
    # The server may write its state folder and only read the data root.
    assert entries["Service.ReadWritePaths"] == [env["ODOVIZ_STATE_DIR"]]
    assert entries["Service.ReadOnlyPaths"] == [str(args.data)]
    assert entries["Service.ProtectSystem"] == ["strict"]
    assert entries["Service.KillMode"] == ["mixed"]  # SIGTERM to the server first: it marks jobs interrupted


def test_systemd_accepts_the_unit(tmp_path):
    analyze, odoviz = shutil.which("systemd-analyze"), shutil.which("odoviz")
    if analyze is None or odoviz is None:
        pytest.skip("systemd-analyze or the odoviz script is not installed here")
    unit = tmp_path / "odoviz.service"
    unit.write_text(UNIT.read_text().replace("/opt/odoviz/venv/bin/odoviz", odoviz))
    checked = subprocess.run([analyze, "verify", str(unit)], capture_output=True, text=True)
    problems = [line for line in checked.stderr.splitlines() if "odoviz.service" in line]
    assert checked.returncode == 0 and problems == [], checked.stderr
