"""The **Run HTMap** sub-folder of the HTMap plugin's viewer folder (``panel.py``): submit an
``htmap`` job (``job_kind.py``) on the active trajectory's sampled images, watch its progress bar,
cancel it.

The job runs in the app's job runner (a worker process), never in the viewer; a thread of this tab
polls its record twice a second for the bar and, when it has finished, calls ``on_done(record)``
(the HTMap folder then offers the result and shows it on the trajectory).

*Descriptor* ``embed job`` maps with the descriptors of a finished ``embed`` job of this server
(the training plugin's, e.g. from the viewer's Training folder): the job is named by id
(``descriptors_job``) and sampled as the embed job sampled, so every image has its descriptor.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.viewer.extensions import PanelContext, set_value

if TYPE_CHECKING:
    from odoviz_server.jobs import JobRunner

logger = logging.getLogger(__name__)

KIND = "htmap"
POLL_S = 0.5
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
EMBED = "embed job"
DESCRIPTORS = ("phog", "precomputed", EMBED)
NONE = "(none)"


def offers_htmap(context: PanelContext) -> bool:
    """Whether this app's job runner has the ``htmap`` kind."""
    if context.jobs is None:
        return False
    try:
        return any(k["name"] == KIND for k in context.jobs.kinds())
    except Exception:  # a broken runner must not break the tab
        logger.exception("job runner: listing kinds failed")
        return False


class HTMapRun:
    """Widgets and polling of one tab's HTMap jobs.

    Args:
        context: the tab's panel context (``context.jobs`` must offer ``htmap``).
        ground_truth: called for the HTMap folder's *Ground truth* text (data-root path or "").
        on_done: called with the finished job's record (from the polling thread).
    """

    def __init__(self, context: PanelContext, ground_truth: Callable[[], str],
                 on_done: Callable[[Any], None]) -> None:
        self.context, self.ground_truth, self.on_done = context, ground_truth, on_done
        self.job_id: str | None = None
        self.warning = ""
        self._stop = threading.Event()
        gui = context.gui
        with gui.add_folder("Run HTMap", expand_by_default=False):
            self.descriptor = gui.add_dropdown("Descriptor", DESCRIPTORS, initial_value="phog",
                                               hint="PHOG of each image, or precomputed descriptors from a file")
            self.descriptor_file = gui.add_text("Descriptor file", initial_value="",
                                                hint="data-root .npy/.npz keyed by image (precomputed only)")
            self.embed_job = gui.add_dropdown("Embed job", (NONE,), initial_value=NONE,
                                              hint="a finished embed job of the active trajectory (embed job only)")
            self.verification = gui.add_checkbox("Verification", initial_value=True,
                                                 hint="geometric verification (FAST + ORB, RANSAC)")
            self.t_inliers = gui.add_number("t_inliers", initial_value=45, min=0, step=1,
                                            hint="a loop needs more inliers than this")
            self.disc_recent = gui.add_number("disc_recent", initial_value=300, min=1, step=1,
                                              hint="the most recent images kept out of the loop search")
            self.t_nn = gui.add_number("t_nn", initial_value=0.2, min=0.0, step=0.05,
                                       hint="a new location starts when the image is farther than this "
                                            "from the current one's descriptor")
            self.run_button = gui.add_button("Run on active trajectory")
            self.bar = gui.add_progress_bar(0.0, visible=False)
            self.status = gui.add_markdown("Runs HTMap as a server job on the active trajectory's sampled images.")
            self.cancel_button = gui.add_button("Cancel job", visible=False)
        self._embed_jobs: dict[str, Any] = {}  # Embed job label -> finished embed job record
        self.descriptor.on_update(lambda _: self._guarded(self.refresh_embed_jobs))
        self.run_button.on_click(lambda _: self._guarded(self.run))
        self.cancel_button.on_click(lambda _: self._guarded(self.cancel))

    def submission(self) -> tuple[dict[str, Any], dict[str, str]]:
        """(params, inputs) of a job on the active trajectory at its current sampling.

        Raises:
            ConfError: nothing is loaded, a precomputed descriptor without its file, or an embed job
                descriptor without a finished embed job of the active trajectory.
        """
        with self.context.lock:
            layers = self.context.layers()
            if not layers:
                raise ConfError("load a trajectory first")
            layer = layers[0]
            path = str(layer.loaded.summary.get("path", layer.loaded.path))
            every_m, every_deg, n_images = layer.every_m, layer.every_deg, len(layer.sampled)
            parser = layer.loaded.parser.name
        params: dict[str, Any] = {
            "parser": parser, "every_m": every_m, "every_deg": every_deg,
            "descriptor": self.descriptor.value, "verification": bool(self.verification.value),
            "htmap": {"t_inliers": whole(self.t_inliers.value), "disc_recent": whole(self.disc_recent.value),
                      "t_nn": float(self.t_nn.value)}}
        inputs = {"trajectory": path}
        if self.descriptor.value == EMBED:
            params.update(self._embed_params(path))
            n_images = int(self._embed_jobs[str(self.embed_job.value)].summary.get("count", n_images))
        elif self.descriptor.value == "precomputed":
            if not self.descriptor_file.value.strip():
                raise ConfError("descriptor 'precomputed' needs a Descriptor file")
            inputs["descriptors"] = self.descriptor_file.value.strip()
        if self.ground_truth().strip():
            inputs["ground_truth"] = self.ground_truth().strip()
        self.warning = too_short(n_images, whole(self.disc_recent.value))
        return params, inputs

    def refresh_embed_jobs(self, chosen: str | None = None) -> None:
        """Offer the server's succeeded ``embed`` jobs in *Embed job* (``chosen``: a job id to pick)."""
        records = runner_of(self.context).list(status=("succeeded",), kind="embed", limit=50)
        self._embed_jobs = {embed_label(r): r for r in records}
        options = tuple(self._embed_jobs) or (NONE,)
        self.embed_job.options = options
        pick = next((label for label, r in self._embed_jobs.items() if r.id == chosen), None)
        if pick is not None:
            set_value(self.embed_job, pick)
        elif self.embed_job.value not in options:
            set_value(self.embed_job, options[0])

    def _embed_params(self, path: str) -> dict[str, Any]:
        """``descriptors_job`` and the embed job's sampling; ConfError when none is chosen or it
        embedded another trajectory."""
        record = self._embed_jobs.get(str(self.embed_job.value))
        if record is None:
            raise ConfError("descriptor 'embed job' needs a finished embed job (the Training folder makes one)")
        summary = record.summary or {}
        if summary.get("trajectory") != path:
            raise ConfError(f"embed job {record.id[:8]} embedded {summary.get('trajectory')!r}, not the active "
                            f"trajectory {path!r}")
        if summary.get("every_m") is None:
            raise ConfError(f"embed job {record.id[:8]} embedded every pose (all_poses); HTMap maps sampled poses")
        return {"descriptor": "precomputed", "descriptors_job": record.id, "every_m": summary["every_m"],
                "every_deg": summary.get("every_deg")}

    def run(self) -> str | None:
        """Submit the job and start following it; returns its id (None when refused, said why)."""
        if self.job_id is not None:
            self.status.content = f"A job is running (`{self.job_id[:8]}`): wait for it or cancel it."
            return None
        try:
            params, inputs = self.submission()
            record = runner_of(self.context).submit(KIND, params, inputs)
        except OdovizError as e:
            self.status.content = f"Not started: {e.message}"
            return None
        self.job_id = record.id
        set_value(self.bar, 0.0)
        self.bar.visible, self.cancel_button.visible = True, True
        self.status.content = f"Job `{record.id[:8]}` queued.{self.warning}"
        threading.Thread(target=self._follow, args=(record.id,), name="odoviz-htmap-job", daemon=True).start()
        return str(record.id)

    def cancel(self) -> None:
        if self.job_id is not None:
            runner_of(self.context).cancel(self.job_id)
            self.status.content = f"Cancelling job `{self.job_id[:8]}` ..."

    def close(self) -> None:
        """Stop following (the job itself goes on: it belongs to the server, not to the tab)."""
        self._stop.set()

    def _follow(self, job_id: str) -> None:
        while not self._stop.wait(POLL_S):
            try:
                record = runner_of(self.context).get(job_id)
            except Exception:
                logger.exception("job %s: reading its record failed", job_id)
                return
            set_value(self.bar, 100.0 * float(record.progress))
            if record.status not in FINAL:
                self.status.content = f"Job `{job_id[:8]}` {record.status}: {100 * record.progress:.0f} % " \
                                      f"— {record.message}"
                continue
            self.cancel_button.visible = False
            self.bar.visible = record.status == "succeeded"
            why = f": {record.error}" if record.error else ""
            self.status.content = f"Job `{job_id[:8]}` {record.status}{why}"
            try:
                self.on_done(record)
            finally:
                self.job_id = None  # last: whoever sees no running job also sees its final state
            return

    def _guarded(self, action: Callable[[], object]) -> None:
        try:
            action()
        except Exception:
            logger.exception("Run HTMap failed")
            self.status.content = "Run HTMap: internal error (see the server log)."


def embed_label(record: Any) -> str:
    """How a finished embed job is offered in *Embed job*."""
    summary = record.summary or {}
    return (f"embed {record.id[:8]} · {summary.get('trajectory', '?')} · {summary.get('count', '?')} × "
            f"{summary.get('dim', '?')}-d")


def too_short(n_images: int, disc_recent: int) -> str:
    """A note when no loop can be found: HTMap never searches the last ``disc_recent`` images."""
    if n_images > disc_recent:
        return ""
    return (f" Note: only {n_images} sampled images, not more than disc_recent {disc_recent}: no image can "
            "close a loop; lower disc_recent (e.g. 20 on the demo).")


def runner_of(context: PanelContext) -> JobRunner:
    """The tab's job runner; ConfError where the server runs no jobs (the folders offer job actions
    only where :func:`offers_htmap` found one)."""
    if context.jobs is None:
        raise ConfError("this server runs no jobs")
    return context.jobs


def whole(value: float) -> int:
    """A GUI number as an int (viser numbers arrive as floats); -1 for a non-finite one."""
    return int(round(value)) if math.isfinite(value) else -1
