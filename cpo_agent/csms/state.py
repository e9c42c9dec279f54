"""What the CSMS knows of its site, apart from any connection: one `Port` per charger with its EV session, the
counters /metrics exports, and the clock the CSMS speaks. The functional blocks (provisioning, authorization,
transactions, smart charging, telemetry, connection) read and change this state; `Gateway` holds it."""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, Protocol

from websockets.asyncio.server import ServerConnection

from services.charge_points import RegistryEntry
from services.ocpp.dialects import Dialect
from services.schemas import Clock


class Connection(Protocol):
    """An open OCPP connection as the blocks use it (the ``ocpp`` library's ``ChargePoint``)."""

    dialect: Dialect

    async def call(self, payload: Any, suppress: bool = ..., unique_id: Any = ..., skip_schema_validation: bool = ...,
                   call_unique_id_required: bool = ...) -> Any: ...  # fmt: skip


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


SESSION_COLUMNS = {
    "departure": "departure_at",
    "started": "started_at",
    "max_charge_kw": "max_charge_kw",
    "max_discharge_kw": "max_discharge_kw",
    "energy_amount_kwh": "requested_energy_kwh",
    "capacity_kwh": "capacity_kwh",
    "id_token": "id_token",
    "authorized": "authorized",
    "soc_start_pct": "soc_start",
    "import_start_wh": "import_start_wh",
    "import_wh": "import_wh",
    "export_start_wh": "export_start_wh",
    "export_wh": "export_wh",
    "last_seq_no": "last_seq_no",
}
"""Session field <- transactions column of the records (`services.records.schema`), what the ledger writes
and a restart reads back; the other columns are the port's and the derived energies."""


@dataclass
class Port:
    """What the CSMS knows of one charger, connected or not."""

    entry: RegistryEntry
    bus: int
    connection: Connection | None = None
    websocket: ServerConnection | None = None
    """The open websocket of ``connection`` (to close it when the charge point connects again)."""
    rating_kw: float | None = None
    """The EVSE's rating as the station reports it (GetVariables EVSE.Power, MaxSet); None: the site's."""
    station_clock: tuple[datetime, float] | None = None
    """The charge point's own clock: its latest timestamp (or the currentTime it was told at boot) and when that
    arrived (time.monotonic()); profiles are anchored in this clock (`Provisioning.station_now`)."""
    step_stamp: datetime | None = None
    """The station's latest timestamp when the current step's clock came: a step's profile is not sent once the
    station's clock reads a whole step past it (`SmartCharging.steer`)."""
    dialect: Dialect | None = None
    """The OCPP version of its latest connection (None: never connected)."""
    bidirectional: bool = False
    session: EVSession | None = None
    arrived: bool = False
    """An EV plugged in since the last telemetry."""
    departed: bool = False
    """An EV left since the last telemetry."""
    connector_status: str = "Unknown"
    booted: bool = False

    @property
    def cp_id(self) -> str:
        return self.entry.charge_point_id

    @property
    def version(self) -> str | None:
        """The subprotocol of its latest connection (``ocpp2.1``), None before the first."""
        return None if self.dialect is None else self.dialect.subprotocol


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
    """(charge point, reason) of every frame refused at the boundary (`cpo_agent.csms.connection`) or dropped by
    the inbound rate limit (``rate_limited``)."""
    closed: Counter[tuple[str, str]] = field(default_factory=Counter)
    """(charge point, reason) of connections the gateway closed (``rate_limited``, ``replaced``)."""
    late_profiles: Counter[str] = field(default_factory=Counter)
    """Charge point: a step's profile not sent because the station's clock had passed that step (a re-decision
    of the step, for a DSO limit cut mid-step, that crossed the station's next report)."""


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


__all__ = ["SESSION_COLUMNS", "Connection", "Counts", "EVSession", "Port", "SimulatedClock", "TransactionNumbers"]
