"""A bound on password guessing: login attempts are counted per user name and per client address,
and over a budget further attempts are refused (HTTP 429 with ``Retry-After``) without checking the
password at all (docs/auth.md, "Failed logins").

Budgets are tiers of moving windows (the ``limits`` package, in memory, one process), so the wait
grows with the failures: the first tier (a handful a minute) costs a typo-prone user a minute, the
later ones (tens an hour, a hundred or more a day) hold a persistent guesser for up to a day. Every
attempt counts when it starts; a success then clears that user name's counters, so in effect a name's
budget is spent only by failures. The address's counters are never cleared (logging into one's own
account must not refill an attacker's budget from the same address), so its budget is larger.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence

from limits import RateLimitItem, parse_many
from limits.storage import MemoryStorage
from limits.strategies import MovingWindowRateLimiter

from odoviz_server.auth.errors import LoginThrottled

#: Failed logins one user name may have: 5 a minute, 20 an hour, 100 a day. A guesser is held to
#: about 100 tries a day per account; the owner who mistypes five times waits at most a minute.
PER_NAME = "5/minute;20/hour;100/day"
#: Login attempts one client address may make (over all names, successes included): more, since a
#: lab may sit behind one NAT address.
PER_ADDRESS = "20/minute;100/hour;500/day"


class LoginLimiter:
    """Failed-login budgets per user name and per client address.

    Args:
        per_name / per_address: ``limits`` rate strings, ``;``-separated tiers (e.g. ``"5/minute;20/hour"``).
    """

    def __init__(self, per_name: str = PER_NAME, per_address: str = PER_ADDRESS) -> None:
        self.per_name: Sequence[RateLimitItem] = parse_many(per_name)
        self.per_address: Sequence[RateLimitItem] = parse_many(per_address)
        self._lock, self._counting = threading.Lock(), threading.Lock()
        self._limiter: MovingWindowRateLimiter | None = None  # made on first use: its storage starts a timer

    @property
    def limiter(self) -> MovingWindowRateLimiter:
        with self._lock:
            if self._limiter is None:
                self._limiter = MovingWindowRateLimiter(MemoryStorage())
            return self._limiter

    def attempt(self, name: str, address: str | None) -> None:
        """Count one login attempt for ``name`` from ``address``, before its password is checked
        (so a burst of parallel guesses cannot all slip in before the first failure is counted).

        Raises:
            LoginThrottled: a budget is spent; ``retry_after`` is the seconds until every spent
                window frees a slot. The attempt is not counted then.
        """
        budgets, limiter = self._budgets(name, address), self.limiter
        with self._counting:  # test and count together: two logins never both pass for the last slot
            waits = [self._wait(item, key) for item, key in budgets if not limiter.test(item, key)]
            if waits:
                raise LoginThrottled(max(waits))
            for item, key in budgets:
                limiter.hit(item, key)

    def succeeded(self, name: str) -> None:
        """Clear the counters of ``name`` (its owner knows the password)."""
        for item in self.per_name:
            self.limiter.clear(item, _name_key(name))

    def _budgets(self, name: str, address: str | None) -> list[tuple[RateLimitItem, str]]:
        budgets = [(item, _name_key(name)) for item in self.per_name]
        return budgets + [(item, f"addr:{address or 'unknown'}") for item in self.per_address]

    def _wait(self, item: RateLimitItem, key: str) -> int:
        """Seconds until ``key`` has an attempt left under ``item`` (at least 1)."""
        reset_at = self.limiter.get_window_stats(item, key).reset_time
        return max(1, math.ceil(reset_at - time.time()))


def _name_key(name: str) -> str:
    # Names are matched case-sensitively by the store, but "Bob" and "bob" share a budget so that
    # varying the case buys a guesser nothing.
    return f"name:{name.casefold()}"
