"""The benchmarks' one timing helper: wall times of repeated calls, and what machine took them.

Every ``benchmarks/bench_*.py`` times through :func:`repeat` and prints :func:`machine` first, so
their figures are taken the same way (``time.perf_counter`` around each call, optional untimed
warm-up calls first, optional ``sync`` inside the timed span for asynchronous devices) and can be
compared across runs. Each benchmark keeps its own print format; :class:`Timed` gives it the times
in the unit it prints and their median, min and max.

Import it from a benchmark with the benchmarks folder on ``sys.path`` (a script run puts it there)::

    from timing import machine, repeat
    t = repeat(lambda: work(), runs=7, warmup=1)
    print(f"work: median {t.median_ms:.1f} ms, min {t.min_ms:.1f}, max {t.max_ms:.1f} over {t.runs} runs")
"""

from __future__ import annotations

import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar

T = TypeVar("T")


def _no_sync() -> None:
    return None


@dataclass(frozen=True)
class Timed(Generic[T]):
    """Wall times of ``runs`` timed calls, seconds, and the last call's result."""

    seconds: tuple[float, ...]
    result: T

    @property
    def runs(self) -> int:
        return len(self.seconds)

    @property
    def ms(self) -> list[float]:
        """Each call's wall time in milliseconds, in call order."""
        return [s * 1e3 for s in self.seconds]

    @property
    def median_s(self) -> float:
        return statistics.median(self.seconds)

    @property
    def median_ms(self) -> float:
        return self.median_s * 1e3

    @property
    def min_ms(self) -> float:
        return min(self.seconds) * 1e3

    @property
    def max_ms(self) -> float:
        return max(self.seconds) * 1e3


def repeat(fn: Callable[[], T], runs: int, *, warmup: int = 0, sync: Callable[[], None] = _no_sync) -> Timed[T]:
    """Call ``fn`` ``warmup`` times untimed, then ``runs`` times (at least once) timed.

    Args:
        fn: the work; its last result is kept (``Timed.result``).
        runs: timed calls (values below 1 count as 1).
        warmup: untimed calls first (first-use costs: imports, caches, JIT, page faults).
        sync: called after each call inside the timed span, e.g. ``torch.cuda.synchronize``, so
            asynchronous work is counted.
    """
    for _ in range(warmup):
        fn()
        sync()
    seconds = []
    while True:
        start = time.perf_counter()
        result = fn()
        sync()
        seconds.append(time.perf_counter() - start)
        if len(seconds) >= runs:
            return Timed(tuple(seconds), result)


def machine() -> str:
    """``nproc``, the CPU model and the Python and numpy versions, for the record."""
    import numpy as np

    model = platform.processor() or "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} CPUs ({model}), Python {platform.python_version()}, numpy {np.__version__}"


def times_ms(fn: Callable[[], object], runs: int, warmup: int = 1) -> list[float]:
    """Wall times in ms of ``runs`` calls of ``fn`` after ``warmup`` (default one) untimed calls."""
    return repeat(fn, runs, warmup=warmup).ms
