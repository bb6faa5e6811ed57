"""A small thread-safe LRU memo for values derived from loaded trajectories (prefix sums for sampling,
dense matches for locations). Trajectories are immutable and their ids change with the file, so a
value keyed by trajectory ids never goes stale; the LRU only bounds memory."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, TypeVar

T = TypeVar("T")


class Memo:
    """``get(key, compute)`` returns the memoised value of ``key``, computing it once.

    Concurrent callers of one missing key wait for the first to compute it (a per-key lock),
    so a slider hammering the sampling endpoint computes a trajectory's steps once.
    """

    def __init__(self, max_items: int = 64) -> None:
        self.max_items = max_items
        self._values: OrderedDict[Hashable, Any] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[Hashable, threading.Lock] = {}

    def get(self, key: Hashable, compute: Callable[[], T]) -> T:
        with self._lock:
            if key in self._values:
                self._values.move_to_end(key)
                return self._values[key]
            key_lock = self._key_locks.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._values:
                    return self._values[key]
            value = compute()
            with self._lock:
                self._values[key] = value
                while len(self._values) > self.max_items:
                    self._values.popitem(last=False)
                self._key_locks.pop(key, None)
            return value

    def __len__(self) -> int:
        return len(self._values)
