"""The OCPP-J websocket server: ``ws(s)://HOST:PORT/ocpp/<charge point id>``, HTTP basic auth per charge point
(security profile 2 with TLS, profile 1 without), subprotocols ``ocpp2.1`` and ``ocpp2.0.1``."""

from __future__ import annotations

import logging
import ssl
from http import HTTPStatus
from pathlib import Path

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.http11 import Request, Response

from .gateway import SUBPROTOCOLS, Gateway

log = logging.getLogger("csms")

REFUSAL_STATUS = {"wrong_path": HTTPStatus.NOT_FOUND, "unknown_charge_point": HTTPStatus.NOT_FOUND}
"""An unknown charge point id gets 404; missing or wrong credentials 401 (OCPP-J)."""


def server_tls(certificate: Path, key: Path) -> ssl.SSLContext:
    """TLS 1.2+ with the CSMS's certificate (charge points trust the deployment's CA)."""
    context = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    context.load_cert_chain(certificate, key)
    return context


async def start_server(
    gateway: Gateway, *, host: str, port: int, tls: ssl.SSLContext | None, max_frame_bytes: int = 65536
) -> Server:
    """Listen for charge points; every connection is authenticated before the websocket opens."""

    def process_request(connection: ServerConnection, request: Request) -> Response | None:
        found, reason = gateway.authenticate(request.path, request.headers.get("Authorization"))
        if found is None:
            gateway.counts.refused[reason] += 1
            log.warning("refused %s from %s: %s", request.path, connection.remote_address, reason)
            status = REFUSAL_STATUS.get(reason, HTTPStatus.UNAUTHORIZED)
            response = connection.respond(status, f"{reason}\n")
            if status == HTTPStatus.UNAUTHORIZED:
                response.headers["WWW-Authenticate"] = 'Basic realm="csms", charset="UTF-8"'
            return response
        return None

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
        subprotocols=list(SUBPROTOCOLS),  # type: ignore[arg-type]
        process_request=process_request,
        max_size=max_frame_bytes,
        compression=None,  # OCPP frames are a few hundred bytes: per-message deflate costs more than it saves
        ping_interval=None,  # OCPP has its own Heartbeat; the simulated clock may pause the charge points
    )
