"""HTMap end to end, as a job runs it: describe once, map once per sweep value, write, evaluate.

:func:`run_htmap` (docs/htmap_reference.md §1.1) describes every image once (the global descriptor, plus
FAST + ORB local features when verification or the TF-IDF likelihood needs them) in bounded worker processes,
maps the records once per sweep value (t_inliers, or t_loop when verification is off), writes each
run's files with :meth:`MappingResult.write` (byte-compatible with the reference, plus the trace), and
evaluates every run: location statistics, and against a ground truth HTMap's precision/recall, recall
at 100 % precision over the sweep, FPLC and distinctiveness. ``workdir/summary.json`` holds it all.

Memory: records with local features (about 44 kB per image at 1,000 keypoints) are spilled to
memory-mapped files in a temporary folder under ``workdir`` (removed at the end, also on errors), and
the mapper reads the verification candidate back from there (``load_record``); records without local
features (D float64 each) stay in memory. Each run's traces are kept only until its files are written
and its FPLC computed; what stays per run is img2loc (N,) and the loops.

Progress: describing takes 0–50 % (0–5 % when no pixels are read), mapping up to 95 %, writing and
evaluating the rest; the fraction never goes down. Cancel is polled between images in both steps and
raises :class:`MappingCancelled`; no ``summary.json`` is written then.
"""

from __future__ import annotations

import json
import math
import tempfile
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from odoviz_server.errors import ConfError, ParseError
from odoviz_server.htmap.describe import ChunkMap, DescribeConf, iter_describe
from odoviz_server.htmap.evaluate import evaluate_loops, fplc, location_stats, recall_at_100_precision
from odoviz_server.htmap.global_descriptors import GlobalDescriptor, make_global_descriptor
from odoviz_server.htmap.groundtruth import read_ground_truth
from odoviz_server.htmap.htmap_params import HTMapParams
from odoviz_server.htmap.local_features import LocalFeatureConf
from odoviz_server.htmap.loops import Loops
from odoviz_server.htmap.mapper import STAGES, MappingCancelled, MappingResult, run_mapping
from odoviz_server.htmap.records import ImageRecord
from odoviz_server.htmap.verify import knn2_hamming, verify_records
from odoviz_server.io.atomic import write_atomic
from odoviz_server.io.confined import ConfinedFiles
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS

SWEEP_PARAMS = ("t_inliers", "t_loop")
SUMMARY_FILE = "summary.json"
IMAGES_FILE = "htmap_images.txt"
_MAP_END = 0.95

Progress = Callable[[float, str], None]


class _Monotone:
    """Forwards ``(fraction, message)`` clamped to [0, 1] and never below the last value sent."""

    def __init__(self, progress: Progress | None) -> None:
        self.progress, self.last = progress, 0.0

    def __call__(self, fraction: float, message: str) -> None:
        self.last = max(self.last, min(1.0, max(0.0, fraction)))
        if self.progress is not None:
            self.progress(self.last, message)


class MemoryRecords:
    """Records kept in a list (those without local features: D float64 each)."""

    where = "memory"

    def __init__(self) -> None:
        self.items: list[ImageRecord] = []

    @contextmanager
    def writing(self) -> Iterator[None]:
        yield

    def add(self, rec: ImageRecord) -> None:
        self.items.append(rec)

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> ImageRecord:
        return self.items[i]

    def describe_seconds(self) -> dict[str, float]:
        """Summed record times: global description, detection, local description (dtimes order)."""
        t = np.array([r.times_s for r in self.items]).reshape(-1, 3).sum(axis=0)
        return {"global_desc": float(t[0]), "detect": float(t[1]), "local_desc": float(t[2])}


class SpilledRecords(MemoryRecords):
    """Records spilled to four flat files in ``folder`` and read back through memory maps, so the heap holds
    only (N,) offsets: the keypoints (K, 2) float32, responses (K,) float32, descriptors (K, 32) uint8 and
    global descriptors (D,) float64 of all images, concatenated in image order."""

    where = "disk"
    _PARTS = (("kp_xy", np.float32, (2,)), ("kp_response", np.float32, ()), ("desc", np.uint8, (32,)),
              ("gdesc", np.float64, ()))

    def __init__(self, folder: Path) -> None:
        super().__init__()
        self.folder = Path(folder)
        self.offsets = [0]
        self.meta: list[tuple[str, tuple[float, float, float]]] = []
        self.dim: int | None = None
        self._out: dict[str, BinaryIO] = {}
        self._maps: dict[str, np.ndarray] = {}

    @contextmanager
    def writing(self) -> Iterator[None]:
        self._out = {name: (self.folder / f"{name}.bin").open("wb") for name, _, _ in self._PARTS}
        try:
            yield
        finally:
            for f in self._out.values():
                f.close()
        for name, dtype, shape in self._PARTS:
            path = self.folder / f"{name}.bin"
            size = path.stat().st_size
            flat = np.memmap(path, dtype, "r") if size else np.zeros(0, dtype)
            self._maps[name] = flat.reshape(-1, *shape) if shape else flat

    def add(self, rec: ImageRecord) -> None:
        g = np.ascontiguousarray(rec.gdesc, np.float64).reshape(-1)
        if self.dim is not None and len(g) != self.dim:
            raise ConfError(f"image {rec.image_id} ({rec.name}): global descriptor of {len(g)} values, "
                            f"expected {self.dim}")
        self.dim = len(g)
        for name, dtype, _ in self._PARTS:
            self._out[name].write(np.ascontiguousarray(g if name == "gdesc" else getattr(rec, name), dtype).tobytes())
        self.offsets.append(self.offsets[-1] + rec.n_keypoints)
        self.meta.append((rec.name, rec.times_s))

    def __len__(self) -> int:
        return len(self.meta)

    def __getitem__(self, i: int) -> ImageRecord:
        a, b = self.offsets[i], self.offsets[i + 1]
        m, d = self._maps, self.dim or 0
        name, times = self.meta[i]
        return ImageRecord(i, name, np.array(m["gdesc"][i * d:(i + 1) * d]), np.array(m["kp_xy"][a:b]),
                           np.array(m["kp_response"][a:b]), np.array(m["desc"][a:b]), times)

    def describe_seconds(self) -> dict[str, float]:
        t = np.array([times for _, times in self.meta]).reshape(-1, 3).sum(axis=0)
        return {"global_desc": float(t[0]), "detect": float(t[1]), "local_desc": float(t[2])}


def run_htmap(images: Sequence[str | Path], *, names: Sequence[str] | None = None,
              bayer: str | Sequence[str | None] | None = None, descriptor: Mapping[str, Any],
              params: HTMapParams, sweep: Sequence[float] | None = None, verification: bool | None = None,
              workdir: Path, ground_truth: Path | None = None, margin: int = 10, t_ci: int = 5, workers: int = 1,
              progress: Progress | None = None, cancelled: Callable[[], bool] | None = None,
              log: Callable[[str], None] | None = None, sweep_param: str = "t_inliers",
              loops_format: str = "sparse", include_active: bool = False,
              map_chunks: ChunkMap | None = None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> dict[str, Any]:
    """Run HTMap on a sequence of images and evaluate it; returns the JSON-able summary.

    Args:
        images: absolute image paths in sampling order (image i = sampled pose i).
        names: (N,) names written to ``htmap_images.txt`` (default: the paths).
        bayer: one Bayer pattern, one per image (None entries: not raw), or None.
        descriptor: ``{"name": "phog" | "precomputed", **its parameters}`` (``make_global_descriptor``).
        params: the mapper's parameters; ``verification``, when given, overrides ``params.verification``.
        sweep: values of ``sweep_param`` to run (None: ``params``' own value only).
        workdir: where the files go (created; flat for a t_inliers sweep, one ``t_loop_<v>`` folder per
            run for a t_loop sweep).
        ground_truth: a ``loops_*.csv`` or ``groundtruth_*.mat`` over the same N images.
        margin, t_ci: evaluation margin (docs/htmap_reference.md §4.2) and continuity threshold.
        workers: describing processes. progress: ``(fraction, message)``. cancelled: polled between images.
        log: receives one line per step. sweep_param: ``t_inliers`` or ``t_loop`` (verification off only).
        loops_format: ``sparse`` or ``dense`` (a processed file is always written too).
        include_active: count the active location in FPLC.
        map_chunks: describes the images through it instead of ``workers`` processes (a job's
            ``env.map_chunks`` on a Ray cluster; the same records in the same order).
        max_pixels: the most pixels an image may have (``Settings.max_image_pixels``), read from its
            header before decoding; more is a LimitError naming the image and the setting.

    Raises:
        ConfError: bad parameters or sweep, no images. ParseError: a ground truth of another length.
        NotFoundError, ParseError: an unreadable image or descriptor file. MappingCancelled: on cancel.
    """
    t_start = time.perf_counter()
    report, say = _Monotone(progress), log or (lambda line: None)
    stop = cancelled or (lambda: False)
    paths = [Path(p) for p in images]
    if not paths:
        raise ConfError("HTMap needs at least one image")
    shown = _names(names, paths)
    base = params if verification is None else params.replace(verification=bool(verification))
    runs = sweep_runs(base, sweep, sweep_param)
    gdesc = _descriptor(descriptor)
    gt = _ground_truth(ground_truth, len(paths))
    local = base.verification or base.image_likelihood == "tfidf"
    conf = DescribeConf(gdesc, LocalFeatureConf(max_total_kps=base.max_total_kps) if local else None, max_pixels)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix=".htmap-records-", dir=workdir) as spill:
        t0 = time.perf_counter()
        share = 0.5 if conf.needs_pixels else 0.05
        records = _describe(paths, shown, conf, bayer, workers, Path(spill) if local else None, share, report, stop,
                            map_chunks)
        t_describe = time.perf_counter() - t0
        say(f"described {len(records)} images in {t_describe:.2f} s ({gdesc.name}"
            f"{', FAST + ORB' if local else ''}, {workers} worker(s))")
        done = _map_all(records, runs, gdesc, workdir, sweep_param, loops_format, gt, margin, t_ci,
                        include_active, share, report, stop, say)
    if stop():
        raise MappingCancelled("cancelled before the summary was written")
    t1 = time.perf_counter()
    write_atomic(workdir / IMAGES_FILE, "".join(f"{s}\n" for s in shown).encode())
    summary = _summary(done, runs, base, gdesc, gt, ground_truth, margin, t_ci, sweep_param, len(paths), records,
                       t_describe, workers, conf)
    summary["runtime_s"]["evaluate_and_write"] += time.perf_counter() - t1
    summary["runtime_s"]["total"] = time.perf_counter() - t_start
    write_atomic(workdir / SUMMARY_FILE, json.dumps(summary, indent=1, allow_nan=False).encode())
    report(1.0, "done")
    return summary


def sweep_runs(params: HTMapParams, sweep: Sequence[float] | None, sweep_param: str) -> list[tuple[Any, HTMapParams]]:
    """(value, parameters) per run, in the given order.

    Raises:
        ConfError: an unknown sweep parameter, repeated or invalid values, a t_loop sweep with verification
            on (t_loop is unused then), or several t_inliers values with verification off (identical runs).
    """
    if sweep_param not in SWEEP_PARAMS:
        raise ConfError(f"sweep_param must be one of {', '.join(SWEEP_PARAMS)}, got {sweep_param!r}")
    values = [getattr(params, sweep_param)] if sweep is None else list(sweep)
    if not values or len(set(values)) != len(values):
        raise ConfError(f"sweep: give distinct {sweep_param} values, got {values!r}")
    if sweep_param == "t_loop" and params.verification:
        raise ConfError("sweep: t_loop is used only with verification off; sweep t_inliers instead")
    if sweep_param == "t_inliers" and not params.verification and len(values) > 1:
        raise ConfError("sweep: with verification off t_inliers has no effect (a loop is posterior > t_loop); "
                        "sweep t_loop instead")
    return [(v, params.replace(**{sweep_param: v})) for v in values]


def _names(names: Sequence[str] | None, paths: list[Path]) -> list[str]:
    if names is None:
        return [str(p) for p in paths]
    if isinstance(names, str) or len(names) != len(paths):
        raise ConfError(f"names: expected {len(paths)} names, one per image")
    out = [str(s) for s in names]
    if any("\n" in s or "\r" in s for s in out):
        raise ConfError("names: a name may not hold a line break")
    return out


def _descriptor(spec: Mapping[str, Any]) -> GlobalDescriptor:
    if not isinstance(spec, Mapping) or not isinstance(spec.get("name"), str):
        raise ConfError(f"descriptor must be {{'name': 'phog' | 'precomputed', ...}}, got {spec!r}")
    return make_global_descriptor(spec["name"], {k: v for k, v in spec.items() if k != "name"})


def _ground_truth(path: Path | None, n: int) -> Loops | None:
    if path is None:
        return None
    # Resolved in the data root at submission; read confined to its folder so that a symlink
    # swapped in since then is refused, not followed (docs/parsers.md, "Opening files").
    gt = read_ground_truth(Path(path), ConfinedFiles(Path(path).parent, label="its folder"))
    if gt.n_images != n:
        raise ParseError(path, f"the ground truth covers {gt.n_images} images but HTMap runs on {n}")
    return gt


def _describe(paths: list[Path], names: list[str], conf: DescribeConf, bayer: str | Sequence[str | None] | None,
              workers: int, spill: Path | None, share: float, report: _Monotone,
              stop: Callable[[], bool], map_chunks: ChunkMap | None = None) -> MemoryRecords | SpilledRecords:
    """Every image's record, in order; spilled to ``spill`` when it holds local features."""
    store: MemoryRecords | SpilledRecords = MemoryRecords() if spill is None else SpilledRecords(spill)
    n = len(paths)

    def step(done: int, total: int) -> None:
        report(share * done / total, f"described {done}/{total} images")

    with store.writing():
        for rec in iter_describe(paths, conf, bayer, workers, progress=step, cancel=stop, map_chunks=map_chunks):
            store.add(replace(rec, name=names[rec.image_id]))
    if len(store) < n or stop():
        raise MappingCancelled(f"cancelled after describing {len(store)} of {n} images")
    return store


def _map_all(records: MemoryRecords | SpilledRecords, runs: list[tuple[Any, HTMapParams]], gdesc: GlobalDescriptor,
             workdir: Path, sweep_param: str, loops_format: str, gt: Loops | None, margin: int, t_ci: int,
             include_active: bool, share: float, report: _Monotone, stop: Callable[[], bool],
             say: Callable[[str], None]) -> list[dict[str, Any]]:
    """Map, write and evaluate each run; per run a JSON-ready entry (with the Loops under ``_loops``)."""
    cache: dict[tuple[int, int], tuple[int, int | None]] = {}  # (query, candidate) → inliers, shared
    n, out = len(records), []
    for r, (value, p) in enumerate(runs):
        lo = share + (_MAP_END - share) * r / len(runs)
        hi = share + (_MAP_END - share) * (r + 1) / len(runs)

        def step(done: int, _total: int | None, lo: float = lo, hi: float = hi, value: Any = value) -> None:
            report(lo + (hi - lo) * done / n, f"mapping ({sweep_param} = {value:g}): {done}/{n} images")

        result = run_mapping(_iterate(records), p, distance=gdesc,
                             verifier=verify_records if p.verification else None, knn2=knn2_hamming,
                             load_record=records.__getitem__ if p.verification else None, progress=step,
                             cancel=stop, n_images=n, verify_cache=cache if p.verification else None)
        if stop():
            raise MappingCancelled(f"cancelled after the run {sweep_param} = {value:g}")
        out.append(_write_and_evaluate(result, value, workdir, sweep_param, loops_format, gt, margin, t_ci,
                                       include_active))
        say(f"{sweep_param} = {value:g}: {result.n_locations} locations, {result.loops.count} loops, "
            f"mapped in {result.stage_seconds['wall']:.2f} s")
    return out


def _iterate(records: MemoryRecords | SpilledRecords) -> Iterator[ImageRecord]:
    for i in range(len(records)):
        yield records[i]


def _write_and_evaluate(result: MappingResult, value: Any, workdir: Path, sweep_param: str, loops_format: str,
                        gt: Loops | None, margin: int, t_ci: int, include_active: bool) -> dict[str, Any]:
    t0 = time.perf_counter()
    folder = workdir if sweep_param == "t_inliers" else workdir / f"t_loop_{value:g}"
    files = result.write(folder, loops_format=loops_format)
    entry: dict[str, Any] = {
        "run": value, "t_inliers": result.params.t_inliers, "folder": folder.relative_to(workdir).as_posix(),
        "files": {kind: path.relative_to(workdir).as_posix() for kind, path in files.items()},
        "n_locations": result.n_locations, "loop_count": result.loops.count,
        "stats": location_stats(result.img2loc, result.loops, t_ci),
        "stage_seconds": {k: result.stage_seconds.get(k, 0.0) for k in (*STAGES, "total", "wall")},
        "evaluation": None, "fplc": None, "_loops": result.loops}
    if gt is not None:
        entry["evaluation"] = evaluate_loops(result.loops, gt, margin)
        if result.traces is not None:
            entry["fplc"] = fplc(result.traces, result.img2loc, gt, margin, include_active).to_dict()
    entry["evaluate_and_write_s"] = time.perf_counter() - t0
    return entry


def _summary(done: list[dict[str, Any]], runs: list[tuple[Any, HTMapParams]], base: HTMapParams,
             gdesc: GlobalDescriptor, gt: Loops | None, gt_path: Path | None, margin: int, t_ci: int,
             sweep_param: str, n: int, records: MemoryRecords | SpilledRecords, t_describe: float, workers: int,
             conf: DescribeConf) -> dict[str, Any]:
    loops = {e["run"]: e.pop("_loops") for e in done}
    runtime: dict[str, Any] = {"describe_wall": t_describe, **records.describe_seconds(),
                               "mapping_wall": sum(e["stage_seconds"]["wall"] for e in done),
                               "evaluate_and_write": sum(e.pop("evaluate_and_write_s") for e in done)}
    for stage in STAGES:
        runtime[stage] = sum(e["stage_seconds"][stage] for e in done)
    sweep_eval = None if gt is None else recall_at_100_precision(loops, gt, margin)
    return {
        "n_images": n, "images_file": IMAGES_FILE, "verification": base.verification,
        "descriptor": {"name": gdesc.name, "dim": gdesc.dim, "metric": gdesc.metric, **_plain(gdesc.params())},
        "local_features": conf.local is not None, "records": records.where, "workers": workers,
        "params": base.to_dict(), "sweep": {"param": sweep_param, "values": [v for v, _ in runs]},
        "result_sets": [{"run": e["run"], "inliers": e["t_inliers"], "folder": e["folder"],
                         "files": sorted(e["files"].values())} for e in done],
        "runs": done, "ground_truth": None if gt_path is None else str(gt_path), "margin": margin, "t_ci": t_ci,
        "recall_at_100_precision": None if sweep_eval is None else sweep_eval["recall_at_100_precision"],
        "sweep_evaluation": sweep_eval, "runtime_s": runtime}


def _plain(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}
