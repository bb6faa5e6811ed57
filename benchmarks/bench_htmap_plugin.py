"""HTMap overlay plugin benchmark: a St Lucia-sized result (21,815 images) on a trajectory whose
sampling gives 21,815 poses, through the API and through the viewer panel's drawing.

A temporary data root holds a TUM route of 21,815 poses 2 m apart (three laps of a circle; the TUM
default of 1 m keeps every pose) and the synthetic run of ``bench_htmap_overlay.py`` (547 locations,
about 4,300 loops), written as img2loc + sparse + processed loops.

Timed (median, min, max of ``--runs`` calls after one warm-up):
  * API ``POST /api/plugins/htmap/overlay`` through FastAPI's TestClient (sampling, overlay,
    statistics, 21,815-pose JSON and its decoding), cold (the files' mtimes bumped before each call, so
    the memo reads them again) and warm (memo hit);
  * the same with a generated ground truth (21,815 rows, each loop's match ±2) read and evaluated;
  * the viewer panel's ``show()`` (stand-in client: reading, colours, a 21,815-point cloud and the loop
    segments sent to viser), cold and warm, and its ``redraw()`` after time on z.
Target: <= 1 s for the overlay.

Run: ``python benchmarks/bench_htmap_plugin.py [--runs 7]``.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import viser

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent / "tests"))
from bench_htmap_overlay import INLIERS, N_IMAGES, report, synthetic_run  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from test_viewer_offsets_panel import ServerAsClient  # noqa: E402
from timing import machine, times_ms  # noqa: E402

from odoviz_server.app import create_app  # noqa: E402
from odoviz_server.htmap.results import write_results  # noqa: E402
from odoviz_server.model.memo import Memo  # noqa: E402
from odoviz_server.model.trajectory_store import TrajectoryStore  # noqa: E402
from odoviz_server.registry import build_registry  # noqa: E402
from odoviz_server.settings import Settings  # noqa: E402
from odoviz_server.viewer.session import Session, ViewerContext  # noqa: E402

ROUTE = "tum/route.txt"
RUNS = "runs"
GT = "gt/loops_synthetic.csv"


def write_root(root: Path) -> None:
    """The TUM route, the synthetic run and its ground truth under ``root``."""
    laps = 3
    per_lap = -(-N_IMAGES // laps)
    angle = np.arange(N_IMAGES) * 2 * np.pi / per_lap
    radius = 1.0 / np.sin(np.pi / per_lap)  # chord 2 m
    table = np.column_stack([np.arange(N_IMAGES) * 0.1, radius * np.cos(angle), radius * np.sin(angle),
                             np.zeros((N_IMAGES, 4)), np.ones(N_IMAGES)])
    (root / "tum").mkdir(parents=True)
    np.savetxt(root / ROUTE, table, fmt="%.6f")
    img2loc, loops = synthetic_run()
    write_results(root / RUNS, INLIERS, img2loc, loops, loops_format="sparse")
    rows: list[list[str]] = [[] for _ in range(N_IMAGES)]
    for i, j in zip(loops.query.tolist(), loops.match.tolist(), strict=True):
        rows[i] = [f"{max(j - 2, 0)}:{min(j + 2, i - 1)}"]
    (root / "gt").mkdir()
    (root / GT).write_text("img,index,loops\n" + "".join(f"img_{i}.png,{i},{';'.join(r)}\n"
                                                          for i, r in enumerate(rows)))


def touch(root: Path, *also: str) -> Callable[[], None]:
    """Bump the mtimes of the result files (and of ``also``), so the memo (keyed by file stamps)
    reads them again."""
    files = [*sorted((root / RUNS).glob("htmap_*.txt")), *(root / a for a in also)]

    def bump() -> None:
        for f in files:
            st = os.stat(f)
            os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    return bump


def cold(bump: Callable[[], None], fn: Callable[[], object]) -> Callable[[], object]:
    def run() -> object:
        bump()
        return fn()
    return run


def bench_api(root: Path, runs: int) -> None:
    client = TestClient(create_app(Settings(data_root=root, state_dir=root / "state")))
    traj = client.post("/api/trajectories", json={"path": ROUTE, "parser": "tum"}).json()["id"]
    body = {"folder": RUNS, "inliers": INLIERS, "trajectory": traj}

    def request(**extra: object) -> Callable[[], object]:
        def run() -> object:
            answer = client.post("/api/plugins/htmap/overlay", json={**body, **extra})
            answer.raise_for_status()
            return answer.json()
        return run

    got = request()()
    assert isinstance(got, dict) and got["n_poses"] == N_IMAGES, got
    print(f"API answer: {got['n_poses']} poses, {got['stats']['n_locations']} locations, "
          f"{got['stats']['loop_count']} loops")
    bump = touch(root)
    report("API overlay, files read (cold)", times_ms(cold(bump, request()), runs), 1000)
    report("API overlay, memo hit (warm)", times_ms(request(), runs), 1000)
    ev = request(ground_truth=GT, margin=10)()
    assert isinstance(ev, dict)
    print(f"  evaluation: P {ev['evaluation']['precision']}, R {ev['evaluation']['recall']}")
    report("API overlay + evaluation, results and ground truth read (cold)",
           times_ms(cold(touch(root, GT), request(ground_truth=GT)), runs), 1000)


def bench_viewer(root: Path, runs: int) -> None:
    registry = build_registry(use_entry_points=False)
    context = ViewerContext(TrajectoryStore(registry, root / "viewer-cache", data_root=root), registry, root, Memo())
    with contextlib.redirect_stdout(io.StringIO()):
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    session = Session(ServerAsClient(server), context)
    try:
        layer = session.load(ROUTE, "tum")
        assert layer is not None and len(layer.sampled) == N_IMAGES, session.data.status.content
        panel: Any = session.plugin_panels["htmap"]
        panel.folder.value = RUNS
        panel.refresh_results()
        answer = panel.show()
        assert answer is not None, panel.status.content
        print(f"viewer: {len(panel._cloud.points)} location points, {len(panel._lines.points)} loop segments")
        report("viewer panel show(), files read (cold)", times_ms(cold(touch(root), panel.show), runs), 1000)
        report("viewer panel show(), memo hit (warm)", times_ms(panel.show, runs), 1000)
        session.set_view("index", 0.05)
        report("viewer panel redraw() (time on z moved)", times_ms(panel.redraw, runs), 1000)
    finally:
        session.close()
        server.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    print(f"machine: {machine()}")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        write_root(root)
        bench_api(root, args.runs)
        bench_viewer(root, args.runs)


if __name__ == "__main__":
    main()
