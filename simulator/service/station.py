"""One emulated charge point: its connection to the CSMS (the ``ocpp`` library's charge-point side of its
version), its meter, its transaction and the profiles it keeps, speaking its version through the dialect the CSMS
uses too (`services.ocpp.dialects`). What it reports each step is `simulator.service.reports`."""

from __future__ import annotations

import asyncio
import base64
import logging
import ssl
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime, timedelta
from typing import Any

from ocpp import v16, v21, v201
from ocpp.exceptions import OCPPError
from ocpp.routing import on
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed
from websockets.typing import Subprotocol

from services.charge_points import ChargePointCredentials
from services.clock import parse_ocpp_timestamp
from services.ocpp.dialects import Dialect, TransactionEvents, schedule_of
from simulator.physics.fleet import EVParameters

from .inbox import ProfileInbox, Received
from .meter import Meter

log = logging.getLogger("simulator")

VENDOR = "v2g-pi-td3"
RESPONSE_TIMEOUT_S = 10.0
"""How long an emulated station waits for the CSMS's answer to one of its requests."""


class ProfileHandler:
    """The requests the CSMS sends a 2.x charge point (mixed into each version's ``ChargePoint``)."""

    emulated: EmulatedChargePoint

    @on("SetChargingProfile", skip_schema_validation=True)  # test equipment: the CSMS's profiles are schema-checked
    # in its tests; what matters here is what the gateway does
    async def on_set_charging_profile(self, evse_id: int, charging_profile: dict[str, Any], **_: Any) -> Any:
        return await self.emulated.take_profile(charging_profile)

    @on("GetVariables", skip_schema_validation=True)
    def on_get_variables(self, get_variable_data: list[dict[str, Any]], **_: Any) -> Any:
        """The one variable of the device model the CSMS asks for: the EVSE's power rating."""
        results = []
        for query in get_variable_data:
            known = query["component"]["name"] == "EVSE" and query["variable"]["name"] == "Power"
            result = {"attribute_status": "Accepted" if known else "UnknownVariable", **{k: query[k] for k in
                      ("component", "variable")}}  # fmt: skip
            if known:
                result["attribute_value"] = f"{self.emulated.ev.max_charge_kw * 1000.0:.0f}"
            results.append(result)
        dialect = self.emulated.dialect
        assert isinstance(dialect, TransactionEvents)
        return dialect.get_variables_result(results)


class Site201(ProfileHandler, v201.ChargePoint):
    """An OCPP 2.0.1 charge point (charging only)."""


class Site21(ProfileHandler, v21.ChargePoint):
    """An OCPP 2.1 charge point with bidirectional power transfer."""


class Site16(v16.ChargePoint):
    """An OCPP 1.6J charge point (charging only): a TxProfile in W for its transaction, one schedule."""

    emulated: EmulatedChargePoint

    @on("SetChargingProfile", skip_schema_validation=True)
    async def on_set_charging_profile(self, connector_id: int, cs_charging_profiles: dict[str, Any], **_: Any) -> Any:
        return await self.emulated.take_profile(cs_charging_profiles)


StationHandler = Site201 | Site21 | Site16
STATIONS: dict[str, type[Site201] | type[Site21] | type[Site16]] = {
    "ocpp2.0.1": Site201,
    "ocpp2.1": Site21,
    "ocpp1.6": Site16,
}
"""The library's charge point of each subprotocol."""


@dataclass
class Link:
    """A station's connection to the CSMS and what it knows of it."""

    connection: ClientConnection | None = None
    handler: StationHandler | None = None
    task: asyncio.Task[None] | None = None
    booted: bool = False
    reconnect_attempts: int = 0
    """Failed reconnection attempts in a row (the back-off's exponent)."""
    next_reconnect: float = 0.0
    """time.monotonic() before which it does not try to reconnect."""
    last_failure: str | None = None
    """Why the last request got no answer (the exception's name), None after an answer."""
    refused: Counter[str] = field(default_factory=Counter)
    """Requests the CSMS answered with a CALLERROR (or not at all), by action."""


@dataclass
class EmulatedChargePoint:
    """One port's charge point: its connection, its transaction, its meter."""

    credentials: ChargePointCredentials
    dialect: Dialect
    ev: EVParameters
    inbox: ProfileInbox
    rejects_profiles: bool = False
    transaction_id: str | None = None
    seq_no: int = 0
    offline_events: list[Any] = field(default_factory=list)
    """TransactionEvents queued while offline (or unanswered), sent in order with ``offline: true`` on
    reconnection (OCPP 2.x E04/E12: seqNo continuous, the CSMS drops what it saw already)."""
    needs_pending: tuple[float, datetime] | None = None
    """The charging needs of a transaction started offline (energy [kWh], departure), sent once back."""
    meter: Meter = field(default_factory=Meter)
    link: Link = field(default_factory=Link)
    clock: tuple[datetime, float] | None = None
    """The station's clock: the simulated time of its last report and when it made it (time.monotonic())."""
    replay: str = ""
    """The replay this station runs in (the simulator's epoch): part of its transaction ids."""
    current_ev: EVParameters | None = None
    """The EV at the port this step when it is not the fleet's ``ev`` (a mixed fleet)."""

    # -- what it keeps across a restart of its simulator (`simulator.service.snapshot`) -------------------------

    def saved(self) -> dict[str, Any]:
        """What a station keeps in its own memory through a power cut: its transaction, registers and the
        TransactionEvents it has not delivered yet (OCPP 2.x E04: queued events are sent after a reboot too;
        without them a simulator killed while the CSMS was away would lose a transaction's end)."""
        meter = self.meter
        needs = None if self.needs_pending is None else [self.needs_pending[0], self.needs_pending[1].isoformat()]
        return {
            "transaction_id": self.transaction_id, "seq_no": self.seq_no, "booted": self.link.booted,
            "energy_register_wh": meter.energy_register_wh, "export_register_wh": meter.export_register_wh,
            "last_energy_kwh": meter.last_energy_kwh, "energy_kwh_by_transaction": meter.energy_kwh_by_transaction,
            "offline_events": [asdict(request) for request in self.offline_events], "needs_pending": needs,
        }  # fmt: skip

    def restore(self, saved: dict[str, Any]) -> None:
        self.transaction_id, self.seq_no, self.link.booted = saved["transaction_id"], saved["seq_no"], saved["booted"]
        self.meter = Meter(
            saved["energy_register_wh"], saved["export_register_wh"],
            {k: list(v) for k, v in saved["energy_kwh_by_transaction"].items()}, saved["last_energy_kwh"],
        )  # fmt: skip
        queued = saved.get("offline_events", [])  # a snapshot written before they were kept has none
        if queued:
            assert isinstance(self.dialect, TransactionEvents)  # only 2.x stations queue events
            self.offline_events = [self.dialect.calls.TransactionEvent(**fields) for fields in queued]
        needs = saved.get("needs_pending")
        self.needs_pending = None if needs is None else (float(needs[0]), datetime.fromisoformat(needs[1]))

    # -- state ---------------------------------------------------------------------------------------------------

    @property
    def battery(self) -> EVParameters:
        """The connected EV's parameters (what it announces in NotifyEVChargingNeeds)."""
        return self.current_ev or self.ev

    @property
    def bidirectional(self) -> bool:
        return self.dialect.can_discharge

    @property
    def connected(self) -> bool:
        return self.link.handler is not None

    @property
    def cp_id(self) -> str:
        return self.credentials.charge_point_id

    def clock_now(self) -> tuple[datetime, datetime]:
        """(the step of the last report, the station's clock now)."""
        if self.clock is None:
            now = datetime.now(UTC)
            return now, now
        stamp, at = self.clock
        return stamp, stamp + timedelta(seconds=time.monotonic() - at)

    # -- the CSMS's requests -------------------------------------------------------------------------------------

    async def take_profile(self, profile: dict[str, Any]) -> Any:
        """A SetChargingProfile of any version: kept if it is a TxProfile in W for this transaction, refused
        otherwise or when it discharges a charge point that cannot; applied only while active in the station's own
        clock (the simulated time of its last report, advanced by the wall time since: a real station's clock runs
        at wall rate once set)."""
        schedule = schedule_of(profile)
        start = parse_ocpp_timestamp(schedule["start_schedule"])
        period = schedule["charging_schedule_period"][0]
        accepted = (
            not self.rejects_profiles
            and profile.get("charging_profile_purpose") == "TxProfile"
            and profile.get("charging_profile_kind") == "Absolute"
            and schedule.get("charging_rate_unit") == "W"
            and str(profile.get("transaction_id")) == self.transaction_id
        )
        watts = period.get("setpoint", period.get("limit")) if accepted else None
        if watts is not None and watts < 0 and not self.bidirectional:
            watts = None  # a unidirectional charge point cannot discharge: it refuses the profile
        step, now = self.clock_now()
        active = start <= now < start + timedelta(seconds=float(schedule.get("duration", 0)))
        await self.inbox.put(self.credentials.charger_id, Received(watts, active, step))
        return self.dialect.set_charging_profile_result(watts is not None)

    # -- the connection ------------------------------------------------------------------------------------------

    async def connect(
        self, url: str, tls: ssl.SSLContext | None, *, now: datetime, open_timeout_s: float = 30.0
    ) -> None:
        """Open the connection (basic auth), boot once (a reconnection after a network loss is no reboot), say
        the connector's status and send what was queued offline."""
        cred, link = self.credentials, self.link
        link.next_reconnect = 0.0
        token = base64.b64encode(f"{cred.charge_point_id}:{cred.password}".encode()).decode()
        link.connection = await connect(
            f"{url.rstrip('/')}/{cred.charge_point_id}",
            subprotocols=[Subprotocol(self.dialect.subprotocol)],
            additional_headers={"Authorization": f"Basic {token}"},
            ssl=tls,
            ping_interval=None,
            open_timeout=open_timeout_s,
            compression=None,  # OCPP frames are a few hundred bytes: deflate costs more than it saves
        )
        handler = STATIONS[self.dialect.subprotocol](cred.charge_point_id, link.connection,
                                                     response_timeout=RESPONSE_TIMEOUT_S)  # fmt: skip
        handler.emulated = self
        link.handler = handler
        link.task = asyncio.create_task(self._listen(handler))
        if not link.booted:
            await self.call(self.dialect.boot(vendor=VENDOR, model=f"emulated V2G {self.dialect.name}"))
            link.booted = True
        await self.call(self.dialect.status(now, "Occupied" if self.transaction_id else "Available"))
        await self.send_queued()

    async def _listen(self, handler: StationHandler) -> None:
        try:
            await handler.start()
        except Exception:  # the connection closed (or broke): the charge point is offline until reconnected
            pass
        finally:
            if self.link.handler is handler:
                self.link.handler = None

    async def disconnect(self) -> None:
        """Go offline on purpose (a test's network loss): no reconnection until `connect` is called again."""
        link = self.link
        link.next_reconnect = float("inf")
        if link.connection is not None:
            await link.connection.close()
        if link.task is not None:
            await asyncio.gather(link.task, return_exceptions=True)
        link.handler, link.connection, link.task = None, None, None

    async def call(self, request: Any) -> Any:
        """Send a request; the answer, or None when the CSMS refused it (a CALLERROR), did not answer within
        ``RESPONSE_TIMEOUT_S`` or the connection is gone: logged and counted in ``refused``, as a station logs it
        and carries on (it reconnects at the next step, `EmulatedSite.reconnect`)."""
        link = self.link
        if link.handler is None:
            return None
        # Requests built here; the CSMS validates what it receives (and a test validates these builders' output).
        try:
            answer = await link.handler.call(request, suppress=False, skip_schema_validation=True)
        except (OCPPError, TimeoutError, ConnectionClosed) as error:
            link.last_failure = "OCPPError" if isinstance(error, OCPPError) else type(error).__name__
            link.refused[type(request).__name__] += 1
            log.warning("%s: %s failed (%s): %s", self.cp_id, type(request).__name__, type(error).__name__, error)
            return None
        link.last_failure = None
        return answer

    async def send_event(self, request: Any) -> None:
        """A TransactionEvent now, or queued with ``offline: true`` while the CSMS cannot be reached (an
        unanswered one too: the CSMS ignores a seqNo it has seen, so resending never counts twice)."""
        if self.link.handler is None or self.offline_events:
            self.offline_events.append(replace(request, offline=True))
            return
        if await self.call(request) is None and self.link.last_failure != "OCPPError":
            self.offline_events.append(replace(request, offline=True))

    async def send_queued(self) -> None:
        """Send the TransactionEvents queued while offline, oldest first (stopping at the first that gets no
        answer again), then the charging needs of a transaction that started offline."""
        while self.offline_events and self.link.handler is not None:
            if await self.call(self.offline_events[0]) is None and self.link.last_failure != "OCPPError":
                return  # unreachable again: kept for the next reconnection
            self.offline_events.pop(0)
        if self.needs_pending is not None and self.transaction_id is not None and self.link.handler is not None:
            energy_kwh, departure = self.needs_pending
            self.needs_pending = None
            await self.call(self.needs(energy_kwh, departure))

    # -- what it reports -----------------------------------------------------------------------------------------

    def meter_value(self, now: datetime, energy_kwh: float, power_kw: float) -> list[dict[str, Any]]:
        meter = self.meter
        return self.dialect.meter_value(
            now, power_kw=power_kw, import_wh=meter.energy_register_wh, export_wh=meter.export_register_wh,
            soc_pct=100.0 * energy_kwh / self.battery.capacity_kwh,
        )  # fmt: skip

    def needs(self, energy_kwh: float, departure: datetime) -> Any:
        """The EV now at the port states its needs: its own battery and limits in a mixed fleet."""
        assert isinstance(self.dialect, TransactionEvents)
        ev = self.battery
        return self.dialect.charging_needs(
            departure=departure, wanted_wh=max(ev.desired_energy_kwh - energy_kwh, 0.0) * 1000.0,
            capacity_kwh=ev.capacity_kwh, energy_kwh=energy_kwh, max_charge_kw=ev.max_charge_kw,
            max_discharge_kw=ev.max_discharge_kw,
        )  # fmt: skip


__all__ = ["RESPONSE_TIMEOUT_S", "STATIONS", "VENDOR", "EmulatedChargePoint", "Link"]
