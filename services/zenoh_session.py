"""The zenoh side of every service: a client session behind the router, subscribers that never block zenoh's
threads, and liveliness tokens.

Measured with eclipse-zenoh 1.10: services must run in client mode behind a router; an unclosed session with
callback subscribers keeps the process alive (so `ZenohSession` is a context manager that always closes); a callback
must not block (it only puts the sample on a queue); multicast scouting is off and everything binds loopback.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import zenoh

log = logging.getLogger(__name__)
WARMUP = b"V2GWARM"
"""Prefix of warm-up payloads: sent before the first step, dropped by every receiving `ZenohSession` unseen. The first
messages of a step's size on a new route take 10-30 ms through the router; warmed, the first step takes < 1 ms."""


def config(*, mode: str, endpoint: str, retry_forever: bool = True) -> zenoh.Config:
    """A zenoh config: ``mode`` "client" connects to ``endpoint``; "router" listens on it. A client that does not
    ``retry_forever`` fails to open after 2 s without a router."""
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    if mode == "client" and retry_forever:
        # A service started before the router, or a router restart, must not end the service.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    elif mode == "client":
        conf.insert_json5("connect/timeout_ms", "2000")
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


@dataclass(frozen=True)
class Received:
    """A sample taken from a subscription."""

    key: str
    payload: bytes
    at: float
    """time.monotonic() on arrival."""
    wall_ns: int = 0
    """time.time_ns() on arrival, to compare with a sender's wall clock on the same machine."""


class ZenohSession:
    """One client session; every subscription feeds the same inbox queue."""

    def __init__(self, endpoint: str, *, mode: str = "client", retry_forever: bool = True) -> None:
        self.endpoint = endpoint
        self.mode = mode
        self.retry_forever = retry_forever
        self.inbox: queue.Queue[Received] = queue.Queue()
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._keep: list[Any] = []

    def __enter__(self) -> ZenohSession:
        self._session = zenoh.open(config(mode=self.mode, endpoint=self.endpoint, retry_forever=self.retry_forever))
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare every handle and close the session (idempotent)."""
        if self._session is None:
            return
        for handle in self._keep:
            try:
                handle.undeclare()
            except Exception:  # a handle may already be gone when the router is down
                log.debug("undeclare failed", exc_info=True)
        self._keep.clear()
        self._publishers.clear()
        self._session.close()
        self._session = None

    def subscribe(self, key: str) -> None:
        """Put every sample of ``key`` (warm-up payloads excepted) on the inbox."""
        inbox = self.inbox

        def on_sample(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            if not payload.startswith(WARMUP):
                inbox.put(Received(str(sample.key_expr), payload, time.monotonic(), time.time_ns()))

        self._keep.append(self._session.declare_subscriber(key, on_sample))

    def declare(self, *keys: str) -> None:
        """Declare publishers ahead of the first step, so that no step pays for the declaration."""
        for key in keys:
            if key not in self._publishers:
                self._publishers[key] = self._session.declare_publisher(key)

    def publish(self, key: str, payload: bytes) -> None:
        """Put ``payload`` on ``key``."""
        self.declare(key)
        self._publishers[key].put(payload)

    def warm(self, key: str, *, size: int, count: int = 3) -> None:
        """Send ``count`` warm-up payloads of ``size`` bytes on ``key`` (its subscribers should be up)."""
        for _ in range(count):
            self.publish(key, WARMUP + bytes(max(0, size - len(WARMUP))))
            time.sleep(0.01)

    def warm_when_alive(self, key: str, *, token: str, size: int, stop: Any, timeout_s: float = 120.0) -> None:
        """`warm` ``key`` from a background thread as soon as the service behind ``token`` is alive."""

        def run() -> None:
            deadline = time.monotonic() + timeout_s
            while not stop.is_set() and time.monotonic() < deadline:
                if self.alive(token, timeout_s=0.5):
                    self.warm(key, size=size)
                    return
                time.sleep(0.1)

        threading.Thread(target=run, name=f"warm {key}", daemon=True).start()

    def serve(self, key: str, payload: bytes) -> None:
        """Answer queries on ``key`` with ``payload`` (for late joiners)."""

        def on_query(query: Any) -> None:
            query.reply(key, payload)

        self._keep.append(self._session.declare_queryable(key, on_query))

    def query(self, key: str, *, timeout_s: float) -> bytes | None:
        """The first reply to a query on ``key``, or None within ``timeout_s``."""
        for reply in self._session.get(key, timeout=timeout_s):
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
        return None

    def announce(self, key: str) -> None:
        """Declare a liveliness token: others see this service alive until it closes or is killed."""
        self._keep.append(self._session.liveliness().declare_token(key))

    def alive(self, key: str, *, timeout_s: float = 1.0) -> bool:
        """Whether a liveliness token matching ``key`` exists."""
        return any(reply.ok is not None for reply in self._session.liveliness().get(key, timeout=timeout_s))

    def next(self, *, timeout_s: float) -> Received | None:
        """The next received sample, or None after ``timeout_s``."""
        try:
            return self.inbox.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None
