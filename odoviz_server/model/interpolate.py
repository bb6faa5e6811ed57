"""Poses at image timestamps, interpolated between the two neighbouring INS/GPS records (docs/methods.md §1).

Linear in position (and GPS), spherical (slerp) in orientation, wrap-safe in heading. The original
JavaScript took the *next* record and the RobotCar SDK's integer division returned the *lower* one;
both are inaccuracies this module avoids. Query times outside the records' span are not extrapolated:
they take the nearest record's values and are flagged ``in_span = False``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from odoviz_server.errors import OdovizError
from odoviz_server.model.geo import heading_difference_deg, wrap_360
from odoviz_server.model.rotations import slerp


@dataclass(frozen=True)
class Bracket:
    """For each query time, the records around it: ``lower`` (Q,) index, ``fraction`` (Q,) in [0, 1],
    ``in_span`` (Q,) bool. ``value = rec[lower] + fraction * (rec[lower + 1] - rec[lower])``."""

    lower: np.ndarray
    fraction: np.ndarray
    in_span: np.ndarray

    @cached_property
    def _next(self) -> tuple[np.ndarray, int]:
        """(``lower + 1``, its largest value or -1), computed once for all the columns interpolated
        at these times (see :func:`next_rows`)."""
        after = self.lower + 1
        after.flags.writeable = False  # shared by every caller of next_rows
        return after, int(after.max()) if len(after) else -1


def bracket(record_times: np.ndarray, query_times: np.ndarray) -> Bracket:
    """Locate ``query_times`` (Q,) among non-decreasing ``record_times`` (R,), R >= 1.

    Integer (µs) inputs stay exact: differences are taken in int64 before converting to float.
    Where records repeat a timestamp (TUM and EuRoC files may), a query at that time takes the
    *later* of the rows that share it (fraction 0 on the last of them, or 1 towards it at the end
    of the records), never a division by a zero time span.
    """
    rec = np.asarray(record_times)
    qry = np.asarray(query_times)
    if len(rec) == 0:
        raise OdovizError("cannot interpolate: no records")
    in_span = (qry >= rec[0]) & (qry <= rec[-1])
    if len(rec) == 1:
        return Bracket(np.zeros(len(qry), np.int64), np.zeros(len(qry)), in_span)
    upper = np.clip(np.searchsorted(rec, qry, side="right"), 1, len(rec) - 1)
    lower = upper - 1
    span = (rec[upper] - rec[lower]).astype(np.float64)
    offset = (qry - rec[lower]).astype(np.float64)
    # A zero span only occurs at the ends (between two equal records searchsorted never stops):
    # at or past the later record take it (1), before the first take the first (0).
    frac = np.divide(offset, span, out=(offset >= 0).astype(np.float64), where=span > 0)
    return Bracket(lower.astype(np.int64), np.clip(frac, 0.0, 1.0), in_span)


def next_rows(b: Bracket, records: int) -> np.ndarray:
    """``np.minimum(b.lower + 1, records - 1)``, the record after each lower one: ``lower + 1``
    (kept on the bracket) when that stays within the records, as it does for more than one record."""
    after, top = b._next
    return np.minimum(after, records - 1) if top > records - 1 else after


def lerp(values: np.ndarray, b: Bracket) -> np.ndarray:
    """Linear interpolation of (R, ...) ``values`` at the bracketed query times:
    ``lo + fraction · (hi − lo)`` (1-D values by ``np.take``, in place: the same numbers)."""
    v = np.asarray(values, np.float64)
    upper = next_rows(b, len(v))
    if v.ndim == 1:
        lo = np.take(v, b.lower)
        out = np.take(v, upper)
        out -= lo
        out *= b.fraction
        out += lo
        return out
    lo = v[b.lower]
    hi = v[upper]
    f = b.fraction.reshape((-1,) + (1,) * (v.ndim - 1))
    return lo + f * (hi - lo)


def slerp_at(wxyz: np.ndarray, b: Bracket) -> np.ndarray:
    """Slerp of (R, 4) unit quaternions at the bracketed query times."""
    q = np.asarray(wxyz, np.float64)
    return slerp(q[b.lower], q[next_rows(b, len(q))], b.fraction)


def heading_at(headings_deg: np.ndarray, b: Bracket) -> np.ndarray:
    """Wrap-safe interpolation of (R,) headings in degrees: 350° and 10° meet at 0°, not 180°."""
    h = np.asarray(headings_deg, np.float64)
    lo = np.take(h, b.lower)
    step = heading_difference_deg(lo, np.take(h, next_rows(b, len(h))))
    step *= b.fraction
    step += lo
    return wrap_360(step)
