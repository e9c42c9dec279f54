"""Telemetry: what the CSMS publishes of its site each step, from what the charge points reported: the fleet the
agent observes (`services.schemas.FleetTelemetry`) and the power each charger drew (`MeteredPower`)."""

from __future__ import annotations

from dataclasses import asdict
from datetime import timedelta

import numpy as np

from services.ocpp.plausibility import RATING_MARGIN
from services.schemas import Clock, FleetTelemetry, MeteredPower

from .provisioning import Provisioning
from .site import SiteState


class Telemetry:
    def __init__(self, state: SiteState, provisioning: Provisioning) -> None:
        self.state, self.provisioning = state, provisioning

    def fleet(self, clock: Clock) -> FleetTelemetry:
        """The site's fleet at ``clock``'s step: present only what an accepted idToken authorized; what the EV
        announced (NotifyEVChargingNeeds) within the EVSE's rating, the site's EV otherwise."""
        state, ev = self.state, self.state.ev
        n = state.charger_ids.size
        present, energy, steps_left = np.zeros(n, np.int64), np.zeros(n), np.zeros(n, np.int64)
        capacity = np.full(n, ev.capacity_kwh)
        max_charge, max_discharge = np.full(n, ev.max_charge_kw), np.full(n, ev.max_discharge_kw)
        step = timedelta(minutes=clock.step_minutes)
        day_end = clock.n_steps - clock.step % clock.n_steps
        arrivals, departures = [], []
        for charger, port in state.ports.items():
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
            rating = self.provisioning.port_rating_kw(port)
            capacity[charger] = session.capacity_kwh or ev.capacity_kwh
            charge = session.max_charge_kw if session.max_charge_kw is not None else ev.max_charge_kw
            discharge = session.max_discharge_kw if session.max_discharge_kw is not None else ev.max_discharge_kw
            max_charge[charger], max_discharge[charger] = min(charge, rating), min(discharge, rating)
            # From the SoC in the battery the EV announced, else the site's EV as the clock names it now (a
            # report read before the day's first clock message is read again in the scenario's battery).
            stored = session.energy_kwh if session.soc_pct is None else session.soc_pct / 100.0 * capacity[charger]
            energy[charger] = float(np.clip(np.nan_to_num(stored), 0.0, capacity[charger]))
            left = day_end if session.departure is None else round((session.departure - clock.time) / step)
            steps_left[charger] = min(max(int(left), 1), 10 * clock.n_steps)
        uniform = bool(
            np.all(capacity == ev.capacity_kwh)
            and np.all(max_charge == ev.max_charge_kw)
            and np.all(max_discharge == ev.max_discharge_kw)
        )
        return FleetTelemetry(
            epoch=clock.epoch, step=clock.step, time=clock.time, site=state.site, charger_ids=state.charger_ids,
            charger_bus=state.charger_bus, present=present, energy_kwh=energy, steps_left=steps_left,
            arrivals=sorted(arrivals), departures=sorted(departures), step_minutes=clock.step_minutes, **asdict(ev),
            # Per-EV fields only when some EV is not the site's (the homogeneous fleet's messages stay as they were).
            ev_capacity_kwh=None if uniform else capacity,
            ev_max_charge_kw=None if uniform else max_charge,
            ev_max_discharge_kw=None if uniform else max_discharge,
        )  # fmt: skip

    def metered(self, clock: Clock) -> MeteredPower:
        """The power each port's charge point last reported (0 without a session)."""
        ids = sorted(self.state.ports)
        limit = self.state.rating_kw * RATING_MARGIN
        sessions = [self.state.ports[c].session for c in ids]
        reported = [s.power_kw if s is not None else 0.0 for s in sessions]
        power = [float(np.clip(np.nan_to_num(kw), -limit, limit)) for kw in reported]
        return MeteredPower(epoch=clock.epoch, step=clock.step, time=clock.time, site=self.state.site,
                            charger_ids=ids, power_kw=power)  # fmt: skip


__all__ = ["Telemetry"]
