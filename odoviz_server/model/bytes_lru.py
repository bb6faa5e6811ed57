"""A thread-safe LRU of encoded answers (JPEG, JSON) bounded by their total length in bytes.

Its users key entries by what makes the bytes (a file's identity, a trajectory's id and the
request's parameters), so an entry never goes stale: a changed input changes its key, and the
bound only limits memory (docs/limits.md).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable


class BytesLRU:
    """``get``/``put`` of byte strings, the least recently used dropped past ``max_bytes`` in all.

    Args:
        max_bytes: the most bytes the values may hold together; a value longer than that is not kept.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[Hashable, bytes] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, key: Hashable) -> bytes | None:
        with self._lock:
            data = self._items.get(key)
            if data is not None:
                self._items.move_to_end(key)
            return data

    def put(self, key: Hashable, data: bytes) -> None:
        if len(data) > self.max_bytes:
            return
        with self._lock:
            old = self._items.pop(key, None)
            self._bytes += len(data) - (len(old) if old is not None else 0)
            self._items[key] = data
            while self._bytes > self.max_bytes:
                _, dropped = self._items.popitem(last=False)
                self._bytes -= len(dropped)

    @property
    def nbytes(self) -> int:
        """Bytes held now."""
        with self._lock:
            return self._bytes

    def __len__(self) -> int:
        return len(self._items)
