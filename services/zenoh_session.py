"""The zenoh side of every service: a client session behind the router, subscribers that never block zenoh's
threads, and liveliness tokens.

Measured with eclipse-zenoh 1.10: services must run in client mode behind a router; an unclosed session with
callback subscribers keeps the process alive (so `ZenohSession` is a context manager that always closes); a callback
must not block (it only puts the sample on a queue); multicast scouting is off and everything binds loopback.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

import zenoh

log = logging.getLogger(__name__)
WARMUP = b"V2GWARM"
"""Prefix of warm-up payloads: sent before the first step, dropped by every receiving `ZenohSession` unseen. The first
messages of a step's size on a new route take 10-30 ms through the router; warmed, the first step takes < 1 ms."""


@dataclass(frozen=True)
class TlsFiles:
    """What one end of a mutual-TLS link presents and trusts (files of `services.certs`)."""

    ca: Path
    """The deployment's CA: the only issuer either end accepts."""
    certificate: Path
    """This end's certificate; its common name is its identity for the router's access control."""
    key: Path
    """This end's private key."""

    @classmethod
    def named(cls, folder: Path, identity: str) -> TlsFiles:
        """Where the files of ``identity`` lie in a `services.certs` folder (not checked: it may be a container's)."""
        return cls(folder / "ca.pem", folder / f"{identity}.pem", folder / f"{identity}.key")

    @classmethod
    def of(cls, folder: Path, identity: str) -> TlsFiles:
        """The files of ``identity`` in a `services.certs` folder; `FileNotFoundError` names a missing one."""
        files = cls.named(folder, identity)
        for path in (files.ca, files.certificate, files.key):
            if not path.is_file():
                raise FileNotFoundError(f"{path} is missing: issue certificates with python -m services.certs")
        return files

    def link(self, side: str) -> dict[str, Any]:
        """The ``transport/link/tls`` section of a zenoh config for mutual TLS; ``side``: "listen" or "connect"."""
        link = {
            "root_ca_certificate": str(self.ca),
            f"{side}_certificate": str(self.certificate),
            f"{side}_private_key": str(self.key),
            "enable_mtls": True,
        }
        if side == "connect":  # the router must prove its name too, not only the deployment CA's signature
            link["verify_name_on_connect"] = True
        return link


def endpoints(text: str) -> list[str]:
    """The endpoints of a comma-separated list: one router, or the routers of a mesh, nearest first."""
    return [part.strip() for part in text.split(",") if part.strip()]


def config(
    *,
    mode: str,
    endpoint: str,
    retry_forever: bool = True,
    tls: TlsFiles | None = None,
) -> zenoh.Config:
    """A zenoh config: ``mode`` "client" connects to ``endpoint``; "router" listens on it. A client that does not
    ``retry_forever`` fails to open after 2 s without a router.

    With ``tls`` the link is mutual TLS (endpoints ``tls/...``): each end presents its certificate and accepts
    only the CA's; a client must enable mTLS itself or it sends no certificate. (The router's own configuration,
    access control included, is `services.router.router_config`.)
    """
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    # Several endpoints: the routers of a mesh, nearest first (a client takes the first that answers and goes to
    # another when its router is gone).
    listed = json.dumps(endpoints(endpoint))
    conf.insert_json5("listen/endpoints" if mode == "router" else "connect/endpoints", listed)
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls.link("listen" if mode == "router" else "connect")))
        conf.insert_json5("transport/link/protocols", '["tls"]')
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


DEFAULT_INBOX = 64
"""Samples kept per subscribed key before the oldest is dropped (a flood on one key cannot fill another's)."""
DEFAULT_MAX_PAYLOAD = 1 << 20
"""Largest payload a subscription accepts unless it states its own limit [bytes]."""


class Inboxes:
    """One bounded queue per subscribed key, read in turn: a flood on one key delays no other key, and what a
    full or oversize key drops is counted per key and reason (``inbox_full``, ``oversize``). The keys with samples
    wait in a ring of their own, so taking one costs the same however many keys are subscribed (an agent of many
    sites subscribes to five per site)."""

    def __init__(self) -> None:
        self._queues: dict[str, deque[Received]] = {}
        self._limits: dict[str, int] = {}
        self._order: deque[str] = deque()
        """The keys that have samples, each once, in the order they are served."""
        self._ready = threading.Condition()
        self.dropped: dict[str, Counter[str]] = {}

    def add(self, key: str, *, capacity: int, max_bytes: int) -> None:
        """Give ``key`` its own queue."""
        with self._ready:
            self._queues[key] = deque(maxlen=capacity)
            self._limits[key] = max_bytes

    def put(self, key: str, received: Received) -> None:
        """Queue a sample that arrived on subscription ``key``."""
        with self._ready:
            box = self._queues[key]
            if len(received.payload) > self._limits[key]:
                self.dropped.setdefault(key, Counter())["oversize"] += 1
                return
            if len(box) == box.maxlen:
                self.dropped.setdefault(key, Counter())["inbox_full"] += 1
            if not box:
                self._order.append(key)
            box.append(received)
            self._ready.notify()

    def get(self, timeout_s: float) -> Received | None:
        """The oldest sample of the next key in turn that has one, or None after ``timeout_s``."""
        deadline = time.monotonic() + max(timeout_s, 0.0)
        with self._ready:
            while True:
                if self._order:
                    key = self._order.popleft()
                    box = self._queues[key]
                    received = box.popleft()
                    if box:  # more of this key: its turn comes again after the others'
                        self._order.append(key)
                    return received
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._ready.wait(remaining)

    def qsize(self) -> int:
        """Samples waiting over every key."""
        with self._ready:
            return sum(len(box) for box in self._queues.values())


class ZenohSession:
    """One client session; every subscription feeds its own bounded inbox (`Inboxes`), read by `next`."""

    def __init__(
        self, endpoint: str, *, mode: str = "client", retry_forever: bool = True, tls: TlsFiles | None = None
    ) -> None:
        self.endpoint = endpoint
        self.mode = mode
        self.retry_forever = retry_forever
        self.tls = tls
        self.inbox = Inboxes()
        self._session: Any = None
        self._publishers: dict[str, Any] = {}
        self._keep: list[Any] = []
        self._tokens: dict[str, list[Any]] = {}

    def __enter__(self) -> ZenohSession:
        conf = config(mode=self.mode, endpoint=self.endpoint, retry_forever=self.retry_forever, tls=self.tls)
        self._session = zenoh.open(conf)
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
        self._tokens.clear()
        self._publishers.clear()
        self._session.close()
        self._session = None

    def subscribe(self, key: str, *, capacity: int = DEFAULT_INBOX, max_bytes: int = DEFAULT_MAX_PAYLOAD) -> None:
        """Queue every sample of ``key`` (warm-up payloads excepted) in its own inbox of ``capacity`` samples;
        payloads over ``max_bytes`` are dropped and counted."""
        inbox = self.inbox
        inbox.add(key, capacity=capacity, max_bytes=max_bytes)

        def on_sample(sample: Any) -> None:
            payload = sample.payload.to_bytes()
            if not payload.startswith(WARMUP):
                inbox.put(key, Received(str(sample.key_expr), payload, time.monotonic(), time.time_ns()))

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
        """Declare a liveliness token: others see this service alive until it closes, is killed or `withdraw`s it."""
        token = self._session.liveliness().declare_token(key)
        self._keep.append(token)
        self._tokens.setdefault(key, []).append(token)

    def withdraw(self, key: str) -> None:
        """Undeclare this session's liveliness tokens on ``key`` (an agent that stands by after deciding)."""
        for token in self._tokens.pop(key, []):
            self._keep.remove(token)
            token.undeclare()

    def alive(self, key: str, *, timeout_s: float = 1.0) -> bool:
        """Whether a liveliness token matching ``key`` exists."""
        return any(reply.ok is not None for reply in self._session.liveliness().get(key, timeout=timeout_s))

    def alive_keys(self, key: str, *, timeout_s: float = 1.0) -> set[str]:
        """The liveliness tokens matching ``key`` (a wildcard: one query for many sites' tokens)."""
        replies = self._session.liveliness().get(key, timeout=timeout_s)
        return {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}

    def next(self, *, timeout_s: float) -> Received | None:
        """The next received sample (keys in turn), or None after ``timeout_s``."""
        return self.inbox.get(timeout_s)

    @property
    def dropped(self) -> dict[str, Counter[str]]:
        """Samples dropped before decoding, per subscribed key and reason."""
        return self.inbox.dropped
