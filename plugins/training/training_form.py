"""The widgets of the viewer's **Training** folder that say what to train (``training_panel.py``):
traversals of the tab, the kind's main parameters, and the submission they make.

Which widget a kind uses is :data:`USES`; the others are hidden while that kind is chosen. Every
value goes to the job runner as the kind's parameters, so the kind's own validation (pydantic, at
submission) judges them, and *Extra params* (a JSON object) reaches any parameter the folder has
no widget for (e.g. ``{"tiny_width": 4}``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

from odoviz_server.errors import ConfError
from odoviz_server.plugins.training.descriptor_jobs import MAX_OTHERS
from odoviz_server.plugins.training.scene_jobs import MAX_TRAVERSALS
from odoviz_server.viewer.extensions import PanelContext, TrajectoryLayer, set_value

KINDS = ("train_descriptor", "train_vae", "train_scene_classifier", "embed")
#: The kinds whose finished jobs *Model job* offers, for each kind that takes one.
MODEL_KINDS = {"embed": ("train_descriptor", "train_vae"), "train_scene_classifier": ("train_vae",)}
#: The widgets (attribute names of :class:`TrainingForm`) each kind uses.
USES = {
    "train_descriptor": ("reference", "others", "epochs", "batches", "backbone", "embedding", "loss", "width",
                         "height", "device", "extra"),
    "train_vae": ("reference", "others", "epochs", "variant", "embedding", "vae_size", "device", "extra"),
    "train_scene_classifier": ("labels", "model_job", "epochs", "device", "extra"),
    "embed": ("reference", "model_job", "device", "extra"),
}
NONE = "(none)"


class TrainingForm:
    """The parameter widgets, added to the GUI folder open when it is built.

    Args:
        context: the tab's panel context (its layers are the traversals offered).
    """

    def __init__(self, context: PanelContext) -> None:
        self.context = context
        gui = context.gui
        self._job_ids: dict[str, str] = {}  # Model job label -> job id
        self.reference = gui.add_dropdown("Reference", (NONE,), initial_value=NONE,
                                          hint="the reference traversal (embed: the trajectory to embed)")
        self.others_folder = gui.add_folder("Other traversals")
        self._checks: dict[str, Any] = {}  # layer label -> checkbox
        self.labels = gui.add_text("Labels CSV", initial_value="", hint="data-root CSV of image,class rows")
        self.model_job = gui.add_dropdown("Model job", (NONE,), initial_value=NONE,
                                          hint="a finished training job whose model to use")
        self.epochs = gui.add_number("Epochs", initial_value=10, min=1, step=1, hint="epochs to train")
        self.batches = gui.add_number("Batches per epoch", initial_value=0, min=0, step=1,
                                      hint="cap on batches per epoch (0: no cap)")
        self.backbone = gui.add_dropdown("Backbone", ("resnet18", "resnet50", "tiny"), initial_value="resnet18",
                                         hint="resnet50 (thesis), resnet18 (CPU), tiny (tests)")
        self.variant = gui.add_dropdown("VAE variant", ("dip_i", "dip_ii", "vae"), initial_value="dip_i",
                                        hint="DIP-VAE I / II, or the plain VAE baseline")
        self.embedding = gui.add_number("Embedding size", initial_value=128, min=2, step=1,
                                        hint="descriptor size D (the VAE: its latent size)")
        self.loss = gui.add_dropdown("Loss", ("custom", "batch_all", "batch_hard"), initial_value="custom",
                                     hint="custom (Eq. 4.9), batch-all (4.7), batch-hard (4.8)")
        self.width = gui.add_number("Image width", initial_value=240, min=16, step=1, hint="network input, pixels")
        self.height = gui.add_number("Image height", initial_value=135, min=16, step=1, hint="network input, pixels")
        self.vae_size = gui.add_dropdown("VAE input", ("64", "128"), initial_value="64", hint="side S, pixels")
        self.device = gui.add_dropdown("Device", ("auto", "cpu", "cuda"), initial_value="auto",
                                       hint="auto: the GPU when the server has one")
        self.extra = gui.add_text("Extra params", initial_value="",
                                  hint='JSON object merged into the parameters, e.g. {"tiny_width": 4}')
        self.reference.on_update(lambda _: self.refresh_traversals())

    # -- traversals --------------------------------------------------------------------------------
    def refresh_traversals(self) -> None:
        """Offer the tab's loaded trajectories: one as *Reference* (at first the active one), the others
        as checkboxes (new ones checked), keeping what the user chose where it is still loaded."""
        with self.context.lock:
            layers = self.context.layers()  # the active one first
            labels = [layer.label for layer in sorted(layers, key=lambda layer: layer.slot)]  # the tab's order
        options = tuple(labels) or (NONE,)
        if tuple(self.reference.options) != options:
            self.reference.options = options
        if self.reference.value not in options:
            set_value(self.reference, layers[0].label if layers else NONE)
        wanted = [label for label in labels if label != self.reference.value]
        if list(self._checks) == wanted:
            return
        kept = {label: bool(box.value) for label, box in self._checks.items()}
        for box in self._checks.values():
            box.remove()
        with self.others_folder:
            self._checks = {label: self.context.gui.add_checkbox(label, initial_value=kept.get(label, True),
                                                                 hint="train on this traversal too")
                            for label in wanted}

    def chosen_others(self) -> list[str]:
        """Labels of the checked other traversals, in the tab's order."""
        return [label for label, box in self._checks.items() if box.value]

    def check(self, label: str, on: bool) -> None:
        """Check or uncheck the other traversal ``label`` (what a click does)."""
        set_value(self._checks[label], on)

    # -- jobs --------------------------------------------------------------------------------------
    def refresh_model_jobs(self, kind: str, records: Iterable[Any], chosen: str | None = None) -> None:
        """Offer the finished jobs ``records`` in *Model job* (``chosen``: a job id to pick)."""
        self._job_ids = {job_label(r): r.id for r in records if r.kind in MODEL_KINDS.get(kind, ())}
        options = tuple(self._job_ids) or (NONE,)
        self.model_job.options = options
        pick = next((label for label, job_id in self._job_ids.items() if job_id == chosen), None)
        if pick is not None:
            set_value(self.model_job, pick)
        elif self.model_job.value not in options:
            set_value(self.model_job, options[0])

    def show_for(self, kind: str) -> None:
        """Show the widgets ``kind`` uses, hide the others."""
        for name in {n for names in USES.values() for n in names}:
            widget = self.others_folder if name == "others" else getattr(self, name)
            widget.visible = name in USES[kind]

    # -- the submission ----------------------------------------------------------------------------
    def submission(self, kind: str) -> tuple[dict[str, Any], dict[str, str]]:
        """(params, inputs) of a ``kind`` job from the widgets.

        Raises:
            ConfError: nothing loaded, no other traversal checked (training on several), too many,
                no finished model job chosen, no labels CSV, or Extra params that are not a JSON object.
        """
        uses = USES[kind]
        params: dict[str, Any] = {"device": str(self.device.value)}
        inputs: dict[str, str] = {}
        if "epochs" in uses:
            params["epochs"] = whole(self.epochs.value)
        if "reference" in uses:
            reference, others = self._traversals(kind, "others" in uses)
            layers = [reference, *others]
            params.update(traversal_params(kind, layers))
            inputs.update(traversal_inputs(kind, [path_of(layer) for layer in layers]))
        if "batches" in uses and whole(self.batches.value) > 0:
            params["batches_per_epoch"] = whole(self.batches.value)
        if kind == "train_descriptor":
            params.update(backbone=str(self.backbone.value), embedding_dim=whole(self.embedding.value),
                          loss=str(self.loss.value), image_width=whole(self.width.value),
                          image_height=whole(self.height.value))
        elif kind == "train_vae":
            params.update(variant=str(self.variant.value), latent_dim=whole(self.embedding.value),
                          image_size=int(self.vae_size.value))
        if "model_job" in uses:
            job_id = self._job_ids.get(str(self.model_job.value))
            if job_id is None:
                raise ConfError(f"{kind}: choose a finished {' or '.join(MODEL_KINDS[kind])} job as Model job")
            params["model_job" if kind == "embed" else "vae_job"] = job_id
        if kind == "train_scene_classifier":
            if not self.labels.value.strip():
                raise ConfError("train_scene_classifier: give the Labels CSV (a data-root path)")
            inputs["labels"] = self.labels.value.strip()
        params.update(parse_extra(self.extra.value))
        return params, inputs

    def _traversals(self, kind: str, several: bool) -> tuple[TrajectoryLayer, list[TrajectoryLayer]]:
        with self.context.lock:
            layers = {layer.label: layer for layer in self.context.layers()}
        reference = layers.get(str(self.reference.value))
        if reference is None:
            raise ConfError("load a trajectory first (the Data folder)")
        others = [layers[label] for label in self.chosen_others() if label in layers] if several else []
        if kind == "train_descriptor" and not others:
            raise ConfError("train_descriptor: check at least one other traversal of the route")
        most = MAX_OTHERS if kind == "train_descriptor" else MAX_TRAVERSALS - 1
        if len(others) > most:
            raise ConfError(f"{kind}: at most {most} other traversals, {len(others)} are checked")
        return reference, others


def traversal_params(kind: str, layers: list[TrajectoryLayer]) -> dict[str, Any]:
    """The parser (when every traversal has the same one) and, for ``embed``, the reference's
    current sampling (so an HTMap job at the same sampling finds every image's descriptor)."""
    parsers = {layer.loaded.parser.name for layer in layers}
    out: dict[str, Any] = {"parser": parsers.pop()} if len(parsers) == 1 else {}
    if kind == "embed":
        out.update(every_m=layers[0].every_m, every_deg=layers[0].every_deg)
    return out


def traversal_inputs(kind: str, paths: list[str]) -> dict[str, str]:
    """Input names of the traversals' data-root paths (the reference first)."""
    if kind == "embed":
        return {"trajectory": paths[0]}
    if kind == "train_descriptor":
        names = ["reference", "other", *(f"other_{k}" for k in range(2, MAX_OTHERS + 1))]
    else:
        names = ["trajectory", *(f"trajectory_{k}" for k in range(2, MAX_TRAVERSALS + 1))]
    return dict(zip(names, paths, strict=False))


def path_of(layer: TrajectoryLayer) -> str:
    """A layer's data-root path (what a job's inputs name)."""
    return str(layer.loaded.summary.get("path", layer.loaded.path))


def parse_extra(text: str) -> dict[str, Any]:
    """*Extra params*: "" or a JSON object. ConfError otherwise."""
    if not text.strip():
        return {}
    try:
        value = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfError(f"Extra params: not JSON ({e.msg} at character {e.pos})") from None
    if not isinstance(value, dict):
        raise ConfError(f"Extra params: expected a JSON object, got {type(value).__name__}")
    return value


def job_label(record: Any) -> str:
    """How a finished job is offered in *Model job*."""
    summary = record.summary or {}
    what = summary.get("trajectory") or f"{summary.get('epochs', '?')} epochs"
    return f"{record.kind} {record.id[:8]} · {what}"


def whole(value: float) -> int:
    """A GUI number as an int (viser numbers arrive as floats); -1 for a non-finite one."""
    return int(round(value)) if math.isfinite(value) else -1
