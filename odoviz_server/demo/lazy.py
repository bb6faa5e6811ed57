"""The demo's images after its text files: rendered in the background, any one of them at once on request.

``build.generate_text_first`` installs the demo with its text files only (about 1 s) and returns a
:class:`LazyImages`. :meth:`LazyImages.start` renders the images in worker processes (``pool.py``)
and, when all are there, rewrites ``demo.json`` as the eager build writes it; meanwhile it is
registered with ``io/pending.py``, so a reader that finds an image missing gets it rendered in its
own thread first (one frame, a few milliseconds, plus ~0.1 s per world and condition the first
time). Every frame's pixels depend only on its batch and index, and every file is written
atomically, so whichever of the two writes a frame, the bytes are the same and no reader sees half
a file.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from odoviz_server.demo import pool
from odoviz_server.demo.datasets import ImageBatch
from odoviz_server.demo.render import Renderer, write_image
from odoviz_server.demo.world import World
from odoviz_server.io import pending
from odoviz_server.io.atomic import write_atomic

log = logging.getLogger(__name__)
#: Niceness added to the background workers: the server answering the viewer comes first.
BACKGROUND_NICE = 10
#: Called with (images made, images in all) as the background rendering goes.
ImagesProgress = Callable[[int, int], None]


class LazyImages:
    """The images a demo root still lacks, and the means to make them.

    Args:
        root: the installed demo root.
        worlds: the worlds the batches name.
        batches: every image of the demo (files already there are skipped).
        marker: the ``demo.json`` to write once every image is there.
        workers: rendering processes (default: ``pool.default_workers()``).
    """

    def __init__(self, root: Path, worlds: Mapping[str, World], batches: Sequence[ImageBatch],
                 marker: dict[str, Any], workers: int | None = None) -> None:
        self.root = Path(root)
        self._real_root = self.root.resolve()
        self.worlds, self.batches, self.marker, self.workers = dict(worlds), list(batches), marker, workers
        self.total = sum(len(b.paths) for b in self.batches)
        self._frames = {rel: (b, i) for b in self.batches for i, rel in enumerate(b.paths)}
        self._renderers: dict[tuple[str, object, str], Renderer] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.finished = threading.Event()
        self.made_on_request = 0
        self._thread: threading.Thread | None = None

    # -- FileMaker (io/pending.py) ------------------------------------------------------------------
    def make(self, path: Path) -> bool:
        """Render the demo image at ``path`` now if it is missing; returns whether it is a demo image."""
        try:
            rel = Path(path).resolve().relative_to(self._real_root).as_posix()
        except (ValueError, OSError):
            return False
        frame = self._frames.get(rel)
        if frame is None:
            return False
        target = self.root / rel
        if target.is_file():
            return True
        batch, i = frame
        key = (batch.world, batch.camera, batch.condition.name)
        with self._lock:  # one Renderer per world and condition; building it twice would only waste time
            renderer = self._renderers.get(key)
            if renderer is None:
                renderer = self._renderers[key] = Renderer(self.worlds[batch.world], batch.camera, batch.condition)
        image = renderer.render(batch.xy_m[i], float(batch.heading_rad[i]), [batch.seed, batch.offset + i])
        target.parent.mkdir(parents=True, exist_ok=True)
        write_image(target, image, batch.encoding)
        self.made_on_request += 1
        return True

    # -- background --------------------------------------------------------------------------------
    def start(self, progress: ImagesProgress | None = None) -> threading.Thread:
        """Register with ``io/pending.py`` and render every missing image in a background thread
        (driving worker processes); the marker says ``"images": true`` when it is done."""
        pending.register(self)
        self._thread = threading.Thread(target=self._run, args=(progress,), name="demo-images", daemon=True)
        self._thread.start()
        return self._thread

    def run(self, progress: ImagesProgress | None = None) -> None:
        """Render every missing image in this thread and finish the marker (what :meth:`start` runs)."""
        pending.register(self)
        self._run(progress)

    def wait(self, timeout: float | None = None) -> bool:
        """Block until every image is there; returns whether it is."""
        return self.finished.wait(timeout)

    def stop(self) -> None:
        """Stop rendering (the server is shutting down); what is written stays, the next start goes on."""
        self._stop.set()
        pending.unregister(self)
        if self._thread is not None:
            self._thread.join(timeout=5)  # the workers are terminated within ~0.2 s of the flag

    def _run(self, progress: ImagesProgress | None) -> None:
        report = progress or (lambda done, total: None)
        try:
            done = pool.render_all(self.root, self.worlds, self.batches, report, self.workers, stop=self._stop,
                                   nice=BACKGROUND_NICE)
            if self._stop.is_set():
                return
            marker = {**self.marker, "images": True,
                      "contents": {**self.marker["contents"], "images_written": done}}
            marker.pop("images_pending", None)
            write_atomic(self.root / "demo.json", (json.dumps(marker, indent=2, sort_keys=True) + "\n").encode())
            self.finished.set()
        except Exception:  # a failed background render must not take the server down; requests still render
            log.exception("demo images: background rendering failed; images are still made on request")
        finally:
            if self.finished.is_set():
                pending.unregister(self)
