"""Stepping through poses and replaying them (docs/methods.md §5, "Animate").

* :func:`step_pose` is the pure rule: the next or previous pose of a sequence (the sampled poses,
  or all valid poses) from the current one, clamped or wrapped at the ends.
* :class:`Player` is one session's replay thread: it calls ``step()`` every ``delay`` until paused,
  until ``step()`` says there is nothing left, or until the session closes.

The folder "Animate" that drives them is animate_panel.py.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

log = logging.getLogger(__name__)

#: The shortest time between two replayed poses, milliseconds.
MIN_DELAY_MS = 10.0


def step_pose(sequence: np.ndarray, current: int | None, delta: int, wrap: bool = False) -> int | None:
    """The pose ``delta`` places after (or, negative, before) ``current`` in ``sequence``.

    Args:
        sequence: (K,) increasing pose positions to step over (e.g. a layer's sampled poses).
        current: the selected pose position, or None (no selection: +delta starts at the first pose,
            -delta at the last). A ``current`` not in the sequence steps from where it would sit.
        delta: places to move; 0 gives the pose itself (or its successor when it is not in the sequence).
        wrap: past the last pose go on from the first (and back); otherwise stop at the end.
    Returns:
        The new pose position, or None when the sequence is empty.
    """
    seq = np.asarray(sequence, np.int64)
    k = len(seq)
    if k == 0:
        return None
    if current is None:
        at = (delta - 1) if delta > 0 else (k + delta)
    else:
        left = int(np.searchsorted(seq, current, side="left"))
        exact = left < k and int(seq[left]) == current
        # Not in the sequence: "next" is the first one after it, "previous" the last one before it.
        at = left + delta if exact or delta <= 0 else left + delta - 1
    at = at % k if wrap else min(max(at, 0), k - 1)
    return int(seq[at])


class Player:
    """Calls ``step()`` every ``delay_s()`` seconds on a daemon thread while playing.

    ``step()`` returns False to stop (nothing to step over); ``on_stop()`` is then called from the
    thread. :meth:`close` stops for good (the session ended) and joins the thread.
    """

    def __init__(self, step: Callable[[], bool], delay_s: Callable[[], float],
                 on_stop: Callable[[], None] | None = None) -> None:
        self._step, self._delay_s, self._on_stop = step, delay_s, on_stop
        self._lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self.closed = False

    @property
    def playing(self) -> bool:
        thread = self._thread
        return thread is not None and thread.is_alive() and not self._halt.is_set()

    def play(self) -> bool:
        """Start replaying (no-op when already playing or closed); returns whether it plays."""
        with self._lock:
            if self.closed:
                return False
            if self._thread is not None and self._thread.is_alive():
                if not self._halt.is_set():
                    return True
                self._thread.join()  # paused but not yet out of its wait: let it finish
            self._halt = threading.Event()
            self._thread = threading.Thread(target=self._run, args=(self._halt,), name="odoviz-replay",
                                            daemon=True)
            self._thread.start()
            return True

    def pause(self) -> None:
        self._halt.set()

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop and wait for the thread (not when called from the thread itself)."""
        with self._lock:
            self.closed = True
            self._halt.set()
            thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout_s)

    def _run(self, halt: threading.Event) -> None:
        try:
            while not halt.wait(max(self._delay_s(), MIN_DELAY_MS / 1000.0)):
                if not self._step():
                    break
        except Exception:
            log.exception("viewer: replay step failed")
        finally:
            stopped_by_itself = not halt.is_set()
            halt.set()
            if stopped_by_itself and self._on_stop is not None and not self.closed:
                self._on_stop()
