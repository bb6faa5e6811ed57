"""The HTMap mapper (docs/htmap_reference.md §1.4–§1.7): one streaming pass over the images, never N×N.

Per image k ≥ 1 (§1.4): the filter gains image k − disc_recent; if it is not empty: predict, the
likelihood (LLC over the location descriptors, ILC over the selected locations' members), update, and,
once the filter holds more than ``min_hyp`` elements, the argmax candidate is verified; a loop joins
the candidate's location, otherwise a new location starts when the active one is over the size cap or
too far (raw distance > t_nn); image k joins the active location.

Memory: the location descriptors (L, D), every location's index (words and entries of the local
descriptors of its members), the filter (N,), img2loc, the loops and the trace; with
``image_likelihood='global'`` also every image's global descriptor (N, D). Verification needs the
candidate's keypoints and descriptors: pass ``load_record(image_id)`` to read them back from wherever the
describer stored them; without it the mapper keeps every record it has seen (about 44 kB per image at
1,000 keypoints: 0.96 GB for 21,815 images). Without verification no record is kept.

Dependencies are injected: ``distance(A (L, D) float64, b (D,) float64) -> (L,) float64`` (or an
object with such a ``.distances``), ``verifier(query, candidate, ratio=...)`` returning the inliers
(an int, or an object with ``.inliers`` and ``.matches`` such as ``verify.Verification``), and an
optional exact ``knn2`` for the location indices.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from odoviz_server.errors import ConfError, OdovizError
from odoviz_server.htmap.bayes import BayesFilter
from odoviz_server.htmap.binary_index import Knn2, _Grow
from odoviz_server.htmap.htmap_params import LAUNCH_DEFAULTS, HTMapParams
from odoviz_server.htmap.location import Location
from odoviz_server.htmap.loops import Loops
from odoviz_server.htmap.records import ImageRecord

Distance = Callable[[np.ndarray, np.ndarray], np.ndarray]
Verifier = Callable[..., Any]
STAGES = ("predict", "update", "llc", "ilc", "geomverif")


class MappingCancelled(OdovizError):
    """The cancel check asked the mapping to stop (nothing is written)."""

    http_status = 409


@dataclass(frozen=True, eq=False)
class MappingResult:
    """What one mapping run produced.

    Attributes:
        img2loc: (N,) int32 location id per image (ids in creation order).
        loops: the loops (at most one per image, j ≤ i − disc_recent).
        lc_times: per image 0, 4 or 5 seconds [t_predict, t_update, t_LLC, t_ILC, t_geomverif].
        dtimes: per image the record's (global description, detection, local description) seconds.
        traces: per image a JSON-ready dict (see :class:`HTMapper`), or None when not kept.
        edges: the map's links (location a, location b) in creation order (duplicates kept, as the reference).
        params: the parameters of the run.
        stage_seconds: total seconds per stage (:data:`STAGES`) and ``"total"``.
    """

    img2loc: np.ndarray
    loops: Loops
    lc_times: list[tuple[float, ...]]
    dtimes: list[tuple[float, float, float]]
    traces: list[dict[str, Any]] | None
    edges: list[tuple[int, int]]
    params: HTMapParams
    stage_seconds: dict[str, float] = field(default_factory=dict)

    @property
    def n_images(self) -> int:
        return len(self.img2loc)

    @property
    def n_locations(self) -> int:
        return int(self.img2loc.max()) + 1 if len(self.img2loc) else 0

    def write(self, folder: Path, loops_format: str = "sparse", also_processed: bool = True) -> dict[str, Path]:
        """The reference's files ``htmap_<kind>_<t_inliers>.txt`` (byte-compatible) plus, when traces
        were kept, ``htmap_trace_<t_inliers>.jsonl``; every file atomically. Returns kind → path."""
        from odoviz_server.htmap.results import write_results
        from odoviz_server.htmap.trace import trace_path, write_trace

        out = write_results(Path(folder), self.params.t_inliers, self.img2loc, self.loops,
                            loops_format=loops_format, also_processed=also_processed,
                            lc_times=self.lc_times, dtimes=self.dtimes)
        if self.traces is not None:
            out["trace"] = trace_path(folder, self.params.t_inliers)
            write_trace(out["trace"], self.traces)
        return out


def _distance_fn(distance: Distance | Any) -> Distance:
    fn = getattr(distance, "distances", distance)
    if not callable(fn):
        raise ConfError("distance must be a callable (A, b) -> distances or an object with .distances")
    return fn


class HTMapper:
    """The mapper's state; feed images in sequence order with :meth:`process`, then :meth:`result`.

    Trace keys per image: ``image``, ``filter_size``, ``active`` (location when the image arrived),
    ``llc_ids``/``llc_sim`` (selected locations and their normalised similarities), ``candidate``,
    ``posterior``, ``matches`` and ``inliers`` (None when not verified), ``loop``, ``new_location``, ``location``.
    """

    def __init__(self, params: HTMapParams, distance: Distance | Any, verifier: Verifier | None = None,
                 knn2: Knn2 | None = None, load_record: Callable[[int], ImageRecord] | None = None,
                 keep_trace: bool = True, verify_cache: dict[tuple[int, int], tuple[int, int | None]] | None = None) -> None:
        if params.verification and verifier is None:
            raise ConfError("verification is on but no verifier was given")
        self.params = params
        self.distance = _distance_fn(distance)
        self.verifier = verifier
        self.knn2 = knn2
        self.load_record = load_record
        self.keep_trace = keep_trace
        self.verify_cache = verify_cache
        self.filter = BayesFilter(params.filter_mode, params.small_n_uniform, params.diffuse,
                                  params.kernel, params.kernel_sigma)
        self.locations: list[Location] = []
        self.loc_desc: _Grow | None = None
        self.gdescs: _Grow | None = None
        self.records: dict[int, ImageRecord] = {}
        self.img2loc = _Grow(np.int32)
        self.active = 0
        self.loops: list[tuple[int, int]] = []
        self.edges: list[tuple[int, int]] = []
        self.lc_times: list[tuple[float, ...]] = []
        self.dtimes: list[tuple[float, float, float]] = []
        self.traces: list[dict[str, Any]] = []
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)
        self.k = 0

    # -- per image -------------------------------------------------------------------------------------
    def process(self, rec: ImageRecord) -> None:
        """Map the next image; ``rec.image_id`` must equal its position in the sequence."""
        g = self._check(rec)
        k, p = self.k, self.params
        if k == 0:
            self._new_location(len(g))
            self._finish(rec, g, (), {"filter_size": 0, "active": 0, "llc_ids": [], "llc_sim": []}, None, None,
                         False)
            return
        if k >= p.disc_recent:
            self.filter.add()  # image k − disc_recent enters (filter index == image id)
        n = self.filter.n
        row: tuple[float, ...] = ()
        info: dict[str, Any] = {"filter_size": n, "active": self.active, "llc_ids": [], "llc_sim": []}
        cand = inliers = None
        loop = False
        if n > 0:
            row, d, cand, inliers, loop = self._loop_closure(rec, g, n, info)
            d_active = float(d[self.active])
        else:
            d_active = float(self.distance(self.loc_desc.view[self.active:self.active + 1], g)[0])  # type: ignore[union-attr]
        new = False
        if loop and cand is not None:
            self.loops.append((k, cand))
            target = int(self.img2loc.view[cand])
            if target != self.active:
                self.edges.append((self.active, target))
                self.active = target
        elif self.locations[self.active].size > p.loc_max_images or d_active > p.t_nn:
            new = True
            prev = self.active
            self._new_location(len(g))
            self.edges.append((prev, self.active))
        self._finish(rec, g, row, info, cand, inliers, loop, new)

    def _loop_closure(self, rec: ImageRecord, g: np.ndarray, n: int,
                      info: dict[str, Any]) -> tuple[tuple[float, ...], np.ndarray, int | None, int | None, bool]:
        p = self.params
        t0 = time.perf_counter()
        prior = self.filter.predict()
        t1 = time.perf_counter()
        d = np.asarray(self.distance(self.loc_desc.view, g), np.float64)  # type: ignore[union-attr]
        sel, s = self._llc(d)
        t2 = time.perf_counter()
        lik = self._ilc(rec, g, n, sel, s)
        t3 = time.perf_counter()
        post = self.filter.update(prior, lik)
        t4 = time.perf_counter()
        info["llc_ids"] = sel.tolist()
        info["llc_sim"] = [float(x) for x in s[sel]]
        row = [t1 - t0, t4 - t3, t2 - t1, t3 - t2]
        cand = inliers = None
        loop = False
        if n > p.min_hyp:
            cand = int(np.argmax(post))  # first index on ties (the C++ sort is unstable: B7)
            info["posterior"] = float(post[cand])
            if p.verification:
                inliers, info["matches"] = self._verify(rec, cand)
                loop = inliers > p.t_inliers
            else:
                loop = float(post[cand]) > p.t_loop
            row.append(time.perf_counter() - t4)
        for name, t in zip(STAGES, (row[0], row[1], row[2], row[3], *row[4:]), strict=False):
            self.stage_seconds[name] += t
        return tuple(row), d, cand, inliers, loop

    def _llc(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Selected location ids and (L,) min-max normalised similarities (§1.6; max == min gives 1)."""
        if len(d) == 1:
            s = np.ones(1)
        else:
            lo, hi = d.min(), d.max()
            s = np.ones(len(d)) if hi == lo else 1.0 - (d - lo) / (hi - lo)
        with np.errstate(invalid="ignore"):
            chosen = s > self.params.t_llc
        chosen[self.active] = True  # the active location is always searched
        return np.flatnonzero(chosen), s

    def _ilc(self, rec: ImageRecord, g: np.ndarray, n: int, sel: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(n,) likelihood: s_l · score of image j in its location l, 0 outside the selected locations."""
        lik = np.zeros(n)
        for loc_id in sel.tolist():
            loc = self.locations[loc_id]
            mem = loc.members_below(n)
            if len(mem) == 0:  # no filter element there: the reference never searches it either
                continue
            if self.params.image_likelihood == "global":
                dist = np.asarray(self.distance(self.gdescs.view[mem], g), np.float64)  # type: ignore[union-attr]
                score = np.exp(-(dist / self.params.t_nn) ** 2)
            else:
                score = loc.search(rec.desc, self.params.match_ratio)[:len(mem)]
            lik[mem] = s[loc_id] * score
        return lik

    def _verify(self, rec: ImageRecord, cand: int) -> tuple[int, int | None]:
        """(inliers, ratio-test matches or None) of the query against candidate ``cand``."""
        key = (rec.image_id, cand)
        if self.verify_cache is not None and key in self.verify_cache:
            return self.verify_cache[key]
        other = self.load_record(cand) if self.load_record is not None else self.records[cand]
        out: Any = self.verifier(rec, other, ratio=self.params.match_ratio)  # type: ignore[misc]
        # an int, or verify.Verification (matches, inliers)
        matches = getattr(out, "matches", None)
        value = (int(getattr(out, "inliers", out)), None if matches is None else int(matches))
        if self.verify_cache is not None:
            self.verify_cache[key] = value
        return value

    def _new_location(self, dim: int) -> None:
        p = self.params
        loc = Location(len(self.locations), dim, p.loc_max_images, p.image_likelihood == "tfidf",
                       p.insert_ratio, self.knn2)
        self.locations.append(loc)
        if self.loc_desc is None:
            self.loc_desc = _Grow(np.float64, dim, 64)
        self.loc_desc.append(np.zeros((1, dim)))
        self.active = loc.loc_id

    def _finish(self, rec: ImageRecord, g: np.ndarray, row: tuple[float, ...], info: dict[str, Any],
                cand: int | None, inliers: int | None, loop: bool, new: bool = False) -> None:
        loc = self.locations[self.active]
        if loc.add(rec.image_id, g, rec.desc):
            self.loc_desc.data[self.active] = loc.mean  # type: ignore[union-attr]
        self.img2loc.append(np.array([self.active], np.int32))
        if self.params.image_likelihood == "global":
            if self.gdescs is None:
                self.gdescs = _Grow(np.float64, len(g), 1024)
            self.gdescs.append(g[None, :])
        if self.params.verification and self.load_record is None:
            self.records[rec.image_id] = rec
        self.lc_times.append(row)
        self.dtimes.append(tuple(float(t) for t in rec.times_s))  # type: ignore[arg-type]
        if self.keep_trace:
            self.traces.append({"image": self.k, "filter_size": info["filter_size"], "active": info["active"],
                                "llc_ids": info["llc_ids"],
                                "llc_sim": info["llc_sim"], "candidate": cand,
                                "posterior": info.get("posterior"), "matches": info.get("matches"), "inliers": inliers, "loop": bool(loop),
                                "new_location": new, "location": self.active})
        self.k += 1

    def _check(self, rec: ImageRecord) -> np.ndarray:
        if rec.image_id != self.k:
            raise ConfError(f"image records must arrive in sequence order: expected image {self.k}, "
                            f"got {rec.image_id} ({rec.name})")
        g = np.asarray(rec.gdesc, np.float64).reshape(-1)
        if self.loc_desc is not None and len(g) != self.loc_desc.data.shape[1]:
            raise ConfError(f"image {rec.image_id} ({rec.name}): global descriptor of {len(g)} values, "
                            f"expected {self.loc_desc.data.shape[1]}")
        return g

    def result(self) -> MappingResult:
        """The run so far as a :class:`MappingResult`."""
        n = self.k
        q = np.array([i for i, _ in self.loops], np.int64)
        m = np.array([j for _, j in self.loops], np.int64)
        stages = dict(self.stage_seconds)
        stages["total"] = sum(stages.values())
        return MappingResult(self.img2loc.view.copy(), Loops.from_pairs(q, m, n), list(self.lc_times),
                             list(self.dtimes), list(self.traces) if self.keep_trace else None,
                             list(self.edges), self.params, stages)


def run_mapping(records: Iterable[ImageRecord], params: HTMapParams = LAUNCH_DEFAULTS, *,
                distance: Distance | Any, verifier: Verifier | None = None, knn2: Knn2 | None = None,
                load_record: Callable[[int], ImageRecord] | None = None,
                progress: Callable[[int, int | None], None] | None = None,
                cancel: Callable[[], bool] | None = None, n_images: int | None = None,
                keep_trace: bool = True, verify_cache: dict[tuple[int, int], tuple[int, int | None]] | None = None) -> MappingResult:
    """Map a sequence of described images in one pass.

    Args:
        records: ImageRecords in sequence order (any iterable; consumed once).
        params: the parameters (launch defaults when omitted).
        distance, verifier, knn2, load_record: see the module docstring.
        progress: called as ``progress(images_done, n_images)`` about every 0.1 % and at the end
            (``n_images`` is None when unknown).
        cancel: checked before every image; when it returns True, :class:`MappingCancelled` is raised.
        n_images: the sequence length for progress (taken from ``len(records)`` when it has one).
        keep_trace: keep the per-image trace.
        verify_cache: (query, candidate) → inliers, shared between the runs of a sweep.
    """
    mapper = HTMapper(params, distance, verifier, knn2, load_record, keep_trace, verify_cache)
    total = n_images if n_images is not None else (len(records) if isinstance(records, Sequence) else None)
    every = max(1, (total or 100_000) // 1000)
    t0 = time.perf_counter()
    for rec in records:
        if cancel is not None and cancel():
            raise MappingCancelled(f"mapping cancelled after {mapper.k} images")
        mapper.process(rec)
        if progress is not None and mapper.k % every == 0:
            progress(mapper.k, total)
    if progress is not None and mapper.k % every != 0:
        progress(mapper.k, total)
    result = mapper.result()
    result.stage_seconds["wall"] = time.perf_counter() - t0
    return result


def run_sweep(records: Sequence[ImageRecord] | Callable[[], Iterable[ImageRecord]], values: Iterable[int],
              params: HTMapParams = LAUNCH_DEFAULTS, *, progress: Callable[[int, int | None], None] | None = None,
              **kwargs: Any) -> dict[int, MappingResult]:
    """Map once per t_inliers value, sharing the description (the records) and the verifications.

    The mapping itself is re-run per value: a loop decision changes the active location and skips the
    new-location test, so every later location, likelihood and posterior depends on the threshold.
    What can be shared is a pure function of the image pair: the inliers of (query, candidate), cached
    across the runs (the dominant cost with real images).

    Args:
        records: a sequence (kept in memory) or a callable returning a fresh iterable per run.
        values: the t_inliers values (e.g. :meth:`HTMapParams.sweep_values`).
        progress: ``progress(done, total)`` over the whole sweep.
        kwargs: passed to :func:`run_mapping` (``distance``, ``verifier``, ...).
    """
    values = list(values)
    if not values:
        raise ConfError("a sweep needs at least one t_inliers value")
    cache: dict[tuple[int, int], tuple[int, int | None]] = {}
    n = len(records) if isinstance(records, Sequence) else kwargs.pop("n_images", None)
    out: dict[int, MappingResult] = {}
    for r, value in enumerate(values):
        seq = records if isinstance(records, Sequence) else records()

        def step(done: int, _total: int | None, r: int = r) -> None:
            if progress is not None:
                progress(r * (n or 0) + done, None if n is None else n * len(values))

        out[value] = run_mapping(seq, params.replace(t_inliers=value), progress=step, n_images=n,
                                 verify_cache=cache, **kwargs)
    return out
