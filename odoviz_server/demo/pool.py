"""Render :class:`~odoviz_server.demo.datasets.ImageBatch` es to files, in worker processes when it pays.

Kept apart from the rest of the demo so that a worker process imports only what rendering needs.
Every frame's pixels depend only on its batch and index, so the files are the same whichever
process renders them and in whatever order.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from odoviz_server.demo.render import Renderer, write_image
from odoviz_server.demo.world import World

if TYPE_CHECKING:
    from odoviz_server.demo.datasets import ImageBatch

#: Frames per task given to a worker: large enough to amortise the hand-over, small enough to balance.
PIECE = 400
#: Below this many frames the worker start-up costs more than it saves.
SERIAL_BELOW = 800

_worlds: dict[str, World] = {}
_root = Path()
_renderers: dict[tuple[str, object, str], Renderer] = {}


def _init(worlds: Mapping[str, World], root: str, nice: int = 0) -> None:
    global _root
    if nice:
        os.nice(nice)
    _worlds.clear()
    _worlds.update(worlds)
    _renderers.clear()
    _root = Path(root)


def _render_piece(batch: ImageBatch) -> int:
    """Render and write every frame of ``batch`` under the current root that is not there yet (one
    the server made on request meanwhile, lazy.py, holds the same bytes); return how many frames."""
    key = (batch.world, batch.camera, batch.condition.name)
    renderer = _renderers.get(key)
    if renderer is None:
        renderer = _renderers[key] = Renderer(_worlds[batch.world], batch.camera, batch.condition)
    for i, rel in enumerate(batch.paths):
        if (_root / rel).is_file():
            continue
        img = renderer.render(batch.xy_m[i], float(batch.heading_rad[i]), [batch.seed, batch.offset + i])
        write_image(_root / rel, img, batch.encoding)
    return len(batch.paths)


def default_workers() -> int:
    """Worker processes to use: the CPUs this process may run on (at most 8)."""
    try:
        n = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        n = os.cpu_count() or 1
    return max(1, min(n, 8))


def render_all(root: Path, worlds: Mapping[str, World], batches: Sequence[ImageBatch],
               progress: Callable[[int, int], None], workers: int | None = None,
               stop: threading.Event | None = None, nice: int = 0) -> int:
    """Render every frame of ``batches`` into files under ``root``; return the number written.

    Args:
        root: the folder the batches' relative paths are under.
        worlds: the worlds the batches name.
        batches: what to render.
        progress: called with (frames done, frames in all) as pieces finish.
        workers: processes to use (default :func:`default_workers`; 1 renders in this process).
        stop: when set, return after the piece being collected (the workers are terminated).
        nice: added to the workers' niceness (rendering behind a server that must stay responsive).
    """
    pieces = [p for b in batches for p in b.split(PIECE)]
    total = sum(len(p.paths) for p in pieces)
    for folder in sorted({(root / rel).parent for p in pieces for rel in p.paths}):
        folder.mkdir(parents=True, exist_ok=True)
    workers = default_workers() if workers is None else max(1, workers)
    done = 0
    if workers == 1 or total < SERIAL_BELOW:
        _init(worlds, str(root))
        for piece in pieces:
            if stop is not None and stop.is_set():
                break
            done += _render_piece(piece)
            progress(done, total)
        return done
    # "spawn": a fresh interpreter per worker is safe even when the caller runs threads (a server).
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, len(pieces)), initializer=_init,
                  initargs=(dict(worlds), str(root), nice)) as pool:
        results = pool.imap_unordered(_render_piece, pieces)
        for _ in pieces:
            while True:
                if stop is not None and stop.is_set():
                    return done  # leaving the block terminates the workers at once
                try:
                    n = results.next(timeout=0.2)  # wake up to look at ``stop`` while a piece renders
                    break
                except multiprocessing.TimeoutError:
                    continue
            done += n
            progress(done, total)
    return done
