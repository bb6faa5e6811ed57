"""``odoviz serve`` without ``--data``: the demo's text files first, the server at once, the images after.

The first start used to build the whole demo (21,276 files, tens of seconds on two cores) before
the server answered, printing nothing to a log. Now the text files are written first (about 1 s,
with progress), the server starts, the images are rendered in the background (progress lines on
stderr, every tenth) and any image asked for meanwhile is rendered on request (demo/lazy.py). The
viewer opens on the demo's first view (``demo.FIRST_VIEW``: the three RobotCar traversals).
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from odoviz_server.cli.common import ProgressBar


class DemoServing:
    """The demo a server is about to serve: its settings, and the images still to make.

    Args:
        settings: the server's settings; ``data_root`` is replaced by the demo folder.
        stream: where progress goes (stderr).
    """

    def __init__(self, settings: Any, stream: TextIO = sys.stderr) -> None:
        from odoviz_server.demo import default_demo_dir, generate_text_first

        self.stream = stream
        bar = ProgressBar("demo data", stream, lines=True)
        root = default_demo_dir(settings)
        self.images = generate_text_first(root, bar)
        bar.done(f"text files ready at {root}" if self.images is not None else f"ready at {root}")
        self.settings = settings.model_copy(update={"data_root": root})

    def attach(self, app: Any) -> None:
        """Show the demo's first view in new viewer tabs and start the images (stopped at shutdown)."""
        from odoviz_server.demo import FIRST_VIEW

        app.state.viewer.set_first_view(FIRST_VIEW)  # the hub (an edge of its own: not imported here)
        if self.images is None:
            return
        print(f"demo images: rendering {self.images.total:,} in the background; any image asked for "
              "meanwhile is made at once", file=self.stream)
        self.images.start(ImagesLog(self.stream))
        app.state.on_shutdown.append(self.images.stop)


class ImagesLog:
    """Progress of the background images as plain lines (one per tenth; they interleave with the
    server's own output, so no bar)."""

    def __init__(self, stream: TextIO) -> None:
        self.stream, self.started, self._tenth = stream, time.perf_counter(), 0

    def __call__(self, done: int, total: int) -> None:
        tenth = 10 * done // max(total, 1)
        if tenth <= self._tenth and done < total:
            return
        self._tenth = tenth
        elapsed = time.perf_counter() - self.started
        last = " (all there)" if done >= total else ""
        self.stream.write(f"demo images: {done:,} of {total:,} made in {elapsed:.0f} s{last}\n")
        self.stream.flush()
