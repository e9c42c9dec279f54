"""The emulated charging site: one OCPP charge point per charger (the ``ocpp`` library's charge-point side), driven
by the replayed scenario exactly as the direct path is.

Each step, before the simulated clock announces it, every connected charge point tells the CSMS what changed at its
port (`EmulatedChargePoint.report`): an EV that left ends its transaction; one that arrived starts one and sends
NotifyEVChargingNeeds (departure time in the simulated clock, energy amount, battery capacity; bidirectional
transfer for 2.1 charge points); one that stays sends its meter values (the power it applied last step, the energy
register, the SoC). Every request is answered before the clock goes out, so the CSMS's fleet telemetry for the step
is complete. Then each charge point keeps the TxProfile the CSMS sends it for the step (`EmulatedSite.profiles`),
and the grid simulator applies those powers through the battery model of `simulator.physics.dynamics`.

What a charge point does not get (it rejected the profile, it is disconnected, none came in time) it does not
draw: 0 kW for that step, as the direct path idles without setpoints.
"""

from __future__ import annotations

import asyncio
import base64
import logging
import random
import ssl
import time
import uuid
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from types import ModuleType
from typing import Any

from ocpp import v16, v21, v201
from ocpp.exceptions import OCPPError
from ocpp.routing import on
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.typing import Subprotocol

from services.charge_points import ChargePointCredentials
from services.clock import ocpp_timestamp, parse_ocpp_timestamp
from services.id_tokens import token_for
from services.schemas import FleetTelemetry
from simulator.physics.fleet import EVParameters

log = logging.getLogger("simulator")

VENDOR = "v2g-pi-td3"
RESPONSE_TIMEOUT_S = 10.0
"""How long an emulated station waits for the CSMS's answer to one of its requests."""
DC_MAX_VOLTAGE_V = 500
"""The emulated EVs' DC link (OCPP needs a maximum current and voltage; the power limit is what matters here)."""


@dataclass
class Received:
    """The latest profile a charge point was sent: watts (None when it rejected it), and whether its schedule was
    active in the station's clock when it arrived, during the step whose report set that clock (``step``)."""

    watts: float | None
    active: bool
    step: datetime


class ProfileInbox:
    """The latest profile of each of the site's charge points, with a condition to wait on. A station keeps the
    TxProfile it was sent until the next replaces it, and applies it only while its schedule is active in the
    station's own clock (the emulated stations' clock is the simulated one they report)."""

    def __init__(self) -> None:
        self.latest: dict[int, Received] = {}
        self.changed = asyncio.Condition()

    async def put(self, charger: int, received: Received) -> None:
        async with self.changed:
            self.latest[charger] = received
            self.changed.notify_all()


CALLS: dict[str, ModuleType] = {"ocpp2.0.1": v201.call, "ocpp2.1": v21.call, "ocpp1.6": v16.call}
"""The requests a charge point sends, per version (the ``ocpp`` package's public modules)."""
RESULTS: dict[str, ModuleType] = {
    "ocpp2.0.1": v201.call_result,
    "ocpp2.1": v21.call_result,
    "ocpp1.6": v16.call_result,
}
VERSIONS = {"1.6": "ocpp1.6", "2.0.1": "ocpp2.0.1", "2.1": "ocpp2.1"}
"""``--ocpp-versions`` names -> subprotocols."""


class SiteChargePoint:
    """The requests the CSMS sends a charge point (mixed into each version's ``ChargePoint``)."""

    emulated: EmulatedChargePoint

    @on("SetChargingProfile", skip_schema_validation=True)  # test equipment: the CSMS's profiles are schema-checked
    # in its tests; what matters here is what the gateway does
    async def on_set_charging_profile(self, evse_id: int, charging_profile: dict[str, Any], **_: Any) -> Any:
        return await self.emulated.take_profile(charging_profile)


class DeviceModel:
    """The one variable of a 2.x station's device model the CSMS asks for: its EVSE's power rating."""

    emulated: EmulatedChargePoint

    @on("GetVariables", skip_schema_validation=True)
    def on_get_variables(self, get_variable_data: list[dict[str, Any]], **_: Any) -> Any:
        results = []
        for query in get_variable_data:
            known = query["component"]["name"] == "EVSE" and query["variable"]["name"] == "Power"
            result = {"attribute_status": "Accepted" if known else "UnknownVariable", **{k: query[k] for k in
                      ("component", "variable")}}  # fmt: skip
            if known:
                result["attribute_value"] = f"{self.emulated.ev.max_charge_kw * 1000.0:.0f}"
            results.append(result)
        return RESULTS[self.emulated.version].GetVariables(get_variable_result=results)


class Site201(DeviceModel, SiteChargePoint, v201.ChargePoint):
    """An OCPP 2.0.1 charge point (charging only)."""


class Site21(DeviceModel, SiteChargePoint, v21.ChargePoint):
    """An OCPP 2.1 charge point with bidirectional power transfer."""


class Site16(v16.ChargePoint):
    """An OCPP 1.6J charge point (charging only): a TxProfile in W for its transaction, one schedule."""

    emulated: EmulatedChargePoint

    @on("SetChargingProfile", skip_schema_validation=True)
    async def on_set_charging_profile(self, connector_id: int, cs_charging_profiles: dict[str, Any], **_: Any) -> Any:
        return await self.emulated.take_profile(cs_charging_profiles)


@dataclass
class EmulatedChargePoint:
    """One port's charge point: its connection, its transaction, its meter."""

    credentials: ChargePointCredentials
    version: str
    """ocpp2.1 (bidirectional) or ocpp2.0.1 (charging only)."""
    ev: EVParameters
    inbox: ProfileInbox
    rejects_profiles: bool = False
    transaction_id: str | None = None
    energy_register_wh: float = 0.0
    """Energy.Active.Import.Register: energy into EVs at this port since it was installed [Wh]."""
    export_register_wh: float = 0.0
    """Energy.Active.Export.Register: energy out of EVs (V2G) [Wh]."""
    seq_no: int = 0
    offline_events: list[Any] = field(default_factory=list)
    """TransactionEvents queued while offline (or unanswered), sent in order with ``offline: true`` on
    reconnection (OCPP 2.x E04/E12: seqNo continuous, the CSMS drops what it saw already)."""
    needs_pending: tuple[float, datetime] | None = None
    """The charging needs of a transaction started offline (energy [kWh], departure), sent once back."""
    energy_kwh_by_transaction: dict[str, list[float]] = field(default_factory=dict)
    """Per transaction: [kWh charged, kWh discharged] as the simulator applied them (what the meter counts)."""
    last_energy_kwh: float = 0.0
    """The EV's battery energy at the latest report (what its SoC at departure follows from)."""
    last_failure: str | None = None
    """Why the last request got no answer (the exception's name), None after an answer."""
    connection: ClientConnection | None = None
    handler: Site201 | Site21 | Site16 | None = None
    task: asyncio.Task[None] | None = None
    booted: bool = False
    pending: list[Any] = field(default_factory=list)
    reconnect_attempts: int = 0
    """Failed reconnection attempts in a row (the back-off's exponent)."""
    next_reconnect: float = 0.0
    """time.monotonic() before which it does not try to reconnect."""
    refused: Counter[str] = field(default_factory=Counter)
    """Requests the CSMS answered with a CALLERROR, by action."""
    clock: tuple[datetime, float] | None = None
    """The station's clock: the simulated time of its last report and when it made it (time.monotonic())."""
    replay: str = ""
    """The replay this station runs in (the simulator's epoch): part of its transaction ids."""
    current_ev: EVParameters | None = None
    """The EV at the port this step when it is not the fleet's ``ev`` (a mixed fleet)."""

    async def take_profile(self, profile: dict[str, Any]) -> Any:
        """A SetChargingProfile of any version (2.x: a list of schedules, 1.6: one; 1.6's transaction id is a
        number): kept if it is a TxProfile in W for this transaction, refused otherwise or when it discharges a
        charge point that cannot; applied only while active in the station's own clock (the simulated time of its
        last report, advanced by the wall time since: a real station's clock runs at wall rate once set)."""
        schedule = profile["charging_schedule"]
        schedule = schedule[0] if isinstance(schedule, list) else schedule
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
        return RESULTS[self.version].SetChargingProfile(status="Accepted" if watts is not None else "Rejected")

    @property
    def battery(self) -> EVParameters:
        """The connected EV's parameters (what it announces in NotifyEVChargingNeeds)."""
        return self.current_ev or self.ev

    def clock_now(self) -> tuple[datetime, datetime]:
        """(the step of the last report, the station's clock now)."""
        if self.clock is None:
            now = datetime.now(UTC)
            return now, now
        stamp, at = self.clock
        return stamp, stamp + timedelta(seconds=time.monotonic() - at)

    @property
    def bidirectional(self) -> bool:
        return self.version == "ocpp2.1"

    @property
    def connected(self) -> bool:
        return self.handler is not None

    async def connect(
        self, url: str, tls: ssl.SSLContext | None, *, now: datetime, open_timeout_s: float = 30.0
    ) -> None:
        cred = self.credentials
        self.next_reconnect = 0.0
        token = base64.b64encode(f"{cred.charge_point_id}:{cred.password}".encode()).decode()
        self.connection = await connect(
            f"{url.rstrip('/')}/{cred.charge_point_id}",
            subprotocols=[Subprotocol(self.version)],
            additional_headers={"Authorization": f"Basic {token}"},
            ssl=tls,
            ping_interval=None,
            open_timeout=open_timeout_s,
            compression=None,  # OCPP frames are a few hundred bytes: deflate costs more than it saves
        )
        handler: Site201 | Site21 | Site16
        if self.version == "ocpp1.6":
            handler = Site16(cred.charge_point_id, self.connection, response_timeout=RESPONSE_TIMEOUT_S)
        elif self.version == "ocpp2.1":
            handler = Site21(cred.charge_point_id, self.connection, response_timeout=RESPONSE_TIMEOUT_S)
        else:
            handler = Site201(cred.charge_point_id, self.connection, response_timeout=RESPONSE_TIMEOUT_S)
        handler.emulated = self
        self.handler = handler
        self.task = asyncio.create_task(self._listen(handler))
        if self.version == "ocpp1.6":
            await self._connect_16(now)
            return
        if not self.booted:  # a reconnection after a network loss is not a reboot: no BootNotification
            station = {"model": "emulated V2G DC", "vendor_name": VENDOR}
            await self.call(CALLS[self.version].BootNotification(charging_station=station, reason="PowerUp"))
            self.booted = True
        status = "Occupied" if self.transaction_id else "Available"
        await self.call(
            CALLS[self.version].StatusNotification(
                timestamp=ocpp_timestamp(now), connector_status=status, evse_id=1, connector_id=1
            )
        )
        await self.send_queued()

    async def send_queued(self) -> None:
        """Send the TransactionEvents queued while offline, oldest first (stopping at the first that gets no
        answer again), then the charging needs of a transaction that started offline."""
        while self.offline_events and self.handler is not None:
            if await self.call(self.offline_events[0]) is None and self.last_failure != "OCPPError":
                return  # unreachable again: kept for the next reconnection
            self.offline_events.pop(0)
        if self.needs_pending is not None and self.transaction_id is not None and self.handler is not None:
            energy_kwh, departure = self.needs_pending
            self.needs_pending = None
            call = CALLS[self.version]
            await self.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs=self._needs(energy_kwh, departure)))

    async def send_event(self, request: Any) -> None:
        """A TransactionEvent now, or queued with ``offline: true`` while the CSMS cannot be reached (an
        unanswered one too: the CSMS ignores a seqNo it has seen, so resending never counts twice)."""
        if self.handler is None or self.offline_events:
            self.offline_events.append(replace(request, offline=True))
            return
        if await self.call(request) is None and self.last_failure != "OCPPError":
            self.offline_events.append(replace(request, offline=True))

    async def _connect_16(self, now: datetime) -> None:
        if not self.booted:
            await self.call(v16.call.BootNotification(charge_point_vendor=VENDOR, charge_point_model="emulated 1.6"))
            self.booted = True
        status = "Charging" if self.transaction_id else "Available"
        await self.call(
            v16.call.StatusNotification(
                connector_id=1, error_code="NoError", status=status, timestamp=ocpp_timestamp(now)
            )
        )

    async def _report_16(self, *, now: datetime, present: bool, arriving: bool, energy_kwh: float,
                         last_power_kw: float, step_h: float) -> None:  # fmt: skip
        """The 1.6 form of `report`: Start/StopTransaction and MeterValues (no charging needs: 1.6 has none)."""
        status = v16.call.StatusNotification
        if self.transaction_id is not None and (not present or arriving):
            self.meter_step(max(last_power_kw, 0.0), step_h)
            await self.call(v16.call.StopTransaction(
                meter_stop=round(self.energy_register_wh), timestamp=ocpp_timestamp(now),
                transaction_id=int(self.transaction_id), reason="EVDisconnected",
                id_tag=token_for(self.credentials.charger_id),
            ))  # fmt: skip
            self.transaction_id = None
            await self.call(status(connector_id=1, error_code="NoError", status="Available",
                                   timestamp=ocpp_timestamp(now)))  # fmt: skip
            last_power_kw = 0.0
        if not present:
            return
        if self.transaction_id is None:
            tag = token_for(self.credentials.charger_id)
            await self.call(status(connector_id=1, error_code="NoError", status="Preparing",
                                   timestamp=ocpp_timestamp(now)))  # fmt: skip
            await self.call(v16.call.Authorize(id_tag=tag))
            started = await self.call(v16.call.StartTransaction(
                connector_id=1, id_tag=tag, meter_start=round(self.energy_register_wh), timestamp=ocpp_timestamp(now)
            ))  # fmt: skip
            if started is None:  # refused: no transaction, no energy (the CSMS would not steer one anyway)
                return
            self.transaction_id = str(started.transaction_id)
        else:
            self.meter_step(max(last_power_kw, 0.0), step_h)
        samples = [
            {"value": f"{max(last_power_kw, 0.0) * 1000.0:.1f}", "measurand": "Power.Active.Import", "unit": "W"},
            {"value": f"{self.energy_register_wh:.1f}", "measurand": "Energy.Active.Import.Register", "unit": "Wh"},
            {"value": f"{100.0 * energy_kwh / self.battery.capacity_kwh:.6f}", "measurand": "SoC", "unit": "Percent"},
        ]
        meter = [{"timestamp": ocpp_timestamp(now), "sampled_value": samples}]
        await self.call(
            v16.call.MeterValues(connector_id=1, meter_value=meter, transaction_id=int(self.transaction_id))
        )

    async def _listen(self, handler: Site201 | Site21 | Site16) -> None:
        try:
            await handler.start()
        except Exception:  # the connection closed (or broke): the charge point is offline until reconnected
            pass
        finally:
            if self.handler is handler:
                self.handler = None

    async def disconnect(self) -> None:
        """Go offline on purpose (a test's network loss): no reconnection until `connect` is called again."""
        self.next_reconnect = float("inf")
        if self.connection is not None:
            await self.connection.close()
        if self.task is not None:
            await asyncio.gather(self.task, return_exceptions=True)
        self.handler, self.connection, self.task = None, None, None

    async def call(self, request: Any) -> Any:
        """Send a request; the answer, or None when the CSMS refused it (a CALLERROR), did not answer within
        ``RESPONSE_TIMEOUT_S`` or the connection is gone: logged and counted in ``refused``, as a station logs it
        and carries on (it reconnects at the next step, `EmulatedSite.reconnect`)."""
        if self.handler is None:
            return None
        # Requests built here; the CSMS validates what it receives (and a test validates these builders' output).
        try:
            answer = await self.handler.call(request, suppress=False, skip_schema_validation=True)
        except (OCPPError, TimeoutError, ConnectionClosed) as error:
            self.last_failure = "OCPPError" if isinstance(error, OCPPError) else type(error).__name__
            self.refused[type(request).__name__] += 1
            log.warning("%s: %s failed (%s): %s", self.credentials.charge_point_id, type(request).__name__,
                        type(error).__name__, error)  # fmt: skip
            return None
        self.last_failure = None
        return answer

    def _meter(self, now: datetime, energy_kwh: float, power_kw: float) -> list[dict[str, Any]]:
        samples = [
            {
                "value": max(power_kw, 0.0) * 1000.0,
                "measurand": "Power.Active.Import",
                "unit_of_measure": {"unit": "W"},
            },
            {
                "value": max(-power_kw, 0.0) * 1000.0,
                "measurand": "Power.Active.Export",
                "unit_of_measure": {"unit": "W"},
            },
            {"value": self.energy_register_wh, "measurand": "Energy.Active.Import.Register"},
            {"value": self.export_register_wh, "measurand": "Energy.Active.Export.Register"},
            {
                "value": 100.0 * energy_kwh / self.battery.capacity_kwh,
                "measurand": "SoC",
                "unit_of_measure": {"unit": "Percent"},
            },
        ]
        return [{"timestamp": ocpp_timestamp(now), "sampled_value": samples}]

    async def report(
        self,
        *,
        now: datetime,
        present: bool,
        arriving: bool,
        energy_kwh: float,
        departure: datetime,
        last_power_kw: float,
        step_h: float,
    ) -> None:
        """Tell the CSMS what changed at this port since the last report. Offline (2.x), the transaction goes on
        and its events are queued (`send_event`); status notifications and Authorize wait for the connection."""
        self.clock = (now, time.monotonic())
        if self.version == "ocpp1.6":
            if self.handler is not None:
                await self._report_16(now=now, present=present, arriving=arriving, energy_kwh=energy_kwh,
                                      last_power_kw=last_power_kw, step_h=step_h)  # fmt: skip
            return
        call = CALLS[self.version]
        online = self.handler is not None
        if self.transaction_id is not None and (not present or arriving):
            self.meter_step(last_power_kw, step_h)
            # The EV left with the energy the last step gave it (the world's own update; it is gone from the
            # telemetry, so its SoC comes from here).
            efficiency = self.battery.efficiency
            change = max(last_power_kw, 0.0) * efficiency - max(-last_power_kw, 0.0) / efficiency
            final = self._meter(now, self.last_energy_kwh + change * step_h, 0.0)
            await self.send_event(self._event(call, "Ended", "EVDeparted", now, final))
            self.transaction_id = None
            if online:
                await self.call(call.StatusNotification(
                    timestamp=ocpp_timestamp(now), connector_status="Available", evse_id=1, connector_id=1
                ))  # fmt: skip
            last_power_kw = 0.0
        if not present:
            return
        self.last_energy_kwh = energy_kwh
        if self.transaction_id is None:
            # Named by the replay, the station and the moment: a station that reports a step again (its simulator
            # resumed mid-step, `simulator.service.snapshot`) starts the same transaction, which the CSMS knows.
            name = f"{self.replay}/{self.credentials.charge_point_id}/{now.isoformat()}"
            self.transaction_id = uuid.uuid5(uuid.NAMESPACE_URL, name).hex
            self.energy_kwh_by_transaction[self.transaction_id] = [0.0, 0.0]
            meter = self._meter(now, energy_kwh, 0.0)
            # The driver's card, checked first as a station does (the CSMS's allow-list holds the site's tokens);
            # offline, the station starts on its local authorization and the CSMS checks the token on delivery.
            token = {"id_token": token_for(self.credentials.charger_id), "type": "ISO14443"}
            if online:
                await self.call(call.StatusNotification(
                    timestamp=ocpp_timestamp(now), connector_status="Occupied", evse_id=1, connector_id=1
                ))  # fmt: skip
                await self.call(call.Authorize(id_token=token))
            await self.send_event(self._event(call, "Started", "CablePluggedIn", now, meter, id_token=token))
            if self.handler is not None and not self.offline_events:
                needs = self._needs(energy_kwh, departure)
                await self.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs))
            else:
                self.needs_pending = (energy_kwh, departure)
            return
        self.meter_step(last_power_kw, step_h)
        meter = self._meter(now, energy_kwh, last_power_kw)
        await self.send_event(self._event(call, "Updated", "MeterValuePeriodic", now, meter))

    def meter_step(self, power_kw: float, step_h: float) -> None:
        """The meter over the last step: the power the simulator applied, into the registers and the
        transaction's own count."""
        charged, discharged = max(power_kw, 0.0) * step_h, max(-power_kw, 0.0) * step_h
        self.energy_register_wh += charged * 1000.0
        self.export_register_wh += discharged * 1000.0
        if self.transaction_id is not None:
            count = self.energy_kwh_by_transaction.setdefault(self.transaction_id, [0.0, 0.0])
            count[0] += charged
            count[1] += discharged

    def _event(
        self,
        call: Any,
        kind: str,
        trigger: str,
        now: datetime,
        meter: list[dict[str, Any]],
        *,
        id_token: dict[str, Any] | None = None,
    ) -> Any:
        self.seq_no += 1
        info: dict[str, Any] = {"transaction_id": self.transaction_id}
        if kind == "Ended":
            info["stopped_reason"] = "EVDisconnected"
        return call.TransactionEvent(
            event_type=kind,
            timestamp=ocpp_timestamp(now),
            trigger_reason=trigger,
            seq_no=self.seq_no,
            transaction_info=info,
            meter_value=meter,
            evse={"id": 1, "connector_id": 1},
            id_token=id_token,
        )

    def _needs(self, energy_kwh: float, departure: datetime) -> dict[str, Any]:
        ev = self.battery  # the EV now at the port: its own battery and limits in a mixed fleet
        wanted_wh = max(ev.desired_energy_kwh - energy_kwh, 0.0) * 1000.0
        max_current = round(ev.max_charge_kw * 1000.0 / DC_MAX_VOLTAGE_V)
        dc = {
            "ev_max_current": max_current,
            "ev_max_voltage": DC_MAX_VOLTAGE_V,
            "ev_max_power": round(ev.max_charge_kw * 1000.0),
            "ev_energy_capacity": round(ev.capacity_kwh * 1000.0),
            "energy_amount": round(wanted_wh),
            "state_of_charge": round(100.0 * energy_kwh / ev.capacity_kwh),
        }
        needs: dict[str, Any] = {"requested_energy_transfer": "DC", "departure_time": ocpp_timestamp(departure)}
        if self.version == "ocpp2.1":
            needs |= {
                "requested_energy_transfer": "DC_BPT",
                "available_energy_transfer": ["DC", "DC_BPT"],
                "control_mode": "ScheduledControl",
                "v2x_charging_parameters": {
                    "max_charge_power": ev.max_charge_kw * 1000.0,
                    "max_discharge_power": ev.max_discharge_kw * 1000.0,
                },
            }
        return needs | {"dc_charging_parameters": dc}


@dataclass(frozen=True)
class RetryBackOff:
    """How an emulated station reconnects (OCPP 2.0.1 OCPPCommCtrlr.RetryBackOff* variables)."""

    wait_minimum_s: float = 1.0
    """RetryBackOffWaitMinimum."""
    random_range_s: float = 1.0
    """RetryBackOffRandomRange: up to this much jitter on top."""
    repeat_times: int = 5
    """RetryBackOffRepeatTimes: how often the wait doubles."""
    open_timeout_s: float = 5.0
    """How long one attempt may take."""


def client_tls(ca_file: Path | None) -> ssl.SSLContext | None:
    """Trust the deployment's CA for ``wss://`` (None: plain ``ws://``)."""
    if ca_file is None:
        return None
    context = ssl.create_default_context(cafile=str(ca_file))
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


class EmulatedSite:
    """Every emulated charge point of the site, on one event loop."""

    def __init__(
        self,
        credentials: Iterable[ChargePointCredentials],
        *,
        url: str,
        ca_file: Path | None,
        ev: EVParameters,
        step_minutes: int,
        charging_only: Iterable[int] = (),
        rejects_profiles: Iterable[int] = (),
        versions: Sequence[str] = ("2.1",),
        retry: RetryBackOff | None = None,
    ) -> None:
        """``versions``: the OCPP versions of the site (``1.6``, ``2.0.1``, ``2.1``), dealt out to the chargers in
        turn (charger k speaks ``versions[k % len(versions)]``); ``charging_only`` ports speak 2.0.1 whatever."""
        unknown = sorted(set(versions) - set(VERSIONS))
        if unknown or not versions:
            raise ValueError(f"OCPP versions must be some of {', '.join(VERSIONS)}, got {list(versions)}")
        self.url, self.tls, self.step = url, client_tls(ca_file), timedelta(minutes=step_minutes)
        self.ev = ev
        self.retry = retry or RetryBackOff()
        self.random = random.Random(0)  # the jitter, reproducible
        self.reconnections: Counter[int] = Counter()
        """Successful reconnections per charger."""
        self.inbox = ProfileInbox()
        only, rejecting = set(charging_only), set(rejects_profiles)
        self.points = {
            c.charger_id: EmulatedChargePoint(
                c,
                "ocpp2.0.1" if c.charger_id in only else VERSIONS[versions[c.charger_id % len(versions)]],
                ev,
                self.inbox,
                c.charger_id in rejecting,
            )
            for c in credentials
        }

    async def connect_all(self, *, now: datetime) -> None:
        await asyncio.gather(*(point.connect(self.url, self.tls, now=now) for point in self.points.values()))
        log.info("%d emulated charge points connected to %s", len(self.points), self.url)

    async def reconnect(self, point: EmulatedChargePoint, *, now: datetime) -> None:
        """Try once to reconnect a charge point that lost its connection, as a station does: OCPP's back-off
        (RetryBackOffWaitMinimum doubled for each failed attempt, up to RetryBackOffRepeatTimes doublings, plus up
        to RetryBackOffRandomRange of jitter). A reconnection is not a reboot: no BootNotification."""
        if point.connected or not point.booted or time.monotonic() < point.next_reconnect:
            return
        try:
            await point.connect(self.url, self.tls, now=now, open_timeout_s=self.retry.open_timeout_s)
        except (OSError, TimeoutError, WebSocketException) as error:
            retry = self.retry
            wait = retry.wait_minimum_s * 2 ** min(point.reconnect_attempts, retry.repeat_times)
            point.reconnect_attempts += 1
            point.next_reconnect = time.monotonic() + wait + self.random.uniform(0.0, retry.random_range_s)
            log.debug("%s: reconnection %d failed (%s)", point.credentials.charge_point_id, point.reconnect_attempts,
                      error)  # fmt: skip
            return
        self.reconnections[point.credentials.charger_id] += 1
        point.reconnect_attempts = 0
        log.info("%s reconnected", point.credentials.charge_point_id)

    async def report(self, telemetry: FleetTelemetry, last_power_kw: Any) -> None:
        """Every charge point's report for the telemetry's step, all answered before this returns (those that lost
        their connection try to reconnect first, `reconnect`)."""
        now = telemetry.time.astimezone(UTC)
        await asyncio.gather(*(self.reconnect(point, now=now) for point in self.points.values()))
        if telemetry.ev_capacity_kwh is not None:  # a mixed fleet: each port's EV its own battery and limits
            assert telemetry.ev_max_charge_kw is not None and telemetry.ev_max_discharge_kw is not None
            share = self.ev.desired_energy_kwh / self.ev.capacity_kwh
            for charger, point in self.points.items():
                capacity = float(telemetry.ev_capacity_kwh[charger])
                point.current_ev = replace(
                    self.ev,
                    capacity_kwh=capacity,
                    desired_energy_kwh=share * capacity,
                    max_charge_kw=float(telemetry.ev_max_charge_kw[charger]),
                    max_discharge_kw=float(telemetry.ev_max_discharge_kw[charger]),
                )
        arrivals = set(telemetry.arrivals)
        step_h = self.step.total_seconds() / 3600.0
        calls = []
        for charger, point in self.points.items():
            calls.append(
                point.report(
                    now=now,
                    present=bool(telemetry.present[charger]),
                    arriving=charger in arrivals,
                    energy_kwh=float(telemetry.energy_kwh[charger]),
                    departure=now + self.step * int(telemetry.steps_left[charger]),
                    last_power_kw=float(last_power_kw[charger]),
                    step_h=step_h,
                )
            )
        await asyncio.gather(*calls)

    async def profiles(self, start: datetime, *, timeout_s: float) -> dict[int, float]:
        """The kW each connected charge point with a transaction holds for the step at ``start``: the latest
        profile it was sent during that step, if its schedule was active on arrival (waits at most ``timeout_s``
        for all of them); 0 where rejected, missing chargers are left out."""
        start = start.astimezone(UTC)
        expected = {c for c, p in self.points.items() if p.connected and p.transaction_id is not None}

        def active() -> dict[int, Received]:
            return {c: r for c, r in self.inbox.latest.items() if c in expected and r.step == start and r.active}

        async with self.inbox.changed:
            try:
                await asyncio.wait_for(self.inbox.changed.wait_for(lambda: expected <= set(active())), timeout_s)
            except TimeoutError:
                missing = sorted(expected - set(active()))
                log.warning("no profile for step %s from %d charge points: %s", start, len(missing), missing[:10])
            got = active()
        return {c: (r.watts or 0.0) / 1000.0 for c, r in got.items()}

    async def close(self) -> None:
        await asyncio.gather(*(point.disconnect() for point in self.points.values()), return_exceptions=True)


class LoopThread:
    """An event loop of its own thread, so that the simulator's synchronous step loop can drive the site."""

    def __init__(self) -> None:
        import threading

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="ocpp-site", daemon=True)
        self.thread.start()

    def run(self, coroutine: Any, *, timeout_s: float | None = None) -> Any:
        return asyncio.run_coroutine_threadsafe(coroutine, self.loop).result(timeout_s)

    def close(self) -> None:
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)
