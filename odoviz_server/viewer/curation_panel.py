"""Folder "Curation" (a ``ViewerPanel``): match the active trajectory's sampled poses in another loaded
traversal (Eq. 3.1) with the parameters of its "Match settings" sub-folder, show the matched poses
and match lines, and download the curation exports (sampled poses, correspondences, location
classes) in the format chosen in "Export format" (JSON, TUM, KITTI, CSV; text_exports.py). The panel owns the last match (``result``) and its two scene nodes, which follow time on
z and offsets and go when one of the matched trajectories is removed.

The maths are the pipelines of ``odoviz_server/curation/pipelines.py`` (as the API and CLI use them); this
module only turns their results into scene nodes and files for the browser.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from odoviz_server.curation import pipelines as curation
from odoviz_server.curation.exports import Traversal
from odoviz_server.curation.matching import Matches, MatchParams
from odoviz_server.curation.text_exports import FORMATS, KIND_FORMATS, export_files
from odoviz_server.errors import OdovizError
from odoviz_server.viewer.extensions import PanelContext
from odoviz_server.viewer.layers import TrajectoryLayer
from odoviz_server.viewer.widgets import set_value

if TYPE_CHECKING:
    from viser import LineSegmentsHandle, PointCloudHandle

NONE = "(none)"
#: Colours of the match lines and of the matched poses of the target (blue, as the selection).
LINE_RGB = (40, 110, 255)
MATCHED_RGB = (40, 110, 255)
#: The "Match settings" numbers: MatchParams field -> (label, hint). ∞ is typed as a large number
#: (viser numbers are finite): τ values at or above INFINITE_AT mean ∞.
SETTINGS = {
    "alpha": ("α (per m)", "weight of the position difference Δd"),
    "beta": ("β", "weight of the heading difference Δθ/180°"),
    "tau_loss": ("τ loss", f"keep a match only if its loss is at most this; ≥ {1e9:g} = ∞"),
    "radius_m": ("Radius m", "candidates farther than this are not considered"),
    "tau_beta_d_m": ("τ βd m", "heading change is accumulated over the next this many metres"),
    "tau_beta_theta_deg": ("τ βθ deg", f"above this accumulated turn β is relaxed; ≥ {1e9:g} = ∞"),
}
INFINITE_AT = 1e9
#: Most match lines drawn (lines cost ~10x points in the browser, docs/viser_notes.md §7).
MAX_LINES = 10_000


def match_segments(reference: np.ndarray, queries: np.ndarray, target: np.ndarray,
                   matches: np.ndarray) -> np.ndarray:
    """(M, 2, 3) float32 segments from each matched query pose to its match.

    Args:
        reference: (N, 3) scene positions of the reference trajectory.
        queries: (Q,) pose positions in the reference.
        target: (T, 3) scene positions of the target trajectory.
        matches: (Q,) pose positions in the target, -1 where unmatched.
    """
    hit = matches >= 0
    return np.stack([reference[queries[hit]], target[matches[hit]]], axis=1).astype(np.float32)


class CurationPanel:
    """Folder "Curation" of one tab.

    Args:
        context: the tab's panel context: ``scene`` gets the match lines and matched poses,
            ``layers()`` are the trajectories (the active one first), ``download`` sends the exports,
            whose paths are written relative to ``data_root``.
    """

    def __init__(self, context: PanelContext) -> None:
        self.scene, self.layers, self.download = context.scene, context.layers, context.download
        self.data_root = context.data_root
        self.result: tuple[TrajectoryLayer, TrajectoryLayer, Matches, MatchParams] | None = None
        self._lines: LineSegmentsHandle | None = None
        self._matched: PointCloudHandle | None = None
        gui = context.gui
        with gui.add_folder("Curation"):
            self.target = gui.add_dropdown("Match against", options=(NONE,), initial_value=NONE)
            with gui.add_folder("Match settings", expand_by_default=False):
                defaults = MatchParams()
                self.settings = {name: gui.add_number(label, initial_value=getattr(defaults, name), min=0.0,
                                                      step=0.1, hint=hint)
                                 for name, (label, hint) in SETTINGS.items()}
            self.button = gui.add_button("Match")
            self.status = gui.add_markdown("Matched: —")
            self.format = gui.add_dropdown("Export format", options=FORMATS, initial_value="json",
                                           hint="json: the record with provenance; tum, kitti (+ times file): "
                                                "poses evo reads; csv: a table (docs/exports.md)")
            self.samples = gui.add_button("Download samples")
            self.pairs = gui.add_button("Download correspondences")
            self.classes = gui.add_button("Download location classes")
        self.button.on_click(lambda _: _run(self.match))
        self.samples.on_click(lambda _: _run(self.export_samples))
        self.pairs.on_click(lambda _: _run(self.export_correspondences))
        self.classes.on_click(lambda _: _run(self.export_location_classes))

    def refresh_targets(self) -> None:
        """Offer every loaded trajectory but the active one as a target."""
        options = tuple(layer.label for layer in list(self.layers())[1:]) or (NONE,)
        self.target.options = options
        if self.target.value not in options:
            set_value(self.target, options[0])

    def params(self) -> MatchParams:
        """The "Match settings" as :class:`MatchParams` (numbers ≥ ``INFINITE_AT`` read as ∞).

        Raises:
            ConfError: a value out of range (e.g. a radius of 0).
        """
        values = {name: float(handle.value) for name, handle in self.settings.items()}
        for name in ("tau_loss", "tau_beta_d_m", "tau_beta_theta_deg"):
            if values[name] >= INFINITE_AT:
                values[name] = float("inf")
        return MatchParams.from_dict(values)

    def clear(self) -> None:
        """Forget the last match and remove its lines (e.g. one of its trajectories was removed)."""
        self.result = None
        self._remove()
        self.status.content = "Matched: —"

    def match(self) -> Matches | None:
        """Match the active trajectory's sampled poses in the chosen target and draw the result."""
        pair = self._pair()
        if pair is None:
            self.status.content = "Matched: load a second traversal and choose it in *Match against*."
            return None
        reference, target = pair
        try:
            params = self.params()
            (found,) = curation.match(_traversal(reference), reference.sampled, [_traversal(target)], params)
        except OdovizError as e:
            self.status.content = f"Matched: none — {e.message}"
            return None
        self.result = (reference, target, found, params)
        self.redraw()
        median = np.nanmedian(found.delta_m) if found.matched.any() else float("nan")
        self.status.content = (f"Matched: {int(found.matched.sum())} of {len(found.queries)} sampled poses "
                               f"(median Δd {median:.2f} m)")
        return found

    def redraw(self) -> None:
        """Draw (again) the match lines and matched poses at the layers' current scene positions."""
        self._remove()
        if self.result is None:
            return
        reference, target, found, _ = self.result
        segments = match_segments(reference.positions, found.queries, target.positions, found.matches)
        if len(segments) == 0:
            return
        segments = segments[:MAX_LINES]
        self._lines = self.scene.add_line_segments("/curation/match_lines", points=segments, colors=LINE_RGB,
                                                   thickness=2.0, thickness_units="screen")
        size = max(target.point_size * 3.0, 0.05)
        self._matched = self.scene.add_point_cloud("/curation/matched", points=segments[:, 1],
                                                   colors=MATCHED_RGB, point_size=size, precision="float32")

    def export_samples(self) -> bytes | None:
        """Send the active trajectory's sampled poses as a download in the chosen format."""
        layers = self.layers()
        if not layers:
            return None
        layer = layers[0]
        sampled = curation.Sampled(layer.sampled, layer.every_m, layer.every_deg)
        record = curation.sampled_export(_traversal(layer), sampled, self.data_root)
        return self._send(record, [_traversal(layer)], f"sampled_poses_{layer.loaded.id}")

    def export_correspondences(self) -> bytes | None:
        """Send the last match as a correspondences JSON download (matching first if needed)."""
        if self.result is None:
            self.match()
        if self.result is None:
            return None
        reference, target, found, params = self.result
        sampling = {"every_m": reference.every_m, "every_deg": reference.every_deg}
        record = curation.correspondences_export(_traversal(reference), [_traversal(target)], [found], sampling,
                                                 params, None, self.data_root)
        return self._send(record, [_traversal(reference), _traversal(target)],
                          f"correspondences_{reference.loaded.id}")

    def export_location_classes(self) -> bytes | None:
        """Send the location classes (docs/methods.md §4, default d_loc, θ_loc, g₊, g₋) of the active
        trajectory, densely matched in the chosen target, as a JSON download."""
        pair = self._pair()
        if pair is None:
            self.status.content = "Location classes: load a second traversal and choose it in *Match against*."
            return None
        reference, target = pair
        if self.format.value not in KIND_FORMATS["location_classes"]:
            self.status.content = f"Location classes: not in {self.format.value}; choose json or csv."
            return None
        try:
            result = curation.locations(_traversal(reference), [_traversal(target)], base=self.data_root)
        except OdovizError as e:
            self.status.content = f"Location classes: none — {e.message}"
            return None
        data = self._send(result.record, [], f"location_classes_{reference.loaded.id}")
        self.status.content = (f"Location classes: {result.classes.n_locations} locations in "
                               f"{len(result.classes)} classes")
        return data

    def _send(self, record: dict[str, Any], traversals: list[Traversal], stem: str) -> bytes:
        """Send every file of ``record`` in the chosen format (KITTI: poses, then times; correspondences
        in TUM/KITTI: the reference side, then the target side); the first file's bytes."""
        files = export_files(record, traversals, str(self.format.value))
        for f in files:
            self.download(f.name(stem), f.data)
        return files[0].data

    # -- ViewerPanel -----------------------------------------------------------------------------
    def layers_changed(self) -> None:
        """Forget the match when one of its trajectories was removed; offer the targets again."""
        layers = self.layers()
        if self.result is not None and not all(layer in layers for layer in self.result[:2]):
            self.clear()
        self.refresh_targets()

    def close(self) -> None:
        """No threads; the nodes go with the client."""

    def _pair(self) -> tuple[TrajectoryLayer, TrajectoryLayer] | None:
        layers = list(self.layers())
        target = next((la for la in layers[1:] if la.label == self.target.value), None)
        return None if not layers or target is None else (layers[0], target)

    def _remove(self) -> None:
        for handle in (self._lines, self._matched):
            if handle is not None:
                handle.remove()
        self._lines = self._matched = None


def _run(action: Callable[[], object]) -> None:
    """A button's action; what it returns (the match, the bytes sent) is for direct callers."""
    action()


def _traversal(layer: TrajectoryLayer) -> Traversal:
    return Traversal.of(layer.loaded)
