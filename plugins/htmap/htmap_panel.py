"""The HTMap plugin's viewer panel, the **HTMap** folder: an HTMap result on the active trajectory's
sampled poses, coloured by location, with its loop closures as red segments.

Image i of a result is sampled pose i (docs/htmap.md, "Result files"), so the locations are drawn as one point cloud
at ``layer.positions[layer.sampled]`` (a bit larger than the trajectory's points, so they sit on
top) and each loop as a segment between its two sampled poses. Time on z and offsets move both
(:meth:`HTMapPanel.redraw`); removing the layer, or resampling it to another count, clears them.
The maths and the file reading are ``odoviz_server.htmap`` (through ``htmap/overlay_service.py``, as the API
uses them); errors go to the folder's markdown, never into viser.

*Source* picks where the result comes from: the *Results folder* of the data root, or a finished
``htmap`` job of this server (its result folder); a job's result is shown on the trajectory it was
computed for, loaded and sampled as the job sampled it when needed. Where the server offers the
``htmap`` job kind, the *Run HTMap* sub-folder (``run_folder.py``) starts such jobs, with PHOG, a
descriptor file, or the descriptors of a finished ``embed`` job (the training plugin's).
"""

from __future__ import annotations

import logging
from typing import Any

import cv2
import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.htmap.evaluate import DEFAULT_MARGIN, DEFAULT_T_CI
from odoviz_server.htmap.overlay import LOOP_RGB
from odoviz_server.htmap.overlay_service import (
    OverlayAnswer,
    compute_overlay,
    discover_folders,
    list_sets,
    overlay_at,
    resolve_folder,
)
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.model.thresholds import threshold_from_json
from odoviz_server.paths import error_body, resolve_in_root
from odoviz_server.plugins.htmap.run_folder import HTMapRun, offers_htmap, runner_of, whole
from odoviz_server.viewer.extensions import PanelContext, TrajectoryLayer, set_value

logger = logging.getLogger(__name__)

#: Scene nodes of this plugin (``/plugins/<plugin name>/...``, docs/plugins.md).
NODE = "/plugins/htmap"
NONE = "(none)"
FOLDER = "(results folder)"
#: The location points are this much larger than the trajectory's points.
POINT_SCALE = 1.8
#: Pixel size of the histogram picture of images per location.
HIST_SIZE = (110, 300)
READY = "Choose a results folder and press *Show on active trajectory*."


class HTMapPanel:
    """The HTMap folder of one tab (a ``ViewerPanel``)."""

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        gui = context.gui
        #: What is drawn: (layer, answer); None when nothing is.
        self.shown: tuple[TrajectoryLayer, OverlayAnswer] | None = None
        self._cloud: Any = None
        self._lines: Any = None
        first = _first_folder(context)
        self._jobs: dict[str, Any] = {}  # Source label -> finished job record
        self.run: HTMapRun | None = None
        with gui.add_folder("HTMap"):
            self.source = gui.add_dropdown("Source", (FOLDER,), initial_value=FOLDER,
                                           hint="the results folder below, or a finished HTMap job")
            self.folder = gui.add_text("Results folder", initial_value=first,
                                       hint="data-root folder holding htmap_img2loc_N.txt")
            self.result = gui.add_dropdown("Result", options=(NONE,), initial_value=NONE,
                                           hint="inliers N of htmap_<kind>_N.txt")
            self.ground_truth = gui.add_text("Ground truth", initial_value="",
                                             hint="optional data-root path of a loops_*.csv or groundtruth_*.mat")
            self.margin = gui.add_number("Margin", initial_value=DEFAULT_MARGIN, min=0, step=1,
                                         hint="evaluation margin m (docs/htmap.md, Evaluation)")
            self.t_ci = gui.add_number("t_ci", initial_value=DEFAULT_T_CI, min=1, step=1,
                                       hint="continuity: share of locations with fewer than t_ci images")
            self.show_button = gui.add_button("Show on active trajectory")
            self.clear_button = gui.add_button("Clear")
            self.status = gui.add_markdown(READY)
            self.histogram = gui.add_image(histogram_image([]), label="Images per location", visible=False)
            if offers_htmap(context):
                self.run = HTMapRun(context, lambda: str(self.ground_truth.value), self._job_done)
        self.source.on_update(lambda _: self._guarded(self.refresh_results))
        self.folder.on_update(lambda _: self._guarded(self.refresh_results))
        self.show_button.on_click(lambda _: self._guarded(self.show))
        self.clear_button.on_click(lambda _: self._guarded(lambda: self.clear(READY)))
        self.refresh_jobs()
        self.refresh_results()

    # -- actions ---------------------------------------------------------------------------------
    def refresh_jobs(self, chosen: str | None = None) -> None:
        """Offer the server's finished ``htmap`` jobs in *Source* (``chosen``: a job id to pick), and
        its finished ``embed`` jobs in *Run HTMap*'s *Embed job* (descriptors to map with)."""
        if self.run is not None:
            self.run.refresh_embed_jobs()
        jobs = self.context.jobs
        records = [] if jobs is None else jobs.list(status=("succeeded",), kind="htmap", limit=50)
        self._jobs = {job_label(r): r for r in records}
        options = (FOLDER, *self._jobs)
        self.source.options = options
        pick = next((label for label, r in self._jobs.items() if r.id == chosen), None)
        if pick is not None:
            set_value(self.source, pick)
        elif self.source.value not in options:
            set_value(self.source, FOLDER)

    def refresh_results(self) -> None:
        """Offer the inliers N of the source's loadable result sets in *Result*."""
        options: tuple[str, ...] = (NONE,)
        try:
            folder = self._folder()
            # A job's result folder lies in the state folder: confined to itself (the default), a
            # results folder to the data root (its files may link elsewhere inside it).
            job = self._jobs.get(str(self.source.value))
            files = None if job is not None else ConfinedFiles(self.context.data_root)
            if folder is not None:
                options = tuple(str(s["inliers"]) for s in list_sets(folder, files) if s["loadable"]) or (NONE,)
        except OdovizError as e:
            self.status.content = f"HTMap: {self._message(e)}"
        self.result.options = options
        if self.result.value not in options:
            set_value(self.result, options[0])

    def show(self) -> OverlayAnswer | None:
        """Overlay the chosen result on the active trajectory (for a job: on its own trajectory,
        loaded and sampled as the job did); errors go to the markdown."""
        job = self._jobs.get(str(self.source.value))
        if job is not None and not self._prepare_job_trajectory(job):
            return None
        with self.context.lock:
            layers = self.context.layers()
            layer = layers[0] if layers else None
            sampled = None if layer is None else layer.sampled.copy()
        if layer is None or sampled is None:
            self.status.content = "HTMap: load a trajectory first."
            return None
        try:
            answer = self._compute(sampled)
        except OdovizError as e:
            self.clear(f"HTMap: {self._message(e)}")
            return None
        with self.context.lock:
            if layer not in self.context.layers() or not np.array_equal(layer.sampled, sampled):
                self.status.content = "HTMap: the trajectory changed while the result was read; press Show again."
                return None
            self.shown = (layer, answer)
            self._remove()  # a new answer: new colours, even at the same pose count
            self.redraw()
            self.status.content = stats_markdown(answer, layer.label)
            self._show_histogram(answer.stats["histogram"]["counts"])
        return answer

    def clear(self, message: str) -> None:
        """Remove the overlay's nodes and show ``message``."""
        with self.context.lock:
            self.shown = None
            self._remove()
            self.status.content = message
            self.histogram.visible = False

    # -- ViewerPanel -----------------------------------------------------------------------------
    def redraw(self) -> None:
        """Draw (or move) the location points and loop segments at the layer's scene positions."""
        if self.shown is None:
            return
        layer, answer = self.shown
        points = layer.positions[answer.sample_index]
        segments = layer.positions[answer.overlay.segment_poses] if answer.overlay.segment_poses is not None \
            else np.zeros((0, 2, 3), np.float32)
        size = layer.point_size * POINT_SCALE
        if self._cloud is not None and len(self._cloud.points) == len(points):
            self._cloud.points = points
            self._cloud.point_size = size
        else:
            self._remove()
            self._cloud = self.context.scene.add_point_cloud(
                f"{NODE}/locations", points=points, colors=answer.overlay.colours_rgb, point_size=size,
                point_shape="circle", precision="float32")
        if self._lines is not None and len(self._lines.points) == len(segments):
            self._lines.points = segments.astype(np.float32)
        elif len(segments):
            self._lines = self.context.scene.add_line_segments(
                f"{NODE}/loops", points=segments.astype(np.float32), colors=LOOP_RGB, thickness=3.0,
                thickness_units="screen")

    def layers_changed(self) -> None:
        """Clear when the overlaid trajectory was removed or resampled to another pose count; follow
        a resampling that keeps the count."""
        if self.shown is None:
            return
        layer, answer = self.shown
        if layer not in self.context.layers():
            self.clear(f"HTMap: cleared, `{layer.label}` was removed.")
            return
        if np.array_equal(layer.sampled, answer.sample_index):
            return
        n = answer.result.n_images
        if len(layer.sampled) != n:
            self.clear(f"HTMap: cleared, `{layer.label}` was resampled to {len(layer.sampled)} poses but the "
                       f"result has {n} images (resample at the sampling it was computed with, e.g. the "
                       "parser's defaults, and press Show again).")
            return
        self.shown = None
        self._remove()
        self.show()

    def close(self) -> None:
        """Stop following a running job (the job goes on); the scene nodes go with the client."""
        self.shown = None
        if self.run is not None:
            self.run.close()

    # -- internals -------------------------------------------------------------------------------
    def _folder(self) -> Any:
        """The chosen source's result folder (None when no folder is typed)."""
        job = self._jobs.get(str(self.source.value))
        if job is not None:
            return runner_of(self.context).result_dir(job.id)
        typed = self.folder.value.strip()
        return resolve_folder(self.context.data_root, typed) if typed else None

    def _job_done(self, record: Any) -> None:
        """A job of this tab finished: offer it, and show it when it succeeded."""
        if record.status != "succeeded":
            return
        with self.context.lock:
            self.refresh_jobs(chosen=record.id)
            self.refresh_results()
        self.show()

    def _prepare_job_trajectory(self, job: Any) -> bool:
        """Make the job's trajectory the active one, sampled as the job sampled it (loading it if
        this tab has not); False (said why) when it cannot be."""
        summary = job.summary or {}
        path, parser = summary.get("trajectory"), summary.get("parser")
        every_m, every_deg = summary.get("every_m"), summary.get("every_deg")
        if not isinstance(path, str) or not isinstance(every_m, int | float):
            self.status.content = "HTMap: this job's summary does not name its trajectory and sampling."
            return False
        with self.context.lock:
            layer = next((la for la in self.context.layers()
                          if str(la.loaded.summary.get("path", la.loaded.path)) == path), None)
        if layer is None:
            layer = self.context.load(path, parser)
            if layer is None:
                self.status.content = f"HTMap: the job's trajectory `{path}` did not load."
                return False
        self.context.activate(layer.label)
        self.context.resample(float(every_m), threshold_from_json(every_deg))
        return True

    def _compute(self, sampled: np.ndarray) -> OverlayAnswer:
        value = self.result.value
        inliers = None if value == NONE else int(value)
        job = self._jobs.get(str(self.source.value))
        if job is not None:
            gt_name = self.ground_truth.value.strip() or job.inputs.get("ground_truth") or ""
            gt = (gt_name, resolve_in_root(self.context.data_root, gt_name)) if gt_name else None
            return overlay_at(self.context.memo, runner_of(self.context).result_dir(job.id), inliers, sampled,
                              t_ci=whole(self.t_ci.value), ground_truth=gt, margin=whole(self.margin.value))
        return compute_overlay(self.context.memo, self.context.data_root, self.folder.value.strip(), inliers,
                               sampled, t_ci=whole(self.t_ci.value), ground_truth=self.ground_truth.value.strip()
                               or None, margin=whole(self.margin.value))

    def _show_histogram(self, counts: list[int]) -> None:
        self.histogram.image = histogram_image(counts)
        self.histogram.visible = True

    def _message(self, error: OdovizError) -> str:
        return str(error_body(error, self.context.data_root)["message"])

    def _remove(self) -> None:
        for handle in (self._cloud, self._lines):
            if handle is not None:
                handle.remove()
        self._cloud = self._lines = None

    def _guarded(self, action: Any) -> None:
        """Run a GUI callback; a bug is logged and shown, never raised into viser."""
        try:
            action()
        except Exception:
            logger.exception("HTMap panel failed")
            self.status.content = "HTMap: internal error (see the server log)."


def job_label(record: Any) -> str:
    """How a finished job is offered in *Source*."""
    summary = record.summary or {}
    return f"job {record.id[:8]} · {summary.get('trajectory', '?')} · {summary.get('n_images', '?')} images"


def _first_folder(context: PanelContext) -> str:
    try:
        found, _ = discover_folders(context.data_root)
    except OdovizError:
        return ""
    return found[0] if found else ""


def stats_markdown(answer: OverlayAnswer, label: str) -> str:
    """The statistics (and the evaluation, when there is one) as a GFM table."""
    stats, ev = answer.stats, answer.evaluation
    cont = "—" if stats["continuity"] is None else f"{stats['continuity']:.3f}"
    sizes = np.asarray(stats["images_per_location"])
    rows = [("Poses (images)", f"{stats['n_images']}"), ("Locations", f"{stats['n_locations']}"),
            ("Loops", f"{stats['loop_count']}"), (f"Continuity (t_ci {stats['t_ci']})", f"{cont} (lower is better)"),
            ("Images per location", f"median {np.median(sizes):g}, max {sizes.max()}" if sizes.size else "—")]
    if ev is not None:
        rows += [(f"Precision (m {ev['margin']})", _pct(ev["precision"])), ("Recall", _pct(ev["recall"])),
                 ("Recall @ 100 % P", f"{_pct(ev['recall_at_100_precision'])} over {len(ev['sweep']['runs'])} "
                  "run(s)"), ("TP / FP / TN / FN", f"{ev['tp']} / {ev['fp']} / {ev['tn']} / {ev['fn']}")]
    table = "\n".join(f"| {k} | {v} |" for k, v in rows)
    return f"**Inliers {answer.result.inliers}** on `{label}`\n\n| | |\n|---|---|\n{table}"


def _pct(x: float | None) -> str:
    return "—" if x is None else f"{100 * x:.1f} %"


def histogram_image(counts: list[int], size: tuple[int, int] = HIST_SIZE) -> np.ndarray:
    """(H, W, 3) uint8 bar chart of ``counts`` (one bar per bin, grey on white), drawn with OpenCV."""
    h, w = size
    image = np.full((h, w, 3), 255, np.uint8)
    if not counts or max(counts) == 0:
        return image
    top, width = max(counts), w / len(counts)
    for k, c in enumerate(counts):
        bar = int(round((h - 4) * c / top))
        cv2.rectangle(image, (int(k * width) + 1, h - 1 - bar), (max(int((k + 1) * width) - 1, int(k * width) + 1),
                                                                  h - 1), (90, 90, 90), thickness=-1)
    return image
