"""How an infinite threshold is written: JSON for machines, one symbol for people.

Sampling and matching thresholds may be infinite: ``τ_θ = ∞`` ("every_deg" infinite) is uniform
sampling in distance, ``τ_d = ∞`` samples on heading only. JSON has no infinity, so the project
writes it one way everywhere (docs/decisions.md, "one JSON form for ∞"):

* **outputs** (API answers, export records, job summaries, the viewer's saved state) write ∞ as
  ``null``: :func:`threshold_to_json`, read back with :func:`threshold_from_json`;
* **inputs** where ``null``/omitted already means "the default" (query parameters, job parameters,
  CLI options) take ∞ as the string ``"inf"`` (pydantic and FastAPI read it as a float; a job's
  parameters are stored that way by ``jobs.kinds.plain_params``);
* **text** for people (the viewer's labels, the CLI's tables, job logs) goes through
  :func:`threshold_text`: ``"∞"`` by default, ``"inf"`` where the reader types it back (the CLI).
"""

from __future__ import annotations

import math

INFINITY_SYMBOL = "∞"


def threshold_to_json(value: float) -> float | None:
    """``value`` as an output writes it: None (JSON null) for ±∞, the number otherwise."""
    return None if math.isinf(value) else value


def threshold_from_json(value: float | None) -> float:
    """The threshold an output's ``value`` stands for: ∞ for None (JSON null), else the number."""
    return math.inf if value is None else float(value)


def threshold_text(value: float | None, infinity: str = INFINITY_SYMBOL) -> str:
    """``value`` for people: ``infinity`` for ∞ (or its JSON form None), else the number as ``%g``
    (``15``, ``0.5``, ``12.25``)."""
    if value is None or math.isinf(value):
        return infinity if value is None or value > 0 else f"-{infinity}"
    return f"{value:g}"
