"""HTMap mapper parameters (docs/htmap_reference.md §1.2) as one frozen, validated dataclass; two presets.

Field names are this project's short names; :func:`HTMapParams.from_dict` also accepts the reference's
ROS names (``locLC_thresh``, ``imageLC_min_inliers``, ...), so a launch file's values can be pasted in.
The describer-side parameters (detector, local/global descriptor choice, ``max_total_kps``) are carried
here too so one job record holds the whole configuration; the mapper itself reads only the mapping ones.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from odoviz_server.errors import ConfError

FILTER_MODES = ("original", "fixed")
KERNELS = ("original", "gaussian")
IMAGE_LIKELIHOODS = ("tfidf", "global")

#: ROS parameter name → field name.
ROS_NAMES = {
    "locLC_thresh": "t_llc",
    "imageLC_min_inliers": "t_inliers",
    "imageLC_disc_recent": "disc_recent",
    "imageLC_tloop": "t_loop",
    "loc_max_images": "loc_max_images",
    "max_sim_newnode": "t_nn",
    "match_ratio": "match_ratio",
    "max_total_kps": "max_total_kps",
}


@dataclass(frozen=True)
class HTMapParams:
    """Every parameter of the mapper. Defaults are the launch file's (:data:`LAUNCH_DEFAULTS`).

    Attributes:
        t_llc: ``locLC_thresh``; a location is a candidate if its min-max normalised similarity is > t_llc.
        t_inliers: ``imageLC_min_inliers``; a loop needs inliers > t_inliers; also the N of the file names.
        disc_recent: ``imageLC_disc_recent``; images younger than this stay out of the filter (≥ 1).
        t_loop: ``imageLC_tloop``; unused by the reference (B3). Used here only when ``verification`` is
            off: the candidate is then a loop iff its posterior > t_loop (the test the reference comments out).
        loc_max_images: location size cap (§1.5: the mean holds at most loc_max_images − 1 descriptors).
        t_nn: ``max_sim_newnode``; new location if the raw global distance to the active location is > t_nn.
        match_ratio: nearest-neighbour distance ratio of the location search and of verification.
        insert_ratio: ratio of the location-index insertion (hard-coded 0.8 in the reference).
        max_total_kps: keypoints kept per image (describer side).
        min_hyp: a candidate is taken only when the filter holds more than this many elements.
        filter_mode: 'original' (the reference's code) or 'fixed' (the thesis's fixes, §1.7).
        small_n_uniform: the n ≤ 8 "prior = 1/n" rule (kept in both modes by default).
        diffuse: share of the mass diffused by the kernel in fixed mode (the rest spread uniformly).
        kernel: fixed-mode kernel: 'original' (the interior weights / 0.9) or 'gaussian' (σ = kernel_sigma).
        kernel_sigma: σ in elements of the 'gaussian' kernel (radius 4).
        nan_compat: reproduce the chi-square 0/0 NaN (B1); read by the descriptor, recorded here.
        seed: recorded for the describers (the mapper itself is deterministic).
        verification: run geometric verification (else see ``t_loop``).
        image_likelihood: 'tfidf' (per-location binary index, the reference) or 'global' (images scored
            by exp(−(d/t_nn)²) of their global distance to the query: for runs without local features).
        inliers_begin, inliers_end, inliers_step: the batch sweep over t_inliers (end excluded).
    """

    t_llc: float = 0.65
    t_inliers: int = 45
    disc_recent: int = 300
    t_loop: float = 0.8
    loc_max_images: int = 500
    t_nn: float = 0.20
    match_ratio: float = 0.8
    insert_ratio: float = 0.8
    max_total_kps: int = 1000
    min_hyp: int = 20
    filter_mode: str = "original"
    small_n_uniform: bool = True
    diffuse: float = 0.9
    kernel: str = "original"
    kernel_sigma: float = 1.0
    nan_compat: bool = False
    seed: int = 0
    verification: bool = True
    image_likelihood: str = "tfidf"
    inliers_begin: int = 20
    inliers_end: int = 200
    inliers_step: int = 40

    def __post_init__(self) -> None:
        for name in ("t_inliers", "min_hyp", "seed"):
            _int(name, getattr(self, name), 0)
        for name in ("disc_recent", "loc_max_images", "max_total_kps", "inliers_step"):
            _int(name, getattr(self, name), 1)
        _int("inliers_begin", self.inliers_begin, 0)
        _int("inliers_end", self.inliers_end, 0)
        for name in ("t_llc", "t_nn", "t_loop"):
            _real(name, getattr(self, name), -math.inf, math.inf)
        for name in ("match_ratio", "insert_ratio", "diffuse"):
            _real(name, getattr(self, name), 0.0, 1.0)
        _real("kernel_sigma", self.kernel_sigma, 1e-6, math.inf)
        if self.filter_mode == "original" and not self.small_n_uniform:
            raise ConfError("small_n_uniform: the original prediction is undefined for n <= 8; "
                            "turn it off only with filter_mode 'fixed'")
        for name in ("t_llc", "t_nn", "t_loop", "match_ratio", "insert_ratio", "diffuse", "kernel_sigma"):
            object.__setattr__(self, name, float(getattr(self, name)))  # ints from JSON become floats
        for name, allowed in (("filter_mode", FILTER_MODES), ("kernel", KERNELS),
                              ("image_likelihood", IMAGE_LIKELIHOODS)):
            if getattr(self, name) not in allowed:
                raise ConfError(f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}")
        for name in ("small_n_uniform", "nan_compat", "verification"):
            if not isinstance(getattr(self, name), bool):
                raise ConfError(f"{name} must be true or false, got {getattr(self, name)!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], base: HTMapParams | None = None) -> HTMapParams:
        """Parameters from a job's dict: field names or ROS names; unknown keys are a ConfError.

        Args:
            values: overrides; ints given for float fields are accepted.
            base: the preset to start from (:data:`LAUNCH_DEFAULTS` when None).
        """
        known = {f.name for f in dataclasses.fields(cls)}
        out: dict[str, Any] = {}
        for key, value in values.items():
            name = ROS_NAMES.get(key, key)
            if name not in known:
                raise ConfError(f"unknown HTMap parameter {key!r} (known: {', '.join(sorted(known))})")
            if name in out:
                raise ConfError(f"HTMap parameter {name!r} given twice (as {key!r})")
            out[name] = value
        return dataclasses.replace(base or LAUNCH_DEFAULTS, **out)

    def to_dict(self) -> dict[str, Any]:
        """Every field by its project name (JSON-ready)."""
        return dataclasses.asdict(self)

    def replace(self, **changes: Any) -> HTMapParams:
        """A copy with ``changes`` applied (validated again)."""
        return dataclasses.replace(self, **changes)

    def sweep_values(self) -> list[int]:
        """The batch sweep's t_inliers values: ``range(inliers_begin, inliers_end, inliers_step)``."""
        return list(range(self.inliers_begin, self.inliers_end, self.inliers_step))


def _int(name: str, value: object, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfError(f"{name} must be an integer >= {low}, got {value!r}")


def _real(name: str, value: object, low: float, high: float) -> None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not low <= float(value) <= high \
            or math.isnan(float(value)):
        raise ConfError(f"{name} must be a number in [{low}, {high}], got {value!r}")


#: The launch file's values (README "Default"): what the reference is run with; the project default.
LAUNCH_DEFAULTS = HTMapParams()

#: ``Params::readParams`` defaults (what the C++ uses when a parameter is not set).
CODE_DEFAULTS = HTMapParams(t_llc=0.6, t_inliers=50, disc_recent=70, t_loop=0.75, loc_max_images=300,
                            inliers_step=15)

PRESETS = {"launch": LAUNCH_DEFAULTS, "code": CODE_DEFAULTS}
