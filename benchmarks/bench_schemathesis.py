"""Schemathesis's own command line over the OpenAPI schema of a real server with accounts on.

Starts the app under uvicorn on loopback (tests/live_server.py) with ``auth password``, an admin
and an API token, then runs ``schemathesis run`` with the token on every request and the checks
``not_a_server_error`` (no 5xx) and ``status_code_conformance`` (no status the schema does not
document), ``--max-examples`` per operation, a fixed seed. Prints schemathesis's summary: the
operations, test cases and failures (the figures in docs/limits.md).

Run: ``python benchmarks/bench_schemathesis.py [--max-examples 100] [--seed 1]``
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from live_server import live_server  # noqa: E402

from odoviz_server.auth.store import UserStore, users_path  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-examples", type=int, default=100)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root, state = Path(tmp) / "data", Path(tmp) / "state"
        (root / "kitti" / "poses").mkdir(parents=True)
        (root / "kitti" / "poses" / "00.txt").write_text(
            "".join(f"1 0 0 {i} 0 1 0 0 0 0 1 {2 * i}\n" for i in range(50)))
        users = UserStore(users_path(state))
        users.add("ann", "correct horse battery", "admin")
        _, token = users.create_token("ann", "bench")
        users.close()
        settings = {"data_root": str(root), "state_dir": str(state), "auth": "password"}
        with live_server(settings, timeout_s=120) as server:
            command = [shutil.which("schemathesis") or "schemathesis", "run", f"{server.url}/openapi.json",
                       "-H", f"Authorization: Bearer {token}", "--checks",
                       "not_a_server_error,status_code_conformance", "--max-examples", str(args.max_examples),
                       "--seed", str(args.seed), "--workers", "1"]
            print("$", " ".join(c if not c.startswith("Authorization") else "Authorization: Bearer <token>"
                                for c in command[1:]), flush=True)
            done = subprocess.run(command, capture_output=True, text=True)
            print("\n".join(done.stdout.splitlines()[-40:]))
            print(f"exit status {done.returncode}")


if __name__ == "__main__":
    main()
