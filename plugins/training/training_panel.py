"""The training plugin's viewer panel, the **Training** folder (docs/training.md "From the viewer"):
pick traversals loaded in the tab, a kind (``train_descriptor``, ``train_vae``,
``train_scene_classifier``, ``embed``) and its main parameters (``training_form.py``), submit it as a
server job, follow its progress bar with the current loss and the last log line, and open its
review page (``train_descriptor``: every evaluation is a review set) or its result files.

The job runs in the app's job runner (a worker process), never in the viewer: a thread of this tab
polls the record twice a second. Where the server lacks the ``train`` extra (PyTorch) or runs no
jobs, the folder says so and offers no form.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

from odoviz_server.errors import OdovizError
from odoviz_server.plugins.training.training_form import KINDS, MODEL_KINDS, TrainingForm
from odoviz_server.training import TRAIN_EXTRA
from odoviz_server.viewer.extensions import PanelContext, set_value

logger = logging.getLogger(__name__)

POLL_S = 0.5
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
#: The review page (the retrieval_review plugin's static page), which opens a job's review sets by id.
REVIEW_PAGE = "/plugins/retrieval_review/review.html"
REVIEW_URL = REVIEW_PAGE + "?job={id}"
#: A job's result listing (GET /api/jobs/{id}/result) and one of its files.
RESULT_URL = "/api/jobs/{id}/result"
FILE_URL = "/api/jobs/{id}/files/{name}"
#: Lines of the job's log shown under its status.
LOG_LINES = 3
READY = "Choose the traversals and parameters, then *Submit training job*."


def unavailable(context: PanelContext) -> str | None:
    """Why this server cannot train (no job runner, no training kinds, no ``train`` extra), or None."""
    if context.jobs is None:
        return "Training runs as server jobs, and this server runs no jobs."
    try:
        kinds = {k["name"]: k for k in context.jobs.kinds()}
    except Exception:  # a broken runner must not break the tab
        logger.exception("job runner: listing kinds failed")
        return "Training: the job runner could not list its kinds (see the server log)."
    missing = [name for name in KINDS if name not in kinds]
    if missing:
        return f"Training: this server has no job kind {', '.join(missing)}."
    if not all(kinds[name]["available"] for name in KINDS):
        return (f"Training needs PyTorch, the optional extra `odoviz-server[{TRAIN_EXTRA}]`, which this server "
                f"lacks. Install it (`pip install 'odoviz-server[{TRAIN_EXTRA}]'`) and restart the server.")
    return None


class TrainingPanel:
    """The Training folder of one tab (a ``ViewerPanel``)."""

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        self.job_id: str | None = None
        self.form: TrainingForm | None = None
        self._stop = threading.Event()
        gui = context.gui
        why = unavailable(context)
        with gui.add_folder("Training", expand_by_default=False):
            if why is not None:
                self.status = gui.add_markdown(why)
                return
            self.kind = gui.add_dropdown("Kind", KINDS, initial_value=KINDS[0], hint="what the job does")
            self.form = TrainingForm(context)
            self.submit_button = gui.add_button("Submit training job")
            self.bar = gui.add_progress_bar(0.0, visible=False)
            self.status = gui.add_markdown(READY)
            self.log = gui.add_markdown("", visible=False)
            self.links = gui.add_markdown("", visible=False)
            self.cancel_button = gui.add_button("Cancel job", visible=False)
        self.kind.on_update(lambda _: self._guarded(self.kind_changed))
        self.submit_button.on_click(lambda _: self._guarded(self.submit))
        self.cancel_button.on_click(lambda _: self._guarded(self.cancel))
        self.form.refresh_traversals()
        self.kind_changed()

    # -- actions ---------------------------------------------------------------------------------
    def kind_changed(self) -> None:
        """Show the chosen kind's widgets and offer the finished jobs it can take a model from."""
        form = self._form()
        kind = str(self.kind.value)
        form.show_for(kind)
        self.refresh_jobs()

    def refresh_jobs(self, chosen: str | None = None) -> None:
        """Offer the server's succeeded jobs of the kinds *Model job* takes (``chosen``: a job id)."""
        kind = str(self.kind.value)
        records: list[Any] = []
        for source in MODEL_KINDS.get(kind, ()):
            records += self._runner().list(status=("succeeded",), kind=source, limit=50)
        self._form().refresh_model_jobs(kind, records, chosen)

    def submit(self) -> str | None:
        """Submit the job and follow it; returns its id (None when refused: the status says why)."""
        if self.job_id is not None:
            self.status.content = f"Job `{self.job_id[:8]}` is running: wait for it or cancel it."
            return None
        kind = str(self.kind.value)
        try:
            params, inputs = self._form().submission(kind)
            record = self._runner().submit(kind, params, inputs)
        except OdovizError as e:
            self.status.content = f"Not started: {e.message}"
            return None
        self.job_id = record.id
        set_value(self.bar, 0.0)
        self.bar.visible = self.cancel_button.visible = True
        self.status.content = f"Job `{record.id[:8]}` ({kind}) queued."
        self.links.content, self.links.visible = links_markdown(kind, record.id, None), True
        threading.Thread(target=self._follow, args=(record.id,), name="odoviz-training-job", daemon=True).start()
        return str(record.id)

    def cancel(self) -> None:
        if self.job_id is not None:
            self._runner().cancel(self.job_id)
            self.status.content = f"Cancelling job `{self.job_id[:8]}` ..."

    # -- ViewerPanel -----------------------------------------------------------------------------
    def redraw(self) -> None:
        """Nothing drawn in the scene."""

    def layers_changed(self) -> None:
        if self.form is not None:
            self.form.refresh_traversals()

    def close(self) -> None:
        """Stop following (the job goes on: it belongs to the server, not to the tab)."""
        self._stop.set()

    # -- following a job -------------------------------------------------------------------------
    def show(self, record: Any) -> bool:
        """Show ``record``'s state in the folder; True once it is final."""
        set_value(self.bar, 100.0 * float(record.progress))
        self.log.content = log_markdown(record.log_tail)
        self.log.visible = bool(record.log_tail)
        if record.status not in FINAL:
            self.status.content = (f"Job `{record.id[:8]}` ({record.kind}) {record.status}: "
                                   f"{100 * record.progress:.0f} % — {record.message}")
            return False
        try:
            self.cancel_button.visible = False
            self.bar.visible = record.status == "succeeded"
            why = f": {record.error}" if record.error else ""
            self.status.content = f"Job `{record.id[:8]}` ({record.kind}) {record.status}{why}"
            self.links.content = links_markdown(record.kind, record.id, record)
            if record.status == "succeeded":
                self.refresh_jobs(chosen=record.id)
        finally:
            self.job_id = None  # last: whoever sees no running job also sees its final state
        return True

    def _follow(self, job_id: str) -> None:
        while not self._stop.wait(POLL_S):
            try:
                record = self._runner().get(job_id)
                if self.show(record):
                    return
            except Exception:
                logger.exception("training job %s: following it failed", job_id)
                return

    # -- internals -------------------------------------------------------------------------------
    def _runner(self) -> Any:
        assert self.context.jobs is not None  # the form exists only where there is a runner
        return self.context.jobs

    def _form(self) -> TrainingForm:
        assert self.form is not None  # the actions exist only with the form
        return self.form

    def _guarded(self, action: Callable[[], object]) -> None:
        """Run a GUI callback; a bug is logged and shown, never raised into viser."""
        try:
            action()
        except Exception:
            logger.exception("Training panel failed")
            self.status.content = "Training: internal error (see the server log)."


def links_markdown(kind: str, job_id: str, record: Any) -> str:
    """Where to look at a job: its review page (``train_descriptor``, from the start: the page shows a
    running job's evaluations so far), and its result files once it has succeeded."""
    out = []
    if kind == "train_descriptor":
        out.append(f"[Review page of job {job_id[:8]}]({REVIEW_URL.format(id=job_id)})")
    if record is not None and record.status == "succeeded":
        out.append(f"[Result files]({RESULT_URL.format(id=job_id)})")
        summary = record.summary or {}
        if kind == "embed":
            out.append(f"[{summary.get('file', 'descriptors.npz')}]"
                       f"({FILE_URL.format(id=job_id, name=summary.get('file', 'descriptors.npz'))}); "
                       "map with them: HTMap → Run HTMap → Descriptor *embed job*; review them: "
                       f"[review page]({REVIEW_PAGE}) form (b), query `job:{job_id}`, trajectory "
                       f"`{summary.get('trajectory', '')}`")
    return " · ".join(out)


def log_markdown(tail: list[str], lines: int = LOG_LINES) -> str:
    """The last ``lines`` log lines as a code block (loss and metrics per epoch)."""
    shown = [line.replace("`", "'") for line in tail[-lines:]]
    return "```\n" + "\n".join(shown) + "\n```" if shown else ""
