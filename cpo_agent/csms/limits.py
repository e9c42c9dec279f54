"""Rate limits at the charge-point boundary: inbound frames per connection, failed logins per charge point id and
per source address, and log lines per charge point and reason, so that one charge point can neither flood the
gateway nor its log, and passwords cannot be guessed at line rate."""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = ["LogLimiter", "LoginThrottle", "RateLimitFilter", "TokenBucket"]


@dataclass
class TokenBucket:
    """``burst`` frames at once, then ``rate_per_s`` sustained; `take` says whether one more may pass."""

    rate_per_s: float
    burst: float
    clock: Callable[[], float] = time.monotonic
    tokens: float = field(init=False)
    at: float = field(init=False)

    def __post_init__(self) -> None:
        self.tokens, self.at = self.burst, self.clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.at) * self.rate_per_s)
        self.at = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


@dataclass
class LoginThrottle:
    """An increasing delay before refusing a login that failed recently for the same key (a charge point id, or
    a source address for ids the CSMS does not know, `cpo_agent.csms.server`): ``base_s`` after the first
    failure, doubling per failure up to ``max_s``; forgotten after ``forget_s`` without a failure. A successful
    login clears its id; it is never delayed."""

    base_s: float = 0.25
    max_s: float = 8.0
    forget_s: float = 300.0
    clock: Callable[[], float] = time.monotonic
    failures: dict[str, tuple[int, float]] = field(default_factory=dict)
    """Key (``id:<charge point id>`` or ``ip:<address>``) -> (failures, when the last happened)."""

    def delay_s(self, *keys: str) -> float:
        """Seconds to wait before answering a login with these keys (the longest of theirs)."""
        now, longest = self.clock(), 0.0
        for key in keys:
            count, at = self.failures.get(key, (0, 0.0))
            if count and now - at > self.forget_s:
                del self.failures[key]
                continue
            if count:
                longest = max(longest, min(self.base_s * 2 ** (count - 1), self.max_s))
        return longest

    def failed(self, *keys: str) -> None:
        now = self.clock()
        for key in keys:
            count, _ = self.failures.get(key, (0, 0.0))
            self.failures[key] = (count + 1, now)
        if len(self.failures) > 100_000:  # bounded: a scan of many ids cannot grow it without end
            oldest = sorted(self.failures, key=lambda k: self.failures[k][1])[: len(self.failures) // 2]
            for key in oldest:
                del self.failures[key]

    def succeeded(self, key: str) -> None:
        self.failures.pop(key, None)


@dataclass
class LogLimiter:
    """At most one log line per key (charge point, reason) every ``interval_s``; the next line says how many
    were suppressed in between."""

    log: logging.Logger
    interval_s: float = 10.0
    clock: Callable[[], float] = time.monotonic
    last: dict[tuple[str, str], tuple[float, int]] = field(default_factory=dict)

    def warning(self, key: tuple[str, str], message: str, *args: object) -> None:
        now = self.clock()
        at, suppressed = self.last.get(key, (-float("inf"), 0))
        if now - at < self.interval_s:
            self.last[key] = (at, suppressed + 1)
            return
        self.last[key] = (now, 0)
        if suppressed:
            message += f" ({suppressed} more like it in the last {self.interval_s:g} s not logged)"
        self.log.warning(message, *args)


class RateLimitFilter(logging.Filter):
    """A logging filter that passes one record per message template (``record.msg``) every ``interval_s``: for
    a library that logs with a traceback whatever its peer sends."""

    def __init__(self, interval_s: float = 10.0, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__()
        self.interval_s, self.clock = interval_s, clock
        self.last: dict[str, float] = {}

    def filter(self, record: logging.LogRecord) -> bool:
        now, key = self.clock(), str(record.msg)
        if now - self.last.get(key, -float("inf")) < self.interval_s:
            return False
        self.last[key] = now
        return True
