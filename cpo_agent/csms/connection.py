"""Connections: who may open one (basic auth against the registry), how fast it may send (a token bucket per
connection, closed after a burst of drops), and the boundary every frame passes before the library routes it
(`services.ocpp.framing`, `services.ocpp.plausibility`): a refused frame is answered where OCPP-J answers it,
counted per charge point and reason, and logged at most once per 10 s. A charge point can end its own
connection, never the gateway."""

from __future__ import annotations

import asyncio
import base64
import logging

from ocpp.messages import MessageType
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from services.charge_points import verify_password
from services.ocpp.dialects import CALL_RESULT_ERROR, DIALECTS, SEND
from services.ocpp.framing import Frame, Refusal, check_schema, error_frame, parse_frame
from services.ocpp.plausibility import transaction_of

from .blocks import Blocks
from .handlers import HANDLERS, CsmsChargePoint
from .limits import RateLimitFilter, TokenBucket
from .state import Port

log = logging.getLogger("csms")
OCPP_LOG = logging.getLogger("csms.ocpp")
"""The ``ocpp`` library's own log lines for our connections (a handler's error, with its traceback): one line
per message template every 10 s, whatever a charge point sends."""
OCPP_LOG.addFilter(RateLimitFilter(interval_s=10.0))
PATH_PREFIX = "/ocpp/"
RATE_LIMIT_FRAMES_PER_S = 50.0
"""Default sustained inbound frames per second and connection (an accelerated day sends a few per step)."""
RATE_LIMIT_BURST = 200
"""Default inbound burst per connection; after that many frames dropped in a row the connection is closed."""


class Connections:
    def __init__(
        self, gateway: Blocks, *, rate_limit_frames_per_s: float = RATE_LIMIT_FRAMES_PER_S,
        rate_limit_burst: int = RATE_LIMIT_BURST,
    ) -> None:  # fmt: skip
        self.gateway, self.state = gateway, gateway.state
        self.rate_limit_frames_per_s, self.rate_limit_burst = rate_limit_frames_per_s, rate_limit_burst

    def port_at(self, path: str) -> Port | None:
        """The port of the charge point id in a connection path ``/ocpp/<id>`` (None for an unknown id)."""
        return self.state.by_id.get(path.removeprefix(PATH_PREFIX).strip("/"))

    def authenticate(self, path: str, authorization: str | None) -> tuple[Port | None, str]:
        """The port a connection request may open, or None and the reason (``unknown_charge_point``,
        ``no_credentials``, ``wrong_username``, ``wrong_password``)."""
        if not path.startswith(PATH_PREFIX):
            return None, "wrong_path"
        port = self.port_at(path)
        if port is None:
            return None, "unknown_charge_point"
        if authorization is None or not authorization.startswith("Basic "):
            return None, "no_credentials"
        try:
            username, _, password = base64.b64decode(authorization[6:], validate=True).decode().partition(":")
        except ValueError:
            return None, "no_credentials"
        if username != port.cp_id:
            return None, "wrong_username"
        if not verify_password(port.entry, password):
            return None, "wrong_password"
        return port, "ok"

    def handler(self, port: Port, connection: ServerConnection, subprotocol: str) -> CsmsChargePoint:
        """The library's charge point of ``subprotocol`` on ``connection``, handing what it hears to the gateway."""
        timeout_s = self.gateway.smart_charging.profile_timeout_s
        handler = HANDLERS[subprotocol](port.cp_id, connection, response_timeout=timeout_s, logger=OCPP_LOG)
        handler.gateway, handler.port, handler.dialect = self.gateway, port, DIALECTS[subprotocol]
        return handler

    async def serve(self, port: Port, connection: ServerConnection) -> None:
        """Run one charge point's connection until it closes; the port keeps its session afterwards. Every frame
        goes through `receive`; beyond the inbound rate limit frames are dropped (counted), and after
        ``rate_limit_burst`` dropped in a row the connection is closed (1008)."""
        cp_id, counts = port.cp_id, self.state.counts
        if connection.subprotocol not in HANDLERS:
            counts.refused["no_ocpp_subprotocol"] += 1
            await connection.close(1002, "no OCPP subprotocol: offer ocpp2.1 or ocpp2.0.1")
            return
        handler = self.handler(port, connection, connection.subprotocol)
        previous = port.websocket
        port.connection, port.websocket, port.dialect = handler, connection, handler.dialect
        if previous is not None:  # the same charge point again: the new connection wins
            counts.closed[(cp_id, "replaced")] += 1
            await previous.close(1000, "replaced by a new connection")
        log.info("%s connected (%s)%s", cp_id, handler.dialect.subprotocol, " with an EV session" * bool(port.session))
        bucket = TokenBucket(self.rate_limit_frames_per_s, self.rate_limit_burst)
        dropped, closing = 0, None
        try:
            async for raw in connection:
                if closing is not None:  # read on, unanswered, so that the peer's close frame is seen
                    continue
                if not bucket.take():
                    dropped += 1
                    counts.rejected[(cp_id, "rate_limited")] += 1
                    self.state.refusals.warning((cp_id, "rate_limited"), "%s: inbound rate limit, frames dropped",
                                                cp_id)  # fmt: skip
                    if dropped >= self.rate_limit_burst:
                        counts.closed[(cp_id, "rate_limited")] += 1
                        log.warning("%s: %d frames over the rate limit in a row, connection closed", cp_id, dropped)
                        closing = asyncio.create_task(connection.close(1008, "inbound rate limit exceeded"))
                    continue
                dropped = 0
                await self.receive(handler, connection, raw)
        except ConnectionClosed:
            pass
        except Exception:  # a charge point can end its own connection, never the gateway
            log.exception("%s: connection ended by an error", cp_id)
        finally:
            if port.connection is handler:
                port.connection = port.websocket = None
                log.info("%s disconnected; its session is kept", cp_id)

    async def receive(self, handler: CsmsChargePoint, connection: ServerConnection, raw: str | bytes) -> None:
        """Screen one frame at the boundary, then hand it to the library's routing."""
        port, counts = handler.port, self.state.counts
        frame: Frame | None = None
        try:
            frame = parse_frame(raw, dialect=handler.dialect)
            if frame.message_type in (SEND, CALL_RESULT_ERROR):
                # OCPP 2.1: neither is answered; the CSMS handles no SEND message, and a CALLRESULTERROR is
                # about an answer it gave (nothing to undo).
                kind = "send" if frame.message_type == SEND else "call_result_error"
                counts.requests[(port.cp_id, frame.action or kind, "ignored")] += 1
                return
            register = self.screen(handler, frame)
        except Refusal as refusal:
            self.refused(port, frame, refusal)
            if refusal.answer:
                counts.malformed[(port.cp_id, refusal.code)] += 1
                await connection.send(error_frame(refusal.unique_id, refusal.code, refusal.description))
            return
        await handler.route_message(raw)
        if frame.message_type == MessageType.Call:
            counts.requests[(port.cp_id, str(frame.action), "ok")] += 1
            self.accepted(port, frame, register)

    def screen(self, handler: CsmsChargePoint, frame: Frame) -> float | None:
        """A CALL's action, schema and plausibility (`Refusal` if any fails); the energy register it carries."""
        if frame.message_type != MessageType.Call:
            return None
        assert frame.action is not None
        dialect = handler.dialect
        if frame.action not in dialect.handled:
            defined = frame.action in dialect.actions
            what = "not handled by this CSMS" if defined else f"no {dialect.subprotocol} action"
            raise Refusal(
                "NotImplemented" if defined else "NotSupported",
                f"{frame.action} is {what}",
                reason="not_implemented" if defined else "not_supported",
                unique_id=frame.unique_id,
            )
        check_schema(frame, dialect=dialect)
        now = self.state.clock.now() if self.state.clock.knows_time else None
        transaction = transaction_of(frame.payload)
        owner = self.gateway.transactions.owner_of(transaction)
        if owner is not None and owner != handler.port.cp_id:
            raise Refusal(
                "SecurityError", f"transaction {transaction} is not one of this charge point's",
                reason="foreign_transaction", unique_id=frame.unique_id,
            )  # fmt: skip
        return self.state.plausibility.check(frame.action, frame.payload, now=now, unique_id=frame.unique_id,
                                             charge_point=handler.port.cp_id)  # fmt: skip

    def refused(self, port: Port, frame: Frame | None, refusal: Refusal) -> None:
        counts = self.state.counts
        counts.rejected[(port.cp_id, refusal.reason)] += 1
        if frame is not None and frame.message_type == MessageType.Call:
            counts.requests[(port.cp_id, str(frame.action), refusal.code)] += 1
        self.state.refusals.warning((port.cp_id, refusal.reason), "%s: frame refused (%s): %s", port.cp_id,
                                    refusal.reason, refusal.description)  # fmt: skip

    def accepted(self, port: Port, frame: Frame, register: float | None) -> None:
        """A handled frame's energy register, remembered for the transaction (forgotten once it ended)."""
        plausibility, cp_id = self.state.plausibility, port.cp_id
        transaction = transaction_of(frame.payload)
        if frame.action == "TransactionEvent" and transaction is not None:
            ended = frame.payload.get("eventType") == "Ended"
            plausibility.accept_register(transaction, register, ended=ended, charge_point=cp_id)
        elif frame.action == "MeterValues" and port.session is not None:
            plausibility.accept_register(port.session.transaction_id, register, charge_point=cp_id)


__all__ = ["PATH_PREFIX", "RATE_LIMIT_BURST", "RATE_LIMIT_FRAMES_PER_S", "Connections"]
