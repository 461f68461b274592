"""Token-bucket rate limits for operator commands (REST and websocket).

A bucket holds at most ``burst`` tokens and refills at ``rate_per_s``; each command takes one.
:class:`RateLimiter` keeps one bucket per client key (a lease id, a token hash, an address) in
a bounded LRU table, so a flood of new keys cannot grow memory without bound.
The clock is injected (tests step it by hand).
"""

from __future__ import annotations

import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class RateLimit:
    """A sustained rate and a burst.

    Parameters
    ----------
    rate_per_s : float
        Tokens added per second (> 0, finite).
    burst : int
        Bucket size: commands allowed at once after a quiet spell (>= 1).
    """

    rate_per_s: float = 100.0
    burst: int = 200

    def __post_init__(self) -> None:
        rate = self.rate_per_s
        if isinstance(rate, bool) or not isinstance(rate, int | float) or not math.isfinite(rate):
            raise ValueError(f"rate_per_s must be a finite number > 0, got {rate!r}")
        if rate <= 0:
            raise ValueError(f"rate_per_s must be > 0, got {rate!r}")
        if isinstance(self.burst, bool) or not isinstance(self.burst, int) or self.burst < 1:
            raise ValueError(f"burst must be an integer >= 1, got {self.burst!r}")


class TokenBucket:
    """One client's bucket (not thread safe on its own; :class:`RateLimiter` locks)."""

    __slots__ = ("_at_s", "_tokens", "limit")

    def __init__(self, limit: RateLimit, now_s: float) -> None:
        self.limit = limit
        self._tokens = float(limit.burst)
        self._at_s = now_s

    def take(self, now_s: float) -> float:
        """Take one token: ``0.0`` if allowed, else the seconds until one is available."""
        elapsed = max(0.0, now_s - self._at_s)
        self._at_s = now_s
        self._tokens = min(float(self.limit.burst), self._tokens + elapsed * self.limit.rate_per_s)
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return 0.0
        return (1.0 - self._tokens) / self.limit.rate_per_s


class RateLimiter:
    """Buckets by client key, at most ``max_keys`` of them (least recently used forgotten).

    Parameters
    ----------
    limit : RateLimit
        Rate and burst of every bucket.
    max_keys : int
        Buckets kept; a forgotten key starts again with a full bucket.
    clock : callable
        Monotonic seconds.
    """

    def __init__(
        self,
        limit: RateLimit,
        *,
        max_keys: int = 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_keys < 1:
            raise ValueError(f"max_keys must be >= 1, got {max_keys!r}")
        self.limit = limit
        self.max_keys = max_keys
        self._clock = clock
        self._buckets: OrderedDict[str, TokenBucket] = OrderedDict()
        self._lock = threading.Lock()
        self.refused = 0

    def check(self, key: str) -> float:
        """Take a token for ``key``: ``0.0`` if allowed, else the retry delay in s."""
        now = self._clock()
        with self._lock:
            bucket = self._buckets.get(key)
            if bucket is None:
                bucket = TokenBucket(self.limit, now)
                self._buckets[key] = bucket
                if len(self._buckets) > self.max_keys:
                    self._buckets.popitem(last=False)
            else:
                self._buckets.move_to_end(key)
            wait_s = bucket.take(now)
            if wait_s > 0.0:
                self.refused += 1
            return wait_s

    def __len__(self) -> int:
        return len(self._buckets)
