"""Describing an image sequence for HTMap: global descriptor + local features per image
(docs/htmap_reference.md §1.1 step 1).

Each image becomes an :class:`~odoviz_server.htmap.records.ImageRecord` with its global descriptor,
its FAST + ORB local features (unless turned off) and the three timings of HTMap's dtimes file, in its
order: (t_global_desc, t_detect, t_local_desc), seconds.

Images are read as the reference reads them, ``cv2.imread`` in BGR. A raw single-channel Bayer image
(RobotCar) is demosaiced first when its pattern is given (``odoviz_server.model.pose_images.load_image``), else it is
read as grey. Work is spread over worker processes in chunks, with at most two chunks per worker in
flight; records come back **in image order** (the reference writes dtimes rows in thread-completion
order, docs/htmap_reference.md §1.9 B5; image order makes the output reproducible). A progress callback sees
(done, total) after each record and a cancel check stops the run early.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from multiprocessing import get_context
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from odoviz_server.errors import ConfError, NotFoundError, ParseError
from odoviz_server.htmap.global_descriptors import GlobalDescriptor
from odoviz_server.htmap.local_features import LocalFeatureConf, local_features
from odoviz_server.htmap.records import ImageRecord
from odoviz_server.model.pose_images import check_pixels, load_image
from odoviz_server.settings import DEFAULT_MAX_IMAGE_PIXELS

Progress = Callable[[int, int], None]
Cancel = Callable[[], bool]
#: ``map(fn, items, chunk_size, cancel) -> fn(chunk) per chunk, in order`` (a job's ``env.map_chunks``).
ChunkMap = Callable[..., Iterator[object]]
#: Seconds between cancel checks while waiting for a worker.
_POLL_S = 0.1


@dataclass(frozen=True)
class DescribeConf:
    """What to compute per image.

    Attributes:
        gdesc: the global descriptor back end (picklable: it is sent once to every worker).
        local: local feature parameters, or None for none (geometric verification off).
        max_pixels: the most pixels (width x height, from the header) an image may have to be decoded
            (``Settings.max_image_pixels``; a job passes its server's); more is a LimitError.
    """

    gdesc: GlobalDescriptor
    local: LocalFeatureConf | None = field(default_factory=LocalFeatureConf)
    max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS

    @property
    def needs_pixels(self) -> bool:
        return self.gdesc.needs_pixels or self.local is not None


def read_bgr(path: Path, bayer: str | None = None, max_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> np.ndarray:
    """The image at ``path`` as (H, W, 3) BGR uint8: ``cv2.imread`` (colour), or demosaiced with the
    Bayer pattern ``bayer`` (``RGGB``, ``BGGR``, ``GBRG``, ``GRBG``) for raw mosaics. Its size is read
    from the header first: nothing over ``max_pixels`` is decoded.

    Raises:
        NotFoundError: no such file. ParseError: OpenCV cannot decode it (or its header is unreadable).
        ConfError: unknown pattern. LimitError: more than ``max_pixels`` pixels.
    """
    path = Path(path)
    if bayer is not None:
        return cv2.cvtColor(load_image(path, bayer, max_pixels), cv2.COLOR_RGB2BGR)
    if not path.is_file():
        raise NotFoundError(f"{path}: no such image file")
    check_pixels(path, max_pixels)
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise ParseError(path, "not an image OpenCV can decode")
    return image


def describe_image(path: Path | str, image_id: int, conf: DescribeConf, bayer: str | None = None) -> ImageRecord:
    """One image's record (``name`` = ``str(path)``); the image is read only when ``conf`` needs pixels."""
    name = str(path)
    image = read_bgr(Path(path), bayer, conf.max_pixels) if conf.needs_pixels else None
    try:
        t0 = time.perf_counter()
        gdesc = np.asarray(conf.gdesc.describe(image if conf.gdesc.needs_pixels else None, name, image_id),
                           np.float64)
        t_global = time.perf_counter() - t0
        if conf.local is None or image is None:
            return ImageRecord(image_id, name, gdesc, times_s=(t_global, 0.0, 0.0))
        lf = local_features(image, conf.local)
    except ParseError as e:
        if e.file != "<image>":
            raise
        raise ParseError(name, e.reason) from None  # the pixel functions do not know the file
    return ImageRecord(image_id, name, gdesc, lf.kp_xy, lf.kp_response, lf.desc,
                       (t_global, lf.t_detect_s, lf.t_describe_s))


def iter_describe(paths: Sequence[Path | str], conf: DescribeConf,
                  bayer: str | Sequence[str | None] | None = None, workers: int = 1, chunk_size: int = 8,
                  progress: Progress | None = None, cancel: Cancel | None = None,
                  mp_context: str = "spawn", map_chunks: ChunkMap | None = None) -> Iterator[ImageRecord]:
    """Records of ``paths`` (image_id = position in ``paths``), yielded in image order.

    Args:
        paths: the images, in sequence order.
        conf: what to compute.
        bayer: one Bayer pattern for all images, one per image (None entries: not raw), or None.
        workers: worker processes (1: in this process). chunk_size: images per task sent to a worker.
        progress: called as ``progress(done, total)`` after each record.
        cancel: polled between images (and while waiting for workers); True stops the run, which then
            yields no more records (the caller knows it cancelled).
        mp_context: multiprocessing start method ("spawn" is safe inside a threaded server).
        map_chunks: spreads the chunks instead of the process pool (a job's ``env.map_chunks`` on a
            Ray cluster, docs/cluster.md); ``workers`` is then unused. Same records, same order.

    Raises:
        ConfError: bad workers/chunk_size, or a bayer sequence of the wrong length.
        ParseError, NotFoundError: an image that cannot be read (the error names it).
    """
    patterns = _patterns(bayer, len(paths))
    if not isinstance(workers, int) or workers < 1 or not isinstance(chunk_size, int) or chunk_size < 1:
        raise ConfError(f"workers and chunk_size must be integers >= 1, got {workers!r}, {chunk_size!r}")
    jobs = [(i, str(p), b) for i, (p, b) in enumerate(zip(paths, patterns, strict=True))]
    serial = (workers == 1 and map_chunks is None) or not conf.needs_pixels or len(jobs) <= chunk_size
    if serial:
        records = _serial(jobs, conf, cancel)
    elif map_chunks is not None:
        records = _mapped(jobs, conf, chunk_size, cancel, map_chunks)
    else:
        records = _pooled(jobs, conf, workers, chunk_size, cancel, mp_context)
    for done, rec in enumerate(records, 1):
        yield rec
        if progress is not None:
            progress(done, len(jobs))


def describe_images(paths: Sequence[Path | str], conf: DescribeConf,
                    bayer: str | Sequence[str | None] | None = None, workers: int = 1, chunk_size: int = 8,
                    progress: Progress | None = None, cancel: Cancel | None = None,
                    mp_context: str = "spawn") -> list[ImageRecord]:
    """:func:`iter_describe` as a list (shorter than ``paths`` only when cancelled)."""
    return list(iter_describe(paths, conf, bayer, workers, chunk_size, progress, cancel, mp_context))


# -- execution ----------------------------------------------------------------------------------------
_Job = tuple[int, str, "str | None"]


class _Failed(NamedTuple):
    """A ParseError crossing the process boundary (its constructor does not survive pickling)."""

    file: str
    reason: str
    line: int | None
    field: str | None


def _serial(jobs: list[_Job], conf: DescribeConf, cancel: Cancel | None) -> Iterator[ImageRecord]:
    for i, path, bayer in jobs:
        if cancel is not None and cancel():
            return
        yield describe_image(path, i, conf, bayer)


_WORKER_CONF: DescribeConf | None = None


def _init_worker(conf: DescribeConf) -> None:
    global _WORKER_CONF
    _WORKER_CONF = conf
    cv2.setNumThreads(1)  # one process per core: OpenCV's own threads would only oversubscribe


def _describe_chunk(jobs: list[_Job]) -> list[ImageRecord] | _Failed:
    if _WORKER_CONF is None:  # pragma: no cover - set by the pool initializer
        raise RuntimeError("describe worker used without its initializer")
    return describe_chunk(_WORKER_CONF, jobs)


def describe_chunk(conf: DescribeConf, jobs: list[_Job]) -> list[ImageRecord] | _Failed:
    """The records of one chunk of ``(image_id, path, bayer)``; a ParseError as :class:`_Failed`."""
    try:
        return [describe_image(path, i, conf, bayer) for i, path, bayer in jobs]
    except ParseError as e:
        return _Failed(e.file, e.reason, e.line, e.field)


def _mapped(jobs: list[_Job], conf: DescribeConf, chunk_size: int, cancel: Cancel | None,
            map_chunks: ChunkMap) -> Iterator[ImageRecord]:
    for result in map_chunks(partial(describe_chunk, conf), jobs, chunk_size, cancel):
        if isinstance(result, _Failed):
            raise ParseError(result.file, result.reason, result.line, result.field)
        for rec in result:  # type: ignore[attr-defined]
            if cancel is not None and cancel():
                return
            yield rec


def _pooled(jobs: list[_Job], conf: DescribeConf, workers: int, chunk_size: int, cancel: Cancel | None,
            mp_context: str) -> Iterator[ImageRecord]:
    chunks = deque(jobs[i:i + chunk_size] for i in range(0, len(jobs), chunk_size))
    pool = ProcessPoolExecutor(workers, mp_context=get_context(mp_context), initializer=_init_worker,
                               initargs=(conf,))
    pending: deque[Future[list[ImageRecord] | _Failed]] = deque()
    try:
        while chunks or pending:
            while chunks and len(pending) < 2 * workers:  # bounded in flight: memory stays O(workers)
                pending.append(pool.submit(_describe_chunk, chunks.popleft()))
            result = _wait(pending.popleft(), cancel)
            if result is None:
                return
            if isinstance(result, _Failed):
                raise ParseError(result.file, result.reason, result.line, result.field)
            for rec in result:
                if cancel is not None and cancel():
                    return
                yield rec
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _wait(fut: Future[list[ImageRecord] | _Failed], cancel: Cancel | None) -> list[ImageRecord] | _Failed | None:
    """The chunk's result, or None once ``cancel`` says stop."""
    while True:
        if cancel is not None and cancel():
            return None
        try:
            return fut.result(timeout=_POLL_S)
        except TimeoutError:
            continue


def _patterns(bayer: str | Sequence[str | None] | None, n: int) -> list[str | None]:
    if bayer is None or isinstance(bayer, str):
        return [bayer] * n
    patterns = list(bayer)
    if len(patterns) != n:
        raise ConfError(f"bayer: {len(patterns)} patterns given for {n} images")
    return patterns
