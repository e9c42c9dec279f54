"""The OCPP-J websocket server: ``ws(s)://HOST:PORT/ocpp/<charge point id>``, HTTP basic auth per charge point
(security profile 2 with TLS, profile 1 without), subprotocols ``ocpp2.1`` and ``ocpp2.0.1``.

An unknown id, a missing or wrong password and a foreign username all get the same 401, so the answer does not
tell which charge point ids exist; only a path outside ``/ocpp/`` gets 404. A failed login delays the next answer
for that id and for that source address (`LoginThrottle`: 0.25 s doubling to 8 s), so passwords cannot be guessed
at line rate. A client that offers no OCPP subprotocol gets 400. Every refusal is counted by reason."""

from __future__ import annotations

import asyncio
import logging
import ssl
from collections.abc import Sequence
from http import HTTPStatus
from pathlib import Path

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import NegotiationError
from websockets.http11 import Request, Response
from websockets.typing import Subprotocol

from services.ocpp.dialects import SUBPROTOCOLS

from .gateway import Gateway
from .limits import LoginThrottle
from .state import Counts, Port

log = logging.getLogger("csms")

REFUSAL_STATUS = {"wrong_path": HTTPStatus.NOT_FOUND}
CLOSE_TIMEOUT_S = 2.0
"""How long the CSMS waits for a station's closing handshake at shutdown [s] (websockets' default is 10)."""
"""Only a path outside /ocpp/ gets 404; every refusal of a charge point's login is the same 401."""
MAX_PENDING_LOGINS = 64
"""Refused logins waiting out their throttle delay at once; beyond, a wrong login gets 429 at once (so that a
flood of wrong passwords holds no more sockets and tasks than this)."""
TLS12_CIPHERS = "ECDHE+AESGCM:ECDHE+CHACHA20"
"""TLS 1.2 suites offered: forward secrecy and AEAD only (no CBC); TLS 1.3's suites are all AEAD."""


def server_tls(certificate: Path, key: Path) -> ssl.SSLContext:
    """TLS 1.2+ with the CSMS's certificate (charge points trust the deployment's CA)."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.set_ciphers(TLS12_CIPHERS)
    context.load_cert_chain(certificate, key)
    return context


class GatewaySet:
    """The gateways of many sites behind one websocket server: a charge point's id, unique across the sites,
    picks the gateway of its site. Refusals before a site is known (unknown ids, throttled logins) are counted
    here, every other fact by the site's own gateway."""

    def __init__(self, gateways: Sequence[Gateway]) -> None:
        self.gateways = list(gateways)
        self.counts = Counts()
        self._owner = {cp_id: g for g in self.gateways for cp_id in g.by_id}

    def _gateway_at(self, path: str) -> Gateway | None:
        return self._owner.get(path.removeprefix("/ocpp/").strip("/"))

    def port_at(self, path: str) -> Port | None:
        gateway = self._gateway_at(path)
        return gateway.port_at(path) if gateway is not None else None

    def authenticate(self, path: str, authorization: str | None) -> tuple[Port | None, str]:
        # An unknown id gets the first gateway's answer: the same refusal, whichever site it claims.
        return (self._gateway_at(path) or self.gateways[0]).authenticate(path, authorization)

    async def serve(self, port: Port, connection: ServerConnection) -> None:
        gateway = self._owner[port.entry.charge_point_id]
        await gateway.serve(port, connection)


async def start_server(
    gateway: Gateway | GatewaySet,
    *,
    host: str,
    port: int,
    tls: ssl.SSLContext | None,
    max_frame_bytes: int = 65536,
    throttle: LoginThrottle | None = None,
    max_pending_logins: int = MAX_PENDING_LOGINS,
) -> Server:
    """Listen for charge points; every connection is authenticated before the websocket opens."""

    throttle = LoginThrottle() if throttle is None else throttle
    pending = [0]  # refusals waiting out their delay now

    async def process_request(connection: ServerConnection, request: Request) -> Response | None:
        """Credentials first: the real station's correct password is never delayed, whatever others tried in
        its name or from its address. A wrong answer waits the throttle's delay, keyed by the charge point id it
        claimed (by the source address only for an id the CSMS does not know), and at most
        ``max_pending_logins`` wait at once: beyond, a wrong login is refused at once (429, counted)."""
        found, reason = gateway.authenticate(request.path, request.headers.get("Authorization"))
        claimed = f"id:{request.path.removeprefix('/ocpp/').strip('/')}"
        if found is not None:
            throttle.succeeded(claimed)
            return None
        gateway.counts.refused[reason] += 1
        source = f"ip:{connection.remote_address[0] if connection.remote_address else '?'}"
        key = source if reason in ("unknown_charge_point", "wrong_path") else claimed
        delay = throttle.delay_s(key)
        throttle.failed(key)
        log.warning("refused %s from %s: %s", request.path[:80], connection.remote_address, reason)
        if delay > 0 and pending[0] >= max_pending_logins:
            gateway.counts.refused["login_overload"] += 1
            return connection.respond(HTTPStatus.TOO_MANY_REQUESTS, "too many failed logins, try later\n")
        if delay > 0:  # a recent failure for this id (or, unknown ids, from this address): answer later
            gateway.counts.refused["login_delayed"] += 1
            pending[0] += 1
            try:
                await asyncio.sleep(delay)
            finally:
                pending[0] -= 1
        status = REFUSAL_STATUS.get(reason, HTTPStatus.UNAUTHORIZED)
        response = connection.respond(status, "unauthorized\n" if status == HTTPStatus.UNAUTHORIZED else "not found\n")
        if status == HTTPStatus.UNAUTHORIZED:
            response.headers["WWW-Authenticate"] = 'Basic realm="csms", charset="UTF-8"'
        return response

    def select_subprotocol(connection: ServerConnection, offered: Sequence[Subprotocol]) -> Subprotocol | None:
        for name in SUBPROTOCOLS:
            if name in offered:
                return Subprotocol(name)
        gateway.counts.refused["no_ocpp_subprotocol"] += 1
        log.warning("refused %s: no OCPP subprotocol in %s", connection.remote_address, list(offered)[:5])
        raise NegotiationError(f"no OCPP subprotocol offered; expected one of {', '.join(SUBPROTOCOLS)}")

    async def handler(connection: ServerConnection) -> None:
        assert connection.request is not None
        found = gateway.port_at(connection.request.path)  # process_request has authenticated it
        assert found is not None
        await gateway.serve(found, connection)

    return await serve(
        handler,
        host,
        port,
        ssl=tls,
        subprotocols=[Subprotocol(name) for name in SUBPROTOCOLS],
        process_request=process_request,
        select_subprotocol=select_subprotocol,
        max_size=max_frame_bytes,
        compression=None,  # OCPP frames are a few hundred bytes: per-message deflate costs more than it saves
        ping_interval=None,  # OCPP has its own Heartbeat; the simulated clock may pause the charge points
        # A station that vanished (a half-open TCP link) answers no closing handshake: two seconds, not the
        # library's ten, so that the CSMS's close, its records' flush included, fits its exit deadline.
        close_timeout=CLOSE_TIMEOUT_S,
    )
