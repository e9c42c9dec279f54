"""The central system: OCPP 2.0.1 and 2.1 charge points in, the site's fleet telemetry and charging profiles out.

One `Port` per charger holds what the CSMS knows of it, apart from any connection: the EV session (transaction,
battery energy from the reported SoC, departure time from NotifyEVChargingNeeds, last reported power) stays when
the charge point disconnects, and is steered again when it reconnects. `Gateway.telemetry` turns the ports into the
`FleetTelemetry` the agent reads; `Gateway.steer` turns one step's `Setpoints` into a SetChargingProfile per running
transaction (a TxProfile in W for that step): discharge as the 2.1 ``setpoint`` where the charge point announced
bidirectional transfer, clipped at 0 (counted, with the reason) everywhere else.

Everything the gateway refuses is counted in `Counts` and logged: connections (unknown id, wrong password, no
OCPP subprotocol), malformed frames and schema violations (answered with a CALLERROR), profiles rejected or
unanswered, per charge point and reason. A charge point can end its own connection, never the gateway.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import math
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime, timedelta
from types import ModuleType
from typing import Any

import numpy as np
from ocpp import v16, v21, v201
from ocpp.exceptions import OCPPError
from ocpp.messages import MessageType
from ocpp.routing import after, on
from ocpp.v16.enums import Action as Action16
from ocpp.v21.enums import Action as Action21
from ocpp.v201.enums import Action as Action201
from websockets.asyncio.server import ServerConnection
from websockets.exceptions import ConnectionClosed

from services.charge_points import RegistryEntry, verify_password
from services.clock import ocpp_timestamp, parse_ocpp_timestamp
from services.id_tokens import IdTokenList
from services.schemas import Clock, FleetTelemetry, MeteredPower, Setpoints
from simulator.physics.fleet import EVParameters

from .boundary import (
    CALL_RESULT_ERROR,
    RATING_MARGIN,
    SEND,
    Frame,
    Plausibility,
    Refusal,
    check_schema,
    error_frame,
    parse_frame,
)
from .ledger import Ledger
from .limits import LogLimiter, RateLimitFilter, TokenBucket

log = logging.getLogger("csms")
OCPP_LOG = logging.getLogger("csms.ocpp")
"""The ``ocpp`` library's own log lines for our connections (a handler's error, with its traceback): one line
per message template every 10 s, whatever a charge point sends."""
OCPP_LOG.addFilter(RateLimitFilter(interval_s=10.0))
PROFILE_LEAD = timedelta(seconds=1)
"""How far before the charge point's clock a profile starts, so that it is active when it arrives."""
RATE_LIMIT_FRAMES_PER_S = 50.0
"""Default sustained inbound frames per second and connection (an accelerated day sends a few per step)."""
RATE_LIMIT_BURST = 200
"""Default inbound burst per connection; after that many frames dropped in a row the connection is closed."""

SUBPROTOCOLS = ("ocpp2.1", "ocpp2.0.1", "ocpp1.6")
"""Offered in order of preference; the charge point picks (OCPP-J: Sec-WebSocket-Protocol)."""
PATH_PREFIX = "/ocpp/"
BIDIRECTIONAL_TRANSFERS = {"AC_BPT", "AC_BPT_DER", "DC_BPT", "DC_ACDP_BPT"}
"""OCPP 2.1 energy transfer modes with bidirectional power transfer."""


class SimulatedClock:
    """The time the CSMS speaks: the simulated clock of the latest clock message, advanced between steps at the
    stack's pace (in accelerated runs every timestamp the CSMS sends is simulated time, so a charge point states
    its departure in that clock); before the first clock message, ``start`` (or the wall clock without one)."""

    def __init__(self, start: datetime | None, *, step_seconds: float) -> None:
        self.step_seconds = step_seconds
        self._base = start.astimezone(UTC) if start is not None else None
        self._base_at: float | None = None
        """When the last clock message came (None before the first: the day has not begun, time stands)."""
        self._step = timedelta(minutes=15)

    def on_clock(self, clock: Clock) -> None:
        self._base, self._base_at = clock.time.astimezone(UTC), time.monotonic()
        self._step = timedelta(minutes=clock.step_minutes)

    @property
    def knows_time(self) -> bool:
        """Whether a clock message came (before it, `now` is the configured start, a guess after a restart)."""
        return self._base_at is not None

    def now(self) -> datetime:
        if self._base is None:
            return datetime.now(UTC)
        if self.step_seconds <= 0 or self._base_at is None:
            return self._base
        elapsed = (time.monotonic() - self._base_at) / self.step_seconds
        return self._base + self._step * min(elapsed, 1.0)


@dataclass
class EVSession:
    """One EV's session at one port, as the charge point reported it."""

    transaction_id: str
    energy_kwh: float
    """Battery energy from the last reported SoC."""
    departure: datetime | None = None
    """From NotifyEVChargingNeeds; None: the end of the simulated day."""
    power_kw: float = 0.0
    """Last reported active power (import positive)."""
    started: datetime | None = None
    max_charge_kw: float | None = None
    """The EV's own charging limit from NotifyEVChargingNeeds (None: not announced)."""
    max_discharge_kw: float | None = None
    """The EV's own discharging limit (OCPP 2.1 V2X parameters; None: not announced)."""
    energy_amount_kwh: float | None = None
    """The energy the EV asked for in NotifyEVChargingNeeds."""
    capacity_kwh: float | None = None
    """The battery capacity the EV announced (DC parameters)."""
    id_token: str | None = None
    """The idToken the charge point presented for this transaction."""
    soc_pct: float | None = None
    """The last reported SoC: battery energy again once the EV announces its capacity."""
    authorized: bool = False
    """An accepted idToken authorized the session: only then does it get energy."""
    soc_start_pct: float | None = None
    """The SoC the transaction's first report gave."""
    import_start_wh: float | None = None
    """Energy.Active.Import.Register at the transaction's first report [Wh]."""
    import_wh: float | None = None
    """Energy.Active.Import.Register at the latest report [Wh]."""
    export_start_wh: float | None = None
    """Energy.Active.Export.Register at the transaction's first report [Wh] (V2G: energy fed back)."""
    export_wh: float | None = None
    """Energy.Active.Export.Register at the latest report [Wh]."""
    ended: datetime | None = None
    stop_reason: str | None = None
    last_seq_no: int | None = None

    @property
    def energy_charged_kwh(self) -> float:
        """Energy into the EV since the transaction started, from the station's import register."""
        if self.import_wh is None or self.import_start_wh is None:
            return 0.0
        return max(self.import_wh - self.import_start_wh, 0.0) / 1000.0

    @property
    def energy_discharged_kwh(self) -> float:
        """Energy out of the EV since the transaction started, from the station's export register."""
        if self.export_wh is None or self.export_start_wh is None:
            return 0.0
        return max(self.export_wh - self.export_start_wh, 0.0) / 1000.0


@dataclass
class Port:
    """What the CSMS knows of one charger, connected or not."""

    entry: RegistryEntry
    bus: int
    connection: CsmsChargePoint | None = None
    websocket: ServerConnection | None = None
    """The open websocket of ``connection`` (to close it when the charge point connects again)."""
    rating_kw: float | None = None
    """The EVSE's rating as the station reports it (GetVariables EVSE.Power, MaxSet); None: the site's."""
    station_clock: tuple[datetime, float] | None = None
    """The charge point's own clock: its latest timestamp (or the currentTime it was told at boot) and when that
    arrived (time.monotonic()); profiles are anchored in this clock (`station_now`)."""
    version: str | None = None
    bidirectional: bool = False
    session: EVSession | None = None
    arrived: bool = False
    """An EV plugged in since the last telemetry."""
    departed: bool = False
    """An EV left since the last telemetry."""
    connector_status: str = "Unknown"
    booted: bool = False


@dataclass
class Counts:
    """Every request and refusal, by charge point and reason (what /metrics exports)."""

    requests: Counter[tuple[str, str, str]] = field(default_factory=Counter)
    """(charge point, action, result) of every OCPP request either way."""
    refused: Counter[str] = field(default_factory=Counter)
    """Connections refused, by reason."""
    profile_failures: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, reason): SetChargingProfile Rejected, CALLERROR, unanswered, offline."""
    clipped: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, reason): discharge setpoints sent as 0 W."""
    authorizations: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, Accepted/Blocked/Invalid) of every idToken checked."""
    limited: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, limit): setpoints cut to the EVSE's rating or the EV's announced charge/discharge limit."""
    malformed: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, OCPP error code) of frames refused at the boundary (answered with a CALLERROR where
    OCPP-J answers the message type)."""
    rejected: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, reason) of every frame refused at the boundary (`cpo_agent.csms.boundary`) or dropped by
    the inbound rate limit (``rate_limited``)."""
    closed: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, reason) of connections the gateway closed (``rate_limited``, ``replaced``)."""


@dataclass(frozen=True)
class SteerReport:
    """What one step's steering did."""

    step: int
    sent: int
    accepted: int
    seconds: float


def profile_watts(profile: dict[str, Any]) -> float:
    """The power a TxProfile of `Gateway.profile` sets [W] (2.1 setpoint or limit, 1.6's one schedule)."""
    schedule = profile["charging_schedule"]
    period = (schedule[0] if isinstance(schedule, list) else schedule)["charging_schedule_period"][0]
    return float(period.get("setpoint", period.get("limit", 0.0)))


CALLS: dict[str, ModuleType] = {"ocpp2.0.1": v201.call, "ocpp2.1": v21.call, "ocpp1.6": v16.call}
"""The requests the CSMS sends, per subprotocol (the ``ocpp`` package's public modules)."""
RESULTS: dict[str, ModuleType] = {
    "ocpp2.0.1": v201.call_result,
    "ocpp2.1": v21.call_result,
    "ocpp1.6": v16.call_result,
}
"""The answers the CSMS gives, per subprotocol."""
ACTIONS: dict[str, set[str]] = {
    "ocpp2.0.1": {a.value for a in Action201},
    "ocpp2.1": {a.value for a in Action21},
    "ocpp1.6": {a.value for a in Action16},
}
"""Every action each version defines: an unhandled one is NotImplemented, any other NotSupported (OCPP-J)."""
HANDLED_2X = frozenset(
    {
        "BootNotification",
        "Heartbeat",
        "StatusNotification",
        "Authorize",
        "TransactionEvent",
        "MeterValues",
        "NotifyEVChargingNeeds",
    }
)
HANDLED_16 = frozenset(
    {"BootNotification", "Heartbeat", "StatusNotification", "Authorize", "StartTransaction", "StopTransaction",
     "MeterValues"}
)  # fmt: skip
HANDLED: dict[str, frozenset[str]] = {"ocpp2.0.1": HANDLED_2X, "ocpp2.1": HANDLED_2X, "ocpp1.6": HANDLED_16}
"""The requests a charge point may send, per version (each has an ``@on`` handler; a test checks they agree)."""


class CsmsHandlers:
    """The OCPP requests a charge point sends, for both versions (mixed into each version's ``ChargePoint``).

    Frames reach these handlers through the library's public ``route_message`` only after `Gateway.receive`
    has screened them (`cpo_agent.csms.boundary`), so the handlers skip the library's schema validation."""

    gateway: Gateway
    port: Port
    id: str
    version: str
    """The connection's subprotocol, ``ocpp2.0.1`` or ``ocpp2.1``."""

    @property
    def results(self) -> ModuleType:
        return RESULTS[self.version]

    @on("BootNotification", skip_schema_validation=True)
    def on_boot_notification(self, charging_station: dict[str, Any], reason: str, **_: Any) -> Any:
        log.info("%s boots (%s, %s %s)", self.id, reason, charging_station.get("vendor_name"), self.version)
        return self.results.BootNotification(**self.gateway.boot(self.port))

    @after("BootNotification")
    def after_boot_notification(self, **_: Any) -> Any:
        """Once the boot is answered: ask the station for its EVSE's rating (a coroutine the library runs on)."""
        connection = self.port.connection  # this handler, typed as the gateway holds it
        return None if connection is None else self.gateway.read_rating(self.port, connection)

    @on("Heartbeat", skip_schema_validation=True)
    def on_heartbeat(self, **_: Any) -> Any:
        return self.results.Heartbeat(current_time=ocpp_timestamp(self.gateway.clock.now()))

    @on("StatusNotification", skip_schema_validation=True)
    def on_status_notification(self, connector_status: str, timestamp: str, **_: Any) -> Any:
        self.port.connector_status = connector_status
        self.gateway.saw_clock(self.port, parse_ocpp_timestamp(timestamp))
        return self.results.StatusNotification()

    @on("Authorize", skip_schema_validation=True)
    def on_authorize(self, id_token: dict[str, Any], **_: Any) -> Any:
        return self.results.Authorize(id_token_info={"status": self.gateway.authorize(self.port, id_token)})

    @on("TransactionEvent", skip_schema_validation=True)
    async def on_transaction_event(
        self,
        event_type: str,
        timestamp: str,
        transaction_info: dict[str, Any],
        meter_value: list[dict[str, Any]] | None = None,
        id_token: dict[str, Any] | None = None,
        seq_no: int | None = None,
        offline: bool = False,
        trigger_reason: str | None = None,
        **_: Any,
    ) -> Any:
        moment = parse_ocpp_timestamp(timestamp)
        if not offline:  # an event queued while offline carries the time it happened, not the station's now
            self.gateway.saw_clock(self.port, moment)
        status = self.gateway.transaction_event(
            self.port, event_type, moment, transaction_info, meter_value, id_token,
            seq_no=seq_no, offline=offline, trigger=trigger_reason,
        )  # fmt: skip
        await self.gateway.ledger.durable()  # recorded before the station takes it as delivered
        return self.results.TransactionEvent(id_token_info={"status": status} if status else None)

    @on("MeterValues", skip_schema_validation=True)
    def on_meter_values(self, meter_value: list[dict[str, Any]], **_: Any) -> Any:
        self.gateway.saw_meter_clock(self.port, meter_value)
        if self.port.session is not None:
            self.gateway.read_meter(self.port, self.port.session, meter_value)
        return self.results.MeterValues()

    @on("NotifyEVChargingNeeds", skip_schema_validation=True)
    def on_notify_ev_charging_needs(self, charging_needs: dict[str, Any], **_: Any) -> Any:
        self.gateway.charging_needs(self.port, charging_needs, self.version)
        return self.results.NotifyEVChargingNeeds(status="Accepted")


class Csms201(CsmsHandlers, v201.ChargePoint):
    """An OCPP 2.0.1 connection."""


class Csms21(CsmsHandlers, v21.ChargePoint):
    """An OCPP 2.1 connection."""


def register_reading(timestamp: str, register_wh: float) -> list[dict[str, Any]]:
    """A 1.6 meterStart/meterStop as the meter value it is (the import register, Wh)."""
    sample = {"value": str(register_wh), "measurand": "Energy.Active.Import.Register", "unit": "Wh"}
    return [{"timestamp": timestamp, "sampled_value": [sample]}]


class Csms16Handlers:
    """The OCPP 1.6J requests, the installed base: boot, status, Authorize, Start/StopTransaction, MeterValues.
    The CSMS numbers 1.6 transactions itself; 1.6 announces no EV limits and no departure."""

    gateway: Gateway
    port: Port
    id: str
    version: str

    @on("BootNotification", skip_schema_validation=True)
    def on_boot_notification(self, charge_point_vendor: str, charge_point_model: str, **_: Any) -> Any:
        log.info("%s boots (%s %s, ocpp1.6)", self.id, charge_point_vendor, charge_point_model)
        return v16.call_result.BootNotification(**self.gateway.boot(self.port))

    @on("Heartbeat", skip_schema_validation=True)
    def on_heartbeat(self, **_: Any) -> Any:
        return v16.call_result.Heartbeat(current_time=ocpp_timestamp(self.gateway.clock.now()))

    @on("StatusNotification", skip_schema_validation=True)
    def on_status_notification(self, status: str, timestamp: str | None = None, **_: Any) -> Any:
        self.port.connector_status = status
        if timestamp:
            self.gateway.saw_clock(self.port, parse_ocpp_timestamp(timestamp))
        return v16.call_result.StatusNotification()

    @on("Authorize", skip_schema_validation=True)
    def on_authorize(self, id_tag: str, **_: Any) -> Any:
        status = self.gateway.authorize(self.port, {"id_token": id_tag})
        return v16.call_result.Authorize(id_tag_info={"status": status})

    @on("StartTransaction", skip_schema_validation=True)
    async def on_start_transaction(self, id_tag: str, timestamp: str, meter_start: int, **_: Any) -> Any:
        moment = parse_ocpp_timestamp(timestamp)
        self.gateway.saw_clock(self.port, moment)
        number = self.gateway.next_transaction_number()
        self.port.bidirectional = self.gateway.ocpp16_discharge
        status = self.gateway.transaction_event(
            self.port,
            "Started",
            moment,
            {"transaction_id": str(number)},
            register_reading(timestamp, meter_start),
            {"id_token": id_tag},
        )
        self.gateway.plausibility.accept_register(str(number), float(meter_start))
        await self.gateway.ledger.durable()
        return v16.call_result.StartTransaction(transaction_id=number, id_tag_info={"status": status})

    @on("StopTransaction", skip_schema_validation=True)
    async def on_stop_transaction(
        self, transaction_id: int, timestamp: str, meter_stop: int, reason: str | None = None, **_: Any
    ) -> Any:
        moment = parse_ocpp_timestamp(timestamp)
        self.gateway.saw_clock(self.port, moment)
        info = {"transaction_id": str(transaction_id), "stopped_reason": reason or "Local"}
        self.gateway.transaction_event(self.port, "Ended", moment, info, register_reading(timestamp, meter_stop))
        self.gateway.plausibility.accept_register(str(transaction_id), None, ended=True)
        await self.gateway.ledger.durable()
        return v16.call_result.StopTransaction()

    @on("MeterValues", skip_schema_validation=True)
    def on_meter_values(self, meter_value: list[dict[str, Any]], **_: Any) -> Any:
        self.gateway.saw_meter_clock(self.port, meter_value)
        if self.port.session is not None:
            self.gateway.read_meter(self.port, self.port.session, meter_value)
        return v16.call_result.MeterValues()


class Csms16(Csms16Handlers, v16.ChargePoint):
    """An OCPP 1.6J connection (security profile 2 as for 2.x: wss://, basic auth)."""


CsmsChargePoint = Csms201 | Csms21 | Csms16
HANDLERS: dict[str, type[Csms201] | type[Csms21] | type[Csms16]] = {
    "ocpp2.0.1": Csms201,
    "ocpp2.1": Csms21,
    "ocpp1.6": Csms16,
}


class TransactionNumbers:
    """OCPP 1.6 transaction ids are the CSMS's integers: one sequence for every site the CSMS serves (the records
    key transactions by id), counted on from the clock, so a restart does not hand out the same numbers again."""

    def __init__(self) -> None:
        self.last = int(time.time()) % 1_000_000_000

    def next(self) -> int:
        self.last += 1
        return self.last

    def seen(self, number: int) -> None:
        """A number already handed out (read back from the records): the next ones come after it."""
        self.last = max(self.last, number)


class Gateway:
    """The site as the CSMS sees it: one `Port` per registered charger, whatever is connected."""

    def __init__(
        self,
        registry: dict[str, RegistryEntry],
        *,
        site: str,
        charger_bus: np.ndarray,
        ev: EVParameters,
        clock: SimulatedClock,
        profile_timeout_s: float = 2.0,
        heartbeat_interval_s: int = 300,
        rate_limit_frames_per_s: float = RATE_LIMIT_FRAMES_PER_S,
        rate_limit_burst: int = RATE_LIMIT_BURST,
        rating_kw: float | None = None,
        id_tokens: IdTokenList | None = None,
        ocpp16_discharge: bool = False,
        ledger: Ledger | None = None,
        transaction_numbers: TransactionNumbers | None = None,
    ) -> None:
        self.site, self.ev, self.clock = site, ev, clock
        self.ledger = ledger or Ledger()
        """Where the facts go (`cpo_agent.csms.ledger`; records off: nowhere)."""
        self.ocpp16_discharge = ocpp16_discharge
        """Send 1.6 stations negative limits (a vendor convention, not OCPP's): off unless configured."""
        self.transaction_numbers = transaction_numbers or TransactionNumbers()
        """Where OCPP 1.6 transaction ids come from (shared by the gateways of one CSMS)."""
        self.id_tokens = id_tokens
        """The allow-list of idTokens; None: none configured, every token Invalid (no energy without one)."""
        self.rate_limit_frames_per_s, self.rate_limit_burst = rate_limit_frames_per_s, rate_limit_burst
        self.rating_kw = rating_kw if rating_kw is not None else max(ev.max_charge_kw, ev.max_discharge_kw)
        """The EVSE's rating [kW]: reported power beyond it + 10 % is refused."""
        self.plausibility = Plausibility(rating_kw=self.rating_kw)
        self.refusals = LogLimiter(log)
        self.profile_timeout_s, self.heartbeat_interval_s = profile_timeout_s, heartbeat_interval_s
        self.charger_ids = np.arange(charger_bus.size)
        self.charger_bus = charger_bus
        self.ports: dict[int, Port] = {}
        for entry in registry.values():
            if not 0 <= entry.charger_id < charger_bus.size:
                raise ValueError(f"{entry.charge_point_id}: charger {entry.charger_id} is not one of the site's")
            self.ports[entry.charger_id] = Port(entry, int(charger_bus[entry.charger_id]))
        self.by_id = {port.entry.charge_point_id: port for port in self.ports.values()}
        self.counts = Counts()
        self.last_clock: Clock | None = None
        self.ended_transactions: set[str] = set()
        """Transactions that ended in this run: a late event of one is recorded, never a new session."""

    # -- connections -------------------------------------------------------------------------------------------

    def port_at(self, path: str) -> Port | None:
        """The port of the charge point id in a connection path ``/ocpp/<id>`` (None for an unknown id)."""
        return self.by_id.get(path.removeprefix(PATH_PREFIX).strip("/"))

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
        if username != port.entry.charge_point_id:
            return None, "wrong_username"
        if not verify_password(port.entry, password):
            return None, "wrong_password"
        return port, "ok"

    async def serve(self, port: Port, connection: ServerConnection) -> None:
        """Run one charge point's connection until it closes; the port keeps its session afterwards. Every frame
        goes through `receive`; beyond the inbound rate limit frames are dropped (counted), and after
        ``rate_limit_burst`` dropped in a row the connection is closed (1008)."""
        cp_id = port.entry.charge_point_id
        version = connection.subprotocol
        if version not in HANDLERS:
            self.counts.refused["no_ocpp_subprotocol"] += 1
            await connection.close(1002, "no OCPP subprotocol: offer ocpp2.1 or ocpp2.0.1")
            return
        handler = HANDLERS[version](cp_id, connection, response_timeout=self.profile_timeout_s, logger=OCPP_LOG)
        handler.gateway, handler.port, handler.version = self, port, version
        previous = port.websocket
        port.connection, port.websocket, port.version = handler, connection, version
        if previous is not None:  # the same charge point again: the new connection wins
            self.counts.closed[(cp_id, "replaced")] += 1
            await previous.close(1000, "replaced by a new connection")
        log.info("%s connected (%s)%s", cp_id, version, " with an EV session" * bool(port.session))
        bucket = TokenBucket(self.rate_limit_frames_per_s, self.rate_limit_burst)
        dropped, closing = 0, None
        try:
            async for raw in connection:
                if closing is not None:  # read on, unanswered, so that the peer's close frame is seen
                    continue
                if not bucket.take():
                    dropped += 1
                    self.counts.rejected[(cp_id, "rate_limited")] += 1
                    self.refusals.warning((cp_id, "rate_limited"), "%s: inbound rate limit, frames dropped", cp_id)
                    if dropped >= self.rate_limit_burst:
                        self.counts.closed[(cp_id, "rate_limited")] += 1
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
        """Screen one frame at the boundary, then hand it to the library's routing; a refused frame is answered
        (where OCPP-J answers it), counted per charge point and reason, and logged at most once per 10 s."""
        port, cp_id = handler.port, handler.port.entry.charge_point_id
        frame: Frame | None = None
        register = None
        try:
            frame = parse_frame(raw, version=handler.version)
            if frame.message_type in (SEND, CALL_RESULT_ERROR):
                # OCPP 2.1: neither is answered; the CSMS handles no SEND message, and a CALLRESULTERROR is
                # about an answer it gave (nothing to undo).
                kind = "send" if frame.message_type == SEND else "call_result_error"
                self.counts.requests[(cp_id, frame.action or kind, "ignored")] += 1
                return
            if frame.message_type == MessageType.Call:
                assert frame.action is not None
                if frame.action not in HANDLED[handler.version]:
                    defined = frame.action in ACTIONS[handler.version]
                    what = "not handled by this CSMS" if defined else f"no {handler.version} action"
                    raise Refusal(
                        "NotImplemented" if defined else "NotSupported",
                        f"{frame.action} is {what}",
                        reason="not_implemented" if defined else "not_supported",
                        unique_id=frame.unique_id,
                    )
                check_schema(frame, version=handler.version)
                now = self.clock.now() if self.clock.knows_time else None
                register = self.plausibility.check(frame.action, frame.payload, now=now, unique_id=frame.unique_id)
        except Refusal as refusal:
            self.counts.rejected[(cp_id, refusal.reason)] += 1
            if frame is not None and frame.message_type == MessageType.Call:
                self.counts.requests[(cp_id, str(frame.action), refusal.code)] += 1
            self.refusals.warning(
                (cp_id, refusal.reason), "%s: frame refused (%s): %s", cp_id, refusal.reason, refusal.description
            )
            if refusal.answer:
                self.counts.malformed[(cp_id, refusal.code)] += 1
                await connection.send(error_frame(refusal.unique_id, refusal.code, refusal.description))
            return
        assert frame is not None
        await handler.route_message(raw)
        if frame.message_type == MessageType.Call:
            self.counts.requests[(cp_id, str(frame.action), "ok")] += 1
            transaction = (frame.payload.get("transactionInfo") or {}).get("transactionId")
            if frame.action == "TransactionEvent" and transaction is not None:
                ended = frame.payload.get("eventType") == "Ended"
                self.plausibility.accept_register(str(transaction), register, ended=ended)
            elif frame.action == "MeterValues" and port.session is not None:
                self.plausibility.accept_register(port.session.transaction_id, register)

    # -- what charge points report ------------------------------------------------------------------------------

    def transaction_event(
        self,
        port: Port,
        event_type: str,
        timestamp: datetime,
        info: dict[str, Any],
        meter_value: list[dict[str, Any]] | None,
        id_token: dict[str, Any] | None = None,
        *,
        seq_no: int | None = None,
        offline: bool = False,
        trigger: str | None = None,
    ) -> str | None:
        """Start, update or end the port's session; returns the idToken's status when the event carried one.

        The agent sees a session (it arrives, it is steered) only once an accepted idToken authorized it; until
        then, and after a Blocked or Invalid token, the gateway holds it at 0 W. An event the CSMS has seen
        already (same transaction, seqNo not above the last) changes nothing: a station resending what it queued
        offline counts no energy twice. An event of a transaction that ended before (a late offline one) is
        recorded, not reopened."""
        transaction_id = str(info["transaction_id"])
        session = port.session
        if seq_no is not None:
            self.ledger.event(port, transaction_id, seq_no=seq_no, event_type=event_type, trigger=trigger,
                              timestamp=timestamp, offline=offline)  # fmt: skip
            current = session if session is not None and session.transaction_id == transaction_id else None
            seen = current is not None and current.last_seq_no is not None and seq_no <= current.last_seq_no
            ended = current is None and transaction_id in self.ended_transactions
            if seen or ended:  # recorded above; the session is left as it is
                self.counts.requests[
                    (port.entry.charge_point_id, "TransactionEvent", "repeated" if seen else "after_end")
                ] += 1
                return self.authorize(port, id_token) if id_token else None
        if event_type == "Ended":
            if session is not None and session.transaction_id == transaction_id:
                if meter_value:
                    self.read_meter(port, session, meter_value)
                session.ended, session.last_seq_no = timestamp, seq_no
                session.stop_reason = str(info.get("stopped_reason") or "Other")
                self.ledger.transaction(port, session, timestamp)
                self.ended_transactions.add(transaction_id)
                port.session, port.departed = None, session.authorized
                port.bidirectional = False
            return self.authorize(port, id_token) if id_token else None
        if session is None or session.transaction_id != transaction_id:
            if session is not None and session.authorized:  # a new transaction replaces one that never ended
                port.departed = True
            if session is not None:
                session.ended, session.stop_reason = timestamp, "Replaced"
                self.ledger.transaction(port, session, timestamp)
            session = EVSession(transaction_id, energy_kwh=self.ev.min_energy_kwh, started=timestamp)
            port.session = session
        status = None
        if id_token:
            status = self.authorize(port, id_token)
            session.id_token = str(id_token.get("id_token"))
            if status == "Accepted" and not session.authorized:
                session.authorized, port.arrived = True, True
            elif status != "Accepted" and session.authorized:  # revoked mid-session: the agent sees it leave
                session.authorized, port.departed = False, True
        if meter_value:
            self.read_meter(port, session, meter_value)
        if seq_no is not None:
            session.last_seq_no = seq_no
        self.ledger.transaction(port, session, timestamp)
        return status

    def restore(self, rows: list[dict[str, Any]]) -> int:
        """The open transactions a previous run recorded, back at their ports (a restarted CSMS steers the
        sessions it had: the station reconnects and reports on, the agent sees no EV leave); returns how many."""
        restored = 0
        for row in rows:
            port = self.by_id.get(row["charge_point_id"])
            if port is None or port.session is not None:
                continue
            session = EVSession(
                row["transaction_id"],
                energy_kwh=self.ev.min_energy_kwh,
                departure=row["departure_at"],
                started=row["started_at"],
                max_charge_kw=row["max_charge_kw"],
                max_discharge_kw=row["max_discharge_kw"],
                energy_amount_kwh=row["requested_energy_kwh"],
                capacity_kwh=row["capacity_kwh"],
                id_token=row["id_token"],
                authorized=bool(row["authorized"]),
                soc_start_pct=row["soc_start"],
                import_start_wh=row["import_start_wh"],
                import_wh=row["import_wh"],
                export_start_wh=row["export_start_wh"],
                export_wh=row["export_wh"],
                last_seq_no=row["last_seq_no"],
            )
            port.session, port.bidirectional = session, bool(row["bidirectional"])
            if row["import_wh"] is not None:
                self.plausibility.accept_register(session.transaction_id, float(row["import_wh"]))
            if session.transaction_id.isdigit():
                self.transaction_numbers.seen(int(session.transaction_id))
            restored += 1
        return restored

    def authorize(self, port: Port, id_token: dict[str, Any]) -> str:
        """Accepted, Blocked or Invalid for an idToken (`services.id_tokens`; without a list every one is
        Invalid), counted per charge point and status."""
        token = str(id_token.get("id_token", ""))
        status = self.id_tokens.status(token) if self.id_tokens is not None else "Invalid"
        self.counts.authorizations[(port.entry.charge_point_id, status)] += 1
        if status != "Accepted":
            self.refusals.warning((port.entry.charge_point_id, f"token_{status}"), "%s: idToken %s is %s",
                                  port.entry.charge_point_id, token, status)  # fmt: skip
        return status

    def read_meter(self, port: Port, session: EVSession, meter_value: list[dict[str, Any]]) -> None:
        """SoC [%] into battery energy (of the capacity the EV announced, else the site's EV), Power.Active.
        Import/Export [W or kW] into the reported power; 2.x units in ``unit_of_measure``, 1.6 on the sample (where
        values are strings)."""
        imported = exported = None
        capacity = session.capacity_kwh or self.ev.capacity_kwh
        for reading in meter_value:
            for sample in reading.get("sampled_value", []):
                measurand = sample.get("measurand", "Energy.Active.Import.Register")
                value = float(sample["value"])
                unit = (sample.get("unit_of_measure") or {}).get("unit", sample.get("unit", ""))
                scale = 10.0 ** (sample.get("unit_of_measure") or {}).get("multiplier", 0)
                if measurand == "SoC":
                    session.soc_pct = min(max(value, 0.0), 100.0)
                    session.soc_start_pct = session.soc_pct if session.soc_start_pct is None else session.soc_start_pct
                    session.energy_kwh = session.soc_pct / 100.0 * capacity
                elif measurand in ("Energy.Active.Import.Register", "Energy.Active.Export.Register"):
                    wh = value * scale * (1000.0 if unit == "kWh" else 1.0)
                    if measurand == "Energy.Active.Import.Register":
                        session.import_wh = wh
                        session.import_start_wh = wh if session.import_start_wh is None else session.import_start_wh
                    else:
                        session.export_wh = wh
                        session.export_start_wh = wh if session.export_start_wh is None else session.export_start_wh
                elif measurand in ("Power.Active.Import", "Power.Active.Export"):
                    kw = value * scale / (1.0 if unit == "kW" else 1000.0)
                    if measurand.endswith("Import"):
                        imported = kw
                    else:
                        exported = kw
        if imported is not None or exported is not None:
            session.power_kw = (imported or 0.0) - (exported or 0.0)
        self.ledger.meter(port, session, meter_value, parse_ocpp_timestamp)

    def charging_needs(self, port: Port, needs: dict[str, Any], version: str) -> None:
        """Departure, requested energy, battery capacity and the EV's power limits, as the EV stated them
        (2.0.1 AC/DC parameters, 2.1 V2X parameters; the boundary has bounded every number)."""
        session = port.session
        if session is None:
            return
        if needs.get("departure_time"):
            session.departure = parse_ocpp_timestamp(needs["departure_time"])
        transfers = {needs.get("requested_energy_transfer", "")} | set(needs.get("available_energy_transfer") or [])
        v2x = needs.get("v2x_charging_parameters") or {}
        dc = needs.get("dc_charging_parameters") or {}
        ac = needs.get("ac_charging_parameters") or {}
        bidirectional = bool(transfers & BIDIRECTIONAL_TRANSFERS) or float(v2x.get("max_discharge_power", 0)) > 0
        port.bidirectional = version == "ocpp2.1" and bidirectional
        # The EV's charging limit: the V2X power, else the DC power, else AC current x voltage (one phase's reading;
        # OCPP's AC parameters do not say how many phases).
        if v2x.get("max_charge_power") is not None:
            session.max_charge_kw = float(v2x["max_charge_power"]) / 1000.0
        elif dc.get("ev_max_power") is not None:
            session.max_charge_kw = float(dc["ev_max_power"]) / 1000.0
        elif ac.get("ev_max_current") is not None and ac.get("ev_max_voltage") is not None:
            session.max_charge_kw = float(ac["ev_max_current"]) * float(ac["ev_max_voltage"]) / 1000.0
        if v2x.get("max_discharge_power") is not None:
            session.max_discharge_kw = float(v2x["max_discharge_power"]) / 1000.0
        amount = dc.get("energy_amount", ac.get("energy_amount"))
        if amount is not None:
            session.energy_amount_kwh = float(amount) / 1000.0
        if dc.get("ev_energy_capacity") is not None:
            session.capacity_kwh = float(dc["ev_energy_capacity"]) / 1000.0
            if session.soc_pct is not None:  # the SoC came first (TransactionEvent Started): its energy again
                session.energy_kwh = session.soc_pct / 100.0 * session.capacity_kwh

    def boot(self, port: Port) -> dict[str, Any]:
        """A BootNotification accepted, in any version: the answer's fields. The station sets its clock from
        ``current_time``, so that is its clock from now on (`saw_clock`)."""
        port.booted = True
        now = self.clock.now()
        self.saw_clock(port, now)
        self.ledger.boot(port, now)
        return {"current_time": ocpp_timestamp(now), "interval": self.heartbeat_interval_s, "status": "Accepted"}

    def next_transaction_number(self) -> int:
        """A fresh OCPP 1.6 transaction id."""
        return self.transaction_numbers.next()

    async def read_rating(self, port: Port, handler: CsmsChargePoint) -> None:
        """Ask a 2.x station for its EVSE's power rating (device model ``EVSE.Power``, attribute MaxSet, W) and
        keep it when plausible (0 to the site's rating); a station that does not answer, or answers something
        else, keeps the site's rating (counted: ``rating_unknown``)."""
        cp_id = port.entry.charge_point_id
        query = {"component": {"name": "EVSE", "evse": {"id": 1}}, "variable": {"name": "Power"},
                 "attribute_type": "MaxSet"}  # fmt: skip
        try:
            answer = await handler.call(CALLS[handler.version].GetVariables(get_variable_data=[query]), suppress=False)
            result = answer.get_variable_result[0]
            watts = float(result["attribute_value"]) if result.get("attribute_status") == "Accepted" else None
        except (OCPPError, TimeoutError, ConnectionClosed, TypeError, KeyError, IndexError, ValueError):
            watts = None
        if watts is not None and math.isfinite(watts) and 0 < watts <= self.rating_kw * 1000.0 + 1e-6:
            port.rating_kw = watts / 1000.0
            self.counts.requests[(cp_id, "GetVariables", "rating")] += 1
        else:
            self.counts.requests[(cp_id, "GetVariables", "rating_unknown")] += 1

    def port_rating_kw(self, port: Port) -> float:
        """The EVSE's rating: the station's own, else the site's."""
        return port.rating_kw if port.rating_kw is not None else self.rating_kw

    def saw_meter_clock(self, port: Port, meter_value: list[dict[str, Any]]) -> None:
        """The latest timestamp of a meter value report is the station's clock too (1.6 reports only these
        while a transaction runs)."""
        stamps = [parse_ocpp_timestamp(r["timestamp"]) for r in meter_value if r.get("timestamp")]
        if stamps:
            self.saw_clock(port, max(stamps))

    def saw_clock(self, port: Port, stamp: datetime) -> None:
        """A timestamp in the charge point's own clock (or one it was told to set at boot), arrived now."""
        port.station_clock = (stamp, time.monotonic())

    def station_now(self, port: Port) -> datetime:
        """The charge point's clock now: its latest timestamp advanced by the wall time since it arrived (the
        CSMS's clock for one that has sent none)."""
        if port.station_clock is None:
            return self.clock.now()
        stamp, at = port.station_clock
        return stamp + timedelta(seconds=time.monotonic() - at)

    # -- what the CSMS publishes ---------------------------------------------------------------------------------

    def on_clock(self, clock: Clock) -> None:
        self.clock.on_clock(clock)
        self.last_clock = clock

    def telemetry(self, clock: Clock) -> FleetTelemetry:
        """The site's fleet at ``clock``'s step, from what the charge points reported."""
        n = self.charger_ids.size
        present, energy, steps_left = np.zeros(n, np.int64), np.zeros(n), np.zeros(n, np.int64)
        ev = self.ev
        capacity = np.full(n, ev.capacity_kwh)
        max_charge, max_discharge = np.full(n, ev.max_charge_kw), np.full(n, ev.max_discharge_kw)
        step = timedelta(minutes=clock.step_minutes)
        day_end = clock.n_steps - clock.step % clock.n_steps
        arrivals, departures = [], []
        for charger, port in self.ports.items():
            if port.arrived:
                arrivals.append(charger)
            if port.departed:
                departures.append(charger)
            port.arrived = port.departed = False
            session = port.session
            if session is None or not session.authorized:
                continue
            # The boundary refused every implausible value; bounded again here so that no state a charge point
            # left behind can make the telemetry invalid for the whole site.
            present[charger] = 1
            # What the EV announced (NotifyEVChargingNeeds), within the EVSE's rating; the site's EV otherwise.
            capacity[charger] = session.capacity_kwh or ev.capacity_kwh
            announced_charge = session.max_charge_kw if session.max_charge_kw is not None else ev.max_charge_kw
            announced_discharge = (
                session.max_discharge_kw if session.max_discharge_kw is not None else ev.max_discharge_kw
            )
            max_charge[charger] = min(announced_charge, self.port_rating_kw(port))
            max_discharge[charger] = min(announced_discharge, self.port_rating_kw(port))
            energy[charger] = float(np.clip(np.nan_to_num(session.energy_kwh), 0.0, capacity[charger]))
            left = day_end if session.departure is None else round((session.departure - clock.time) / step)
            steps_left[charger] = min(max(int(left), 1), 10 * clock.n_steps)
        uniform = bool(
            np.all(capacity == ev.capacity_kwh)
            and np.all(max_charge == ev.max_charge_kw)
            and np.all(max_discharge == ev.max_discharge_kw)
        )
        return FleetTelemetry(
            epoch=clock.epoch,
            step=clock.step,
            time=clock.time,
            site=self.site,
            charger_ids=self.charger_ids,
            charger_bus=self.charger_bus,
            present=present,
            energy_kwh=energy,
            steps_left=steps_left,
            arrivals=sorted(arrivals),
            departures=sorted(departures),
            step_minutes=clock.step_minutes,
            **asdict(self.ev),
            # Per-EV fields only when some EV is not the site's (the homogeneous fleet's messages stay as they were).
            ev_capacity_kwh=None if uniform else capacity,
            ev_max_charge_kw=None if uniform else max_charge,
            ev_max_discharge_kw=None if uniform else max_discharge,
        )

    def metered(self, clock: Clock) -> MeteredPower:
        """The power each port's charge point last reported (0 without a session)."""
        ids = sorted(self.ports)
        limit = self.rating_kw * RATING_MARGIN
        power = [float(np.clip(np.nan_to_num(self._reported_kw(self.ports[c])), -limit, limit)) for c in ids]
        return MeteredPower(
            epoch=clock.epoch, step=clock.step, time=clock.time, site=self.site, charger_ids=ids, power_kw=power
        )

    @staticmethod
    def _reported_kw(port: Port) -> float:
        return port.session.power_kw if port.session is not None else 0.0

    # -- steering ------------------------------------------------------------------------------------------------

    def limit_kw(self, port: Port, power_kw: float) -> float:
        """The setpoint within the EVSE's rating and the EV's announced charge and discharge limits, each cut
        counted (``evse_rating``, ``ev_max_charge``, ``ev_max_discharge``)."""
        assert port.session is not None
        cp_id, session = port.entry.charge_point_id, port.session
        if not session.authorized:  # no accepted idToken: no energy, whatever the setpoint
            if power_kw != 0.0:
                self.counts.limited[(cp_id, "not_authorized")] += 1
            return 0.0
        rating = self.port_rating_kw(port)
        limits = (
            ("evse_rating", -rating, rating),
            ("ev_max_charge", -np.inf, session.max_charge_kw if session.max_charge_kw is not None else np.inf),
            (
                "ev_max_discharge",
                -(session.max_discharge_kw if session.max_discharge_kw is not None else np.inf),
                np.inf,
            ),
        )
        for reason, low, high in limits:
            if not low - 1e-9 <= power_kw <= high + 1e-9:
                self.counts.limited[(cp_id, reason)] += 1
                power_kw = float(min(max(power_kw, low), high))
        return power_kw

    def profile(self, port: Port, power_kw: float, *, step: int, seconds: int) -> dict[str, Any]:
        """The TxProfile of one step for one port: W to 0.1 W (OCPP's resolution), within the EVSE's and the EV's
        limits; discharge only as a 2.1 setpoint to a charge point that announced bidirectional transfer, else
        0 W and counted. Absolute, starting a second before the charge point's own clock reads now
        (`station_now`, floored to the second) and lasting one step, so that a station applies it on arrival
        whatever the replay's pace; the next step's profile (same stack level and purpose) replaces it."""
        assert port.session is not None
        watts = round(self.limit_kw(port, power_kw) * 1000.0, 1)
        if watts < 0 and not port.bidirectional:
            reasons = {"ocpp2.0.1": "ocpp2.0.1_no_discharge", "ocpp1.6": "ocpp1.6_no_discharge"}
            reason = reasons.get(port.version or "", "not_bidirectional")
            self.counts.clipped[(port.entry.charge_point_id, reason)] += 1
            watts = 0.0
        period: dict[str, Any] = {"start_period": 0}
        if port.version == "ocpp2.1" and port.bidirectional:
            period |= {"setpoint": watts, "operation_mode": "CentralSetpoint"}
        elif port.version == "ocpp2.1":
            period |= {"limit": watts, "operation_mode": "ChargingOnly"}
        else:
            period |= {"limit": watts}
        start = self.station_now(port).replace(microsecond=0) - PROFILE_LEAD
        if port.version == "ocpp1.6":  # one schedule (not a list), an integer transaction id
            return {
                "charging_profile_id": step + 1,
                "transaction_id": int(port.session.transaction_id),
                "stack_level": 0,
                "charging_profile_purpose": "TxProfile",
                "charging_profile_kind": "Absolute",
                "charging_schedule": {
                    "start_schedule": ocpp_timestamp(start),
                    "duration": seconds,
                    "charging_rate_unit": "W",
                    "charging_schedule_period": [{"start_period": 0, "limit": watts}],
                },
            }
        schedule = {
            "id": step + 1,
            "start_schedule": ocpp_timestamp(start),
            "duration": seconds,
            "charging_rate_unit": "W",
            "charging_schedule_period": [period],
        }
        return {
            "id": step + 1,
            "stack_level": 0,
            "charging_profile_purpose": "TxProfile",
            "charging_profile_kind": "Absolute",
            "transaction_id": port.session.transaction_id,
            "charging_schedule": [schedule],
        }

    async def steer(self, setpoints: Setpoints) -> SteerReport:
        """Send every running transaction its profile for the setpoints' step, all at once, and wait for every
        answer (each at most ``profile_timeout_s``, so a silent station delays no other); count what was not
        accepted. A transaction the setpoints leave out (one not authorized, which the agent never saw) is held
        at 0 W."""
        started = time.perf_counter()
        seconds = round((self.last_clock.step_minutes if self.last_clock else 15) * 60)
        calls = []
        sent: list[tuple[Port, str, dict[str, Any]]] = []
        power = dict.fromkeys((c for c, p in self.ports.items() if p.session is not None), 0.0)
        power.update({c: kw for c, kw in zip(setpoints.charger_ids, setpoints.power_kw, strict=True) if c in power})
        for charger, power_kw in power.items():
            port = self.ports[charger]
            if port.session is None:
                continue
            if port.connection is None:
                self.counts.profile_failures[(port.entry.charge_point_id, "offline")] += 1
                continue
            profile = self.profile(port, power_kw, step=setpoints.step, seconds=seconds)
            calls.append(self._send_profile(port, port.connection, profile))
            sent.append((port, port.session.transaction_id, profile))
        results = await asyncio.gather(*calls)
        at = self.clock.now()
        for (port, transaction_id, profile), status in zip(sent, results, strict=True):
            self.ledger.profile(port, transaction_id, epoch=setpoints.epoch, step=setpoints.step,
                                limit_kw=profile_watts(profile) / 1000.0, status=status, at=at)  # fmt: skip
        self.ledger.seen([p for p in self.ports.values() if p.connection is not None], at)
        self.ledger.step_done()
        accepted = sum(status == "Accepted" for status in results)
        return SteerReport(setpoints.step, len(calls), accepted, time.perf_counter() - started)

    async def _send_profile(self, port: Port, handler: CsmsChargePoint, profile: dict[str, Any]) -> str:
        """Send one profile; its answer's status (``Accepted``, ``Rejected``) or why there was none."""
        cp_id = port.entry.charge_point_id
        if handler.version == "ocpp1.6":
            request = v16.call.SetChargingProfile(connector_id=1, cs_charging_profiles=profile)
        else:
            request = CALLS[handler.version].SetChargingProfile(evse_id=1, charging_profile=profile)
        try:
            # The request is built here (its schema is checked in the tests); the answer's status is checked below.
            answer = await handler.call(request, suppress=False, skip_schema_validation=True)
        except TimeoutError:
            reason = "unanswered"
        except OCPPError as error:
            reason = f"call_error_{error.code}"
        except ConnectionClosed:
            reason = "disconnected"
        except TypeError:  # an answer that is not a SetChargingProfileResponse
            reason = "malformed_answer"
        else:
            if answer.status == "Accepted":
                self.counts.requests[(cp_id, "SetChargingProfile", "Accepted")] += 1
                return "Accepted"
            reason = str(answer.status)
        self.counts.requests[(cp_id, "SetChargingProfile", reason)] += 1
        self.counts.profile_failures[(cp_id, reason)] += 1
        log.warning("%s: SetChargingProfile %s", cp_id, reason)
        return reason


__all__ = ["Counts", "EVSession", "Gateway", "Port", "SimulatedClock", "SteerReport"]
