"""200 viewer websockets at once against a real `odoviz serve` on loopback: how many connect, and
how long each takes to connect (handshake through the proxy to viser) and to receive its first
frame from viser (the session's GUI being built).

All ``--sockets`` clients start together (asyncio, one process) with viser's subprotocol and a
same-origin ``Origin`` header, as the browser sends; with ``--auth on`` (the default when the
accounts code is there) they carry one logged-in session cookie. Each waits for its first message,
then all stay open until every one has connected or failed (bounded by ``--timeout``), then close.
Figures per run and the median of the runs; the server is restarted for each run, so every run
starts viser and builds all sessions from scratch.

Run: ``python benchmarks/bench_websockets.py [--sockets 200] [--runs 3] [--auth on|off]``
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import viser
import websockets

sys.path.insert(0, str(Path(__file__).resolve().parent))
from timing import machine  # noqa: E402

from odoviz_server.api.auth_routes import SESSION_COOKIE  # noqa: E402

SUBPROTOCOL = websockets.Subprotocol(f"viser-v{viser.__version__}")
PASSWORD = "load-test-password"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_server(demo: Path, state: Path, auth: bool) -> tuple[subprocess.Popen[bytes], str]:
    port = free_port()
    command = [sys.executable, "-m", "odoviz_server.cli", "serve", "--data", str(demo), "--port", str(port),
               "--state-dir", str(state)]
    if auth:
        command += ["--auth", "password"]
    proc = subprocess.Popen(command, env={**os.environ, "ODOVIZ_TILES": "off"}, stdout=subprocess.DEVNULL,
                            stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"odoviz serve exited with {proc.returncode}")
        try:
            httpx.get(f"{base}/login", timeout=2)
            return proc, base
        except httpx.TransportError:
            time.sleep(0.2)
    proc.kill()
    raise SystemExit("odoviz serve did not start within 120 s")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM, then SIGKILL if it has not exited within 30 s (a graceful stop can wait on clients)."""
    proc.terminate()
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def auth_wanted(choice: str | None) -> bool:
    """``--auth on/off``, or on by default where the accounts code (odoviz_server.auth) is installed."""
    if choice is not None:
        return choice == "on"
    try:
        import odoviz_server.auth  # noqa: F401
    except ImportError:
        return False
    return True


def add_users(state: Path, count: int) -> list[str]:
    """Accounts ``user0`` .. ``user{count-1}`` in ``state``'s user store, each with one login session
    made there (as a login earlier in the day would have); returns the sessions' cookie values.

    Sessions are made in the store rather than through POST /api/auth/login because every login from
    one address counts against that address's login budget (20 a minute): 50 users on loopback would
    be throttled, and logins are not what these benchmarks measure."""
    from odoviz_server.auth import UserStore, users_path

    store = UserStore(users_path(state))
    try:
        sessions = []
        for i in range(count):
            store.add(f"user{i}", PASSWORD)
            sessions.append(store.create_session(f"user{i}"))
        return sessions
    finally:
        store.close()


class Gate:
    """Opens once every socket has its first frame or has failed: then all close together."""

    def __init__(self, count: int) -> None:
        self.left = count
        self.open = asyncio.Event()

    def arrived(self) -> None:
        self.left -= 1
        if self.left == 0:
            self.open.set()


async def one_socket(url: str, origin: str, cookie: str | None, gate: Gate,
                     timeout_s: float) -> tuple[float, float] | str:
    """(handshake s, first message s) from the common start, or the error's name."""
    started = time.perf_counter()
    headers = {"Cookie": cookie} if cookie else None
    counted = False
    try:
        async with websockets.connect(url, subprotocols=[SUBPROTOCOL], origin=websockets.Origin(origin),
                                      additional_headers=headers, open_timeout=timeout_s, max_size=64 << 20,
                                      compression=None) as ws:
            connected = time.perf_counter() - started
            await asyncio.wait_for(ws.recv(), timeout_s)
            first = time.perf_counter() - started
            gate.arrived()
            counted = True
            await asyncio.wait_for(gate.open.wait(), timeout_s)  # held open while the others connect
            return connected, first
    except (OSError, TimeoutError, websockets.WebSocketException) as e:
        if not counted:
            gate.arrived()
        return type(e).__name__


async def storm(base: str, count: int, cookie: str | None, timeout_s: float) -> list[tuple[float, float] | str]:
    """``count`` sockets started at once; their results in start order."""
    url = base.replace("http://", "ws://") + "/viewer"
    gate = Gate(count)
    return list(await asyncio.gather(*(one_socket(url, base, cookie, gate, timeout_s) for _ in range(count))))


def percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sockets", type=int, default=200)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds a socket may take to connect")
    parser.add_argument("--auth", choices=("on", "off"), default=None)
    parser.add_argument("--demo", type=Path, default=None)
    opts = parser.parse_args()
    auth = auth_wanted(opts.auth)
    print(f"machine: {machine()}")
    print(f"{opts.sockets} concurrent viewer websockets, auth {'on' if auth else 'off'}, {opts.runs} runs")
    with tempfile.TemporaryDirectory() as tmp:
        demo = opts.demo
        if demo is None:
            from odoviz_server.demo import generate

            demo = generate(Path(tmp) / "demo", images=False)
        medians = []
        for run in range(opts.runs):
            state = Path(tmp) / f"state{run}"
            cookie = f"{SESSION_COOKIE}={add_users(state, 1)[0]}" if auth else None
            proc, base = start_server(demo, state, auth)
            try:
                results = asyncio.run(storm(base, opts.sockets, cookie, opts.timeout))
            finally:
                stop_server(proc)
            ok = [r for r in results if not isinstance(r, str)]
            errors = sorted({r for r in results if isinstance(r, str)})
            connects, firsts = [c for c, _ in ok], [f for _, f in ok]
            if not ok:
                print(f"run {run + 1}: none connected ({errors})")
                continue
            medians.append((statistics.median(connects), statistics.median(firsts)))
            print(f"run {run + 1}: {len(ok)}/{opts.sockets} connected; handshake p50 {statistics.median(connects):.2f} s "
                  f"(p90 {percentile(connects, 0.9):.2f}, max {max(connects):.2f}); first frame p50 "
                  f"{statistics.median(firsts):.2f} s (p90 {percentile(firsts, 0.9):.2f}, max {max(firsts):.2f})"
                  + (f"; errors: {errors}" if errors else ""))
        if medians:
            print(f"median of runs: handshake p50 {statistics.median(m[0] for m in medians):.2f} s, "
                  f"first frame p50 {statistics.median(m[1] for m in medians):.2f} s")


if __name__ == "__main__":
    main()
