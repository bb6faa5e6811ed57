"""The mapper's per-image trace as JSON lines, ``htmap_trace_<t_inliers>.jsonl`` (not a C++ file).

One object per image, in image order: ``image``, ``filter_size``, ``active``, ``llc_ids``, ``llc_sim``,
``candidate``, ``posterior``, ``matches``, ``inliers``, ``loop``, ``new_location``, ``location``
(the extra of docs/htmap_reference.md §2; what FPLC and distinctiveness need, §4.3).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from odoviz_server.errors import ParseError
from odoviz_server.io.atomic import atomic_file

TRACE_KEYS = ("image", "filter_size", "active", "llc_ids", "llc_sim", "candidate", "posterior", "matches",
              "inliers", "loop", "new_location", "location")


def trace_path(folder: Path | str, inliers: int) -> Path:
    """``<folder>/htmap_trace_<inliers>.jsonl``."""
    return Path(folder) / f"htmap_trace_{int(inliers)}.jsonl"


def _clean(x: Any) -> Any:
    # JSON has no NaN: a NaN similarity (chi-square 0/0 in nan_compat mode) is written as null
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, list):
        return [_clean(v) for v in x]
    return x


def write_trace(path: Path, traces: Iterable[dict[str, Any]]) -> None:
    """Write one compact JSON object per line, atomically."""
    with atomic_file(Path(path)) as f:
        for t in traces:
            f.write(json.dumps({k: _clean(v) for k, v in t.items()}, separators=(",", ":")).encode() + b"\n")


def read_trace(path: Path) -> list[dict[str, Any]]:
    """Read a trace file back; every line must be an object with the :data:`TRACE_KEYS` and ``image`` = its
    line index.

    Raises:
        ParseError: naming the line of a malformed or out-of-order object.
    """
    out: list[dict[str, Any]] = []
    with Path(path).open("rb") as f:
        for number, line in enumerate(f, 1):
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise ParseError(path, f"not JSON: {e.msg}", line=number) from None
            if not isinstance(obj, dict) or any(k not in obj for k in TRACE_KEYS):
                raise ParseError(path, f"expected an object with keys {', '.join(TRACE_KEYS)}", line=number)
            if obj["image"] != number - 1:
                raise ParseError(path, f"expected image {number - 1}, found {obj['image']!r}", line=number,
                                 field="image")
            out.append(obj)
    return out
