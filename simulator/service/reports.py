"""What an emulated charge point tells the CSMS each step, before the simulated clock announces it: an EV that left
ends its transaction; one that arrived starts one (and, in 2.x, states its needs: departure in the simulated
clock, energy, battery capacity, bidirectional transfer for 2.1); one that stays sends its meter values (the power
applied last step, the registers, the SoC). Two flows, as the versions have them: TransactionEvents with the
station's own ids, queued while offline (2.x), and Start/StopTransaction with ids the CSMS hands out (1.6)."""

from __future__ import annotations

import time
import uuid
from datetime import datetime
from typing import TYPE_CHECKING

from services.id_tokens import token_for
from services.ocpp.dialects import Ocpp16, TransactionEvents

if TYPE_CHECKING:  # the station calls nothing of this module
    from .station import EmulatedChargePoint


async def report(
    point: EmulatedChargePoint, *, now: datetime, present: bool, arriving: bool, energy_kwh: float,
    departure: datetime, last_power_kw: float, step_h: float,
) -> None:  # fmt: skip
    """Tell the CSMS what changed at this port since the last report, in the flow of the station's version."""
    point.clock = (now, time.monotonic())
    if isinstance(point.dialect, Ocpp16):
        await report_start_stop(point, now=now, present=present, arriving=arriving, energy_kwh=energy_kwh,
                                last_power_kw=last_power_kw, step_h=step_h)  # fmt: skip
    else:
        await report_events(point, now=now, present=present, arriving=arriving, energy_kwh=energy_kwh,
                            departure=departure, last_power_kw=last_power_kw, step_h=step_h)  # fmt: skip


async def report_events(
    point: EmulatedChargePoint, *, now: datetime, present: bool, arriving: bool, energy_kwh: float,
    departure: datetime, last_power_kw: float, step_h: float,
) -> None:  # fmt: skip
    """OCPP 2.x. Offline, the transaction goes on and its events are queued (`EmulatedChargePoint.send_event`);
    status notifications and Authorize wait for the connection."""
    dialect, meter = point.dialect, point.meter
    assert isinstance(dialect, TransactionEvents)
    online = point.connected
    if point.transaction_id is not None and (not present or arriving):
        meter.step(last_power_kw, step_h, point.transaction_id)
        # The EV left with the energy the last step gave it (the world's own update; it is gone from the
        # telemetry, so its SoC comes from here).
        efficiency = point.battery.efficiency
        change = max(last_power_kw, 0.0) * efficiency - max(-last_power_kw, 0.0) / efficiency
        final = point.meter_value(now, meter.last_energy_kwh + change * step_h, 0.0)
        await point.send_event(event(point, "Ended", "EVDeparted", now, final))
        point.transaction_id = None
        if online:
            await point.call(dialect.status(now, "Available"))
        last_power_kw = 0.0
    if not present:
        return
    meter.last_energy_kwh = energy_kwh
    if point.transaction_id is not None:
        meter.step(last_power_kw, step_h, point.transaction_id)
        reading = point.meter_value(now, energy_kwh, last_power_kw)
        await point.send_event(event(point, "Updated", "MeterValuePeriodic", now, reading))
        return
    # Named by the replay, the station and the moment: a station that reports a step again (its simulator resumed
    # mid-step, `simulator.service.snapshot`) starts the same transaction, which the CSMS knows.
    name = f"{point.replay}/{point.cp_id}/{now.isoformat()}"
    point.transaction_id = uuid.uuid5(uuid.NAMESPACE_URL, name).hex
    meter.energy_kwh_by_transaction[point.transaction_id] = [0.0, 0.0]
    reading = point.meter_value(now, energy_kwh, 0.0)
    # The driver's card, checked first as a station does (the CSMS's allow-list holds the site's tokens); offline,
    # the station starts on its local authorization and the CSMS checks the token on delivery.
    token = token_for(point.credentials.charger_id)
    if online:
        await point.call(dialect.status(now, "Occupied"))
        await point.call(dialect.authorize(token))
    await point.send_event(event(point, "Started", "CablePluggedIn", now, reading, id_token=token))
    if point.connected and not point.offline_events:
        await point.call(point.needs(energy_kwh, departure))
    else:
        point.needs_pending = (energy_kwh, departure)


def event(
    point: EmulatedChargePoint, kind: str, trigger: str, now: datetime, meter: list, *, id_token: str | None = None
) -> object:
    """The station's next TransactionEvent (seqNo counted on)."""
    assert isinstance(point.dialect, TransactionEvents) and point.transaction_id is not None
    point.seq_no += 1
    return point.dialect.transaction_event(
        kind, trigger, now, seq_no=point.seq_no, transaction_id=point.transaction_id, meter=meter, id_token=id_token
    )


async def report_start_stop(
    point: EmulatedChargePoint, *, now: datetime, present: bool, arriving: bool, energy_kwh: float,
    last_power_kw: float, step_h: float,
) -> None:  # fmt: skip
    """OCPP 1.6: Start/StopTransaction and MeterValues, online only (no charging needs: 1.6 has none)."""
    dialect, meter = point.dialect, point.meter
    assert isinstance(dialect, Ocpp16)
    if not point.connected:
        return
    tag = token_for(point.credentials.charger_id)
    if point.transaction_id is not None and (not present or arriving):
        meter.step(max(last_power_kw, 0.0), step_h, point.transaction_id)
        await point.call(dialect.stop_transaction(point.transaction_id, now, meter.energy_register_wh, tag))
        point.transaction_id = None
        await point.call(dialect.status(now, "Available"))
        last_power_kw = 0.0
    if not present:
        return
    if point.transaction_id is None:
        await point.call(dialect.status(now, "Preparing"))
        await point.call(dialect.authorize(tag))
        started = await point.call(dialect.start_transaction(now, meter.energy_register_wh, tag))
        if started is None:  # refused: no transaction, no energy (the CSMS would not steer one anyway)
            return
        point.transaction_id = str(started.transaction_id)
    else:
        meter.step(max(last_power_kw, 0.0), step_h, point.transaction_id)
    reading = point.meter_value(now, energy_kwh, max(last_power_kw, 0.0))
    await point.call(dialect.meter_values(point.transaction_id, reading))


__all__ = ["report", "report_events", "report_start_stop"]
