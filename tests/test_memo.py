"""The derived-value memo: computes once per key, also under concurrency, and bounds its size."""

from __future__ import annotations

import threading
import time

from odoviz_server.model.memo import Memo


def test_computes_once_and_evicts_the_oldest():
    memo = Memo(max_items=2)
    calls: list[str] = []
    for key in ("a", "a", "b", "c", "a"):
        memo.get(key, lambda key=key: calls.append(key) or key.upper())
    assert calls == ["a", "b", "c", "a"] and len(memo) == 2


def test_concurrent_callers_share_one_computation():
    memo = Memo()
    calls = []

    def slow():
        calls.append(1)
        time.sleep(0.05)
        return 42

    results = []
    threads = [threading.Thread(target=lambda: results.append(memo.get("k", slow))) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [42] * 8 and len(calls) == 1
