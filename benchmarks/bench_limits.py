"""Memory of a real server under oversized input, with the limits of docs/limits.md and without them.

Starts ``odoviz serve``'s app under uvicorn (tests/live_server.py) on loopback and reads the server
process's peak resident set (``VmHWM`` in /proc) before and after each attack:

* a 300 MB request body, streamed chunked (no Content-Length) and declared (Content-Length);
* three thumbnails (``/api/images/...?max_size=256``) of a 20000 x 20000 PNG (a few hundred KB on
  disk, 400 MB as grey pixels, 1.2 GB as RGB);
* seven parsers forced over a 200 MB text file (``POST /api/trajectories`` with ``parser``);
* the in-memory trajectory LRU after loading three 500 000-pose KITTI files (``memory_usage``, in
  this process, for three byte bounds).

Each attack runs on a fresh server so that each peak is its own.

``--baseline`` also runs each attack with its limit raised out of the way (what the server did
before the limits); that needs a few GB of free memory.

Run: ``python benchmarks/bench_limits.py [--baseline]``
"""

from __future__ import annotations

import argparse
import socket
import struct
import sys
import tempfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
import httpx  # noqa: E402
from live_server import LiveServer, live_server  # noqa: E402

MIB = 1 << 20
PARSERS = ("kitti", "tum", "euroc", "robotcar_ins", "robotcar_vo", "new_college", "st_lucia")


def png_bomb(path: Path, side: int) -> None:
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    packer = zlib.compressobj(9)
    row = b"\x00" * (side + 1)
    idat = b"".join(packer.compress(row) for _ in range(side)) + packer.flush()
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", side, side, 8, 0, 0, 0, 0))
                     + chunk(b"IDAT", idat) + chunk(b"IEND", b""))


def kitti_lines(n: int) -> bytes:
    line = "1.000000e+00 0.000000e+00 0.000000e+00 {0:.6e} 0.000000e+00 1.000000e+00 0.000000e+00 " \
           "0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 {1:.6e}\n"
    return "".join(line.format(i * 0.5, i * 1.0) for i in range(n)).encode()


def layout(base: Path) -> Path:
    root = base / "data"
    (root / "pics").mkdir(parents=True)
    png_bomb(root / "pics" / "bomb.png", 20000)
    (root / "big").mkdir()
    block = kitti_lines(10_000)
    with open(root / "big" / "big.txt", "wb") as f:
        for _ in range(200 * MIB // len(block) + 1):
            f.write(block)
    (root / "kitti" / "poses").mkdir(parents=True)
    poses = kitti_lines(500_000)
    for k in range(3):
        (root / "kitti" / "poses" / f"0{k}.txt").write_bytes(poses)
    return root


def grown_mib(server: LiveServer, before_kib: int) -> float:
    return (server.memory_kib("VmHWM") - before_kib) / 1024


def body_attack(server: LiveServer) -> str:
    chunk = b"%x\r\n" % MIB + b"x" * MIB + b"\r\n"
    sent = 0
    with socket.create_connection(("127.0.0.1", server.port), timeout=120) as s:
        s.sendall(b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Transfer-Encoding: chunked\r\n\r\n")
        try:
            for _ in range(300):
                s.sendall(chunk)
                sent += 1
            s.sendall(b"0\r\n\r\n")
            status = s.recv(64).split(b"\r\n")[0].decode()
        except OSError:
            status = "connection closed by the server"
    with socket.create_connection(("127.0.0.1", server.port), timeout=120) as s:
        s.sendall(b"POST /api/jobs HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 314572800\r\n\r\n")
        s.settimeout(5)
        try:
            declared = s.recv(64).split(b"\r\n")[0].decode()
        except OSError:
            declared = "no answer before the body (the server waits for it)"
    return f"chunked: {sent} MiB taken, {status}; declared: {declared}"


def attacks(root: Path) -> dict[str, Callable[[LiveServer, httpx.Client], str]]:
    size = (root / "big" / "big.txt").stat().st_size / 1e6

    def body(server: LiveServer, http: httpx.Client) -> str:
        return f"300 MB body: {body_attack(server)}"

    def thumbnails(server: LiveServer, http: httpx.Client) -> str:
        codes = [http.get("/api/images/pics/bomb.png", params={"max_size": 256}).status_code for _ in range(3)]
        return f"3 thumbnails of a 20000x20000 PNG: {codes}"

    def parsers(server: LiveServer, http: httpx.Client) -> str:
        codes = [http.post("/api/trajectories", json={"path": "big/big.txt", "parser": p}).status_code
                 for p in PARSERS]
        return f"7 parsers forced over a {size:.0f} MB KITTI-format file: {codes}"

    return {"body": body, "thumbnails": thumbnails, "parsers": parsers}


def run(root: Path, state: Path, limits: dict[str, Any], label: str) -> None:
    """Each attack on a fresh server, so each peak is its own."""
    print(f"\n== {label}")
    for name, attack in attacks(root).items():
        folder = state / name
        folder.mkdir(parents=True)
        settings = {"data_root": str(root), "state_dir": str(folder), **limits}
        with live_server(settings, timeout_s=120) as server, httpx.Client(base_url=server.url, timeout=600) as http:
            before = server.memory_kib("VmHWM")
            outcome = attack(server, http)
            print(f"{outcome}; peak RSS {before / 1024:.0f} -> {server.memory_kib('VmHWM') / 1024:.0f} MiB "
                  f"(+{grown_mib(server, before):.0f})", flush=True)


def lru(root: Path, state: Path) -> None:
    """What the in-memory LRU holds after three 500 000-pose loads, per byte bound (in process)."""
    from odoviz_server.model.limits import trajectory_nbytes
    from odoviz_server.model.trajectory_store import TrajectoryStore
    from odoviz_server.registry import build_registry

    registry = build_registry(use_entry_points=False)
    print("\n== the trajectory LRU after loading three 500000-pose KITTI files")
    for bound in (1 << 34, 512 * MIB, 64 * MIB):
        store = TrajectoryStore(registry, state / "lru-cache", data_root=root, memory_bytes=bound)
        sizes = [trajectory_nbytes(store.open(root / "kitti" / "poses" / f"0{k}.txt").trajectory) for k in range(3)]
        count, held = store.memory_usage()
        print(f"memory_trajectory_bytes {bound / MIB:.0f} MiB: holds {count} trajectories, {held / MIB:.0f} MiB "
              f"(each {sizes[0] / MIB:.0f} MiB of arrays)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", action="store_true", help="also run with the limits raised (needs GBs)")
    args = parser.parse_args()
    print(f"python {sys.version.split()[0]} on {socket.gethostname()}")
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        root = layout(base)
        (base / "state-limits").mkdir()
        run(root, base / "state-limits", {}, "with the limits (the defaults)")
        if args.baseline:
            (base / "state-raised").mkdir()
            raised = {"max_body_bytes": 1 << 30, "max_image_pixels": 1 << 30, "max_parser_input_bytes": 1 << 30}
            run(root, base / "state-raised", raised, "limits raised out of the way (the server before them)")
        lru(root, base)


if __name__ == "__main__":
    main()
