"""What accounts cost: one argon2id password check (a login), identifying a request by session or
token (every request in password mode), and one API request with and without accounts.

In-process (Starlette's TestClient over ``GET /api/auth/me`` and ``GET /api/parsers``); the user
store is a fresh SQLite file in a temporary folder.

Run: ``python benchmarks/bench_auth.py [--runs 200]``
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fastapi.testclient import TestClient  # noqa: E402
from timing import machine, repeat  # noqa: E402

from odoviz_server.app import create_app  # noqa: E402
from odoviz_server.auth import AuthGate, UserStore, users_path  # noqa: E402
from odoviz_server.auth.passwords import hash_password, verify_password  # noqa: E402
from odoviz_server.settings import Settings  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    args = parser.parse_args()
    print(machine())
    encoded = hash_password("a password of bob")
    t = repeat(lambda: verify_password(encoded, "a password of bob"), runs=7, warmup=1)
    print(f"argon2id verify (64 MiB, t=3, p=4): median {t.median_ms:.1f} ms, min {t.min_ms:.1f} over {t.runs}")
    with tempfile.TemporaryDirectory() as tmp:
        root, state = Path(tmp) / "data", Path(tmp) / "state"
        root.mkdir()
        store = UserStore(users_path(state))
        store.add("bob", "a password of bob")
        sid, token = store.create_session("bob"), store.create_token("bob")[1]
        gate = AuthGate("password", store)
        for label, call in (("session", lambda: gate.identify(None, sid)),
                            ("token", lambda: gate.identify(f"Bearer {token}", None))):
            t = repeat(call, runs=args.runs, warmup=5)
            print(f"identify by {label}: median {t.median_ms * 1e3:.0f} us, max {t.max_ms * 1e3:.0f} us")
        headers = {"Authorization": f"Bearer {token}"}
        for mode in ("none", "password"):
            app = create_app(Settings(data_root=root, state_dir=state, auth=mode, tile_url=None))
            with TestClient(app) as client:
                t = repeat(lambda: client.get("/api/parsers", headers=headers), runs=args.runs, warmup=5)
                print(f"GET /api/parsers, auth {mode}: median {t.median_ms:.2f} ms, max {t.max_ms:.2f} ms")
        store.close()


if __name__ == "__main__":
    main()
