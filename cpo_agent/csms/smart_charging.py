"""Smart charging: one step's setpoints into a TxProfile per running transaction (OCPP 2.x block K, 1.6 Smart
Charging): within the EVSE's rating and the EV's announced limits, discharge only where the connection's dialect
can send it and the EV offered it (else 0 W, counted), absolute in the station's own clock, all sent at once and
every answer awaited at most ``profile_timeout_s``."""

from __future__ import annotations

import asyncio
import logging
import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
from ocpp.exceptions import OCPPError
from websockets.exceptions import ConnectionClosed

from services.ocpp.dialects import profile_watts
from services.schemas import Clock, Setpoints

from .provisioning import Provisioning
from .site import SiteState
from .state import Connection, Port

log = logging.getLogger("csms")
PROFILE_LEAD = timedelta(seconds=1)
"""How far before the charge point's clock a profile starts, so that it is active when it arrives."""


@dataclass(frozen=True)
class SteerReport:
    """What one step's steering did."""

    step: int
    sent: int
    accepted: int
    seconds: float


class SmartCharging:
    def __init__(self, state: SiteState, provisioning: Provisioning, *, profile_timeout_s: float = 2.0) -> None:
        self.state, self.provisioning = state, provisioning
        self.profile_timeout_s = profile_timeout_s
        self.last_clock: Clock | None = None

    def on_clock(self, clock: Clock) -> None:
        """A step begins: each station's clock as it reads now is where the step starts for it."""
        self.last_clock = clock
        for port in self.state.ports.values():
            port.step_stamp = None if port.station_clock is None else port.station_clock[0]

    def step_over(self, port: Port, step: timedelta) -> bool:
        """Whether the station's clock has passed the current step: it reported a step later (an emulated
        station's report stamps the simulated step) or a whole step of its wall clock went by. A re-decision of
        the step that crosses the next step's reports is then not sent: the station would take it as the next
        step's profile (its clock reads the next step) and run it beside other stations' next-step profiles."""
        if port.step_stamp is None or port.station_clock is None:
            return False
        # A difference, not a sum: a station's stamp at the calendar's end (only form is checked before the CSMS
        # knows the time) plus a step would overflow and stop every station's steering.
        return port.station_clock[0] - port.step_stamp >= step

    def limit_kw(self, port: Port, power_kw: float) -> float:
        """The setpoint within the EVSE's rating and the EV's announced charge and discharge limits, each cut
        counted (``evse_rating``, ``ev_max_charge``, ``ev_max_discharge``); 0 without an accepted idToken."""
        assert port.session is not None
        session, limited = port.session, self.state.counts.limited
        if not session.authorized:  # no accepted idToken: no energy, whatever the setpoint
            if power_kw != 0.0:
                limited[(port.cp_id, "not_authorized")] += 1
            return 0.0
        rating = self.provisioning.port_rating_kw(port)
        charge = session.max_charge_kw if session.max_charge_kw is not None else np.inf
        discharge = session.max_discharge_kw if session.max_discharge_kw is not None else np.inf
        limits = (("evse_rating", -rating, rating), ("ev_max_charge", -np.inf, charge),
                  ("ev_max_discharge", -discharge, np.inf))  # fmt: skip
        for reason, low, high in limits:
            if not low - 1e-9 <= power_kw <= high + 1e-9:
                limited[(port.cp_id, reason)] += 1
                power_kw = float(min(max(power_kw, low), high))
        return power_kw

    def profile(self, port: Port, power_kw: float, *, step: int, seconds: int) -> dict[str, Any]:
        """The TxProfile of one step for one port: W to 0.1 W (OCPP's resolution), within the EVSE's and the EV's
        limits; discharge only to a charge point that can and announced it, else 0 W and counted. Absolute,
        starting a second before the charge point's own clock reads now (`Provisioning.station_now`, floored to
        the second) and lasting one step, so that a station applies it on arrival whatever the replay's pace; the
        next step's profile (same stack level and purpose) replaces it."""
        assert port.session is not None and port.dialect is not None
        watts = round(self.limit_kw(port, power_kw) * 1000.0, 1)
        if watts < 0 and not port.bidirectional:
            self.state.counts.clipped[(port.cp_id, port.dialect.no_discharge_reason)] += 1
            watts = 0.0
        start = self.provisioning.station_now(port).replace(microsecond=0) - PROFILE_LEAD
        return port.dialect.charging_profile(
            profile_id=step + 1, transaction_id=port.session.transaction_id, watts=watts,
            bidirectional=port.bidirectional, start=start, seconds=seconds,
        )  # fmt: skip

    async def steer(self, setpoints: Setpoints) -> SteerReport:
        """Send every running transaction its profile for the setpoints' step, all at once, and wait for every
        answer (each at most ``profile_timeout_s``, so a silent station delays no other); count what was not
        accepted. A transaction the setpoints leave out (one not authorized, which the agent never saw) is held
        at 0 W."""
        started = time.perf_counter()
        seconds = round((self.last_clock.step_minutes if self.last_clock else 15) * 60)
        step = timedelta(seconds=seconds)
        ports = self.state.ports
        power = dict.fromkeys((c for c, p in ports.items() if p.session is not None), 0.0)
        power.update({c: kw for c, kw in zip(setpoints.charger_ids, setpoints.power_kw, strict=True) if c in power})
        calls, sent = [], []
        for charger, power_kw in power.items():
            port = ports[charger]
            if port.session is None:
                continue
            if port.connection is None:
                self.state.counts.profile_failures[(port.cp_id, "offline")] += 1
                continue
            if self.step_over(port, step):
                self.state.counts.late_profiles[port.cp_id] += 1
                log.debug("%s: not sent the profile of step %d, its clock is past it", port.cp_id, setpoints.step)
                continue
            profile = self.profile(port, power_kw, step=setpoints.step, seconds=seconds)
            calls.append(self.send_profile(port, port.connection, profile))
            sent.append((port, port.session.transaction_id, profile))
        results = await asyncio.gather(*calls)
        at, ledger = self.state.clock.now(), self.state.ledger
        for (port, transaction_id, profile), status in zip(sent, results, strict=True):
            ledger.profile(port, transaction_id, epoch=setpoints.epoch, step=setpoints.step,
                           limit_kw=profile_watts(profile) / 1000.0, status=status, at=at)  # fmt: skip
        ledger.seen([p for p in ports.values() if p.connection is not None], at)
        ledger.step_done()
        accepted = sum(status == "Accepted" for status in results)
        return SteerReport(setpoints.step, len(calls), accepted, time.perf_counter() - started)

    async def send_profile(self, port: Port, connection: Connection, profile: dict[str, Any]) -> str:
        """Send one profile; its answer's status (``Accepted``, ``Rejected``) or why there was none."""
        request = connection.dialect.set_charging_profile(profile)
        requests = self.state.counts.requests
        try:
            # The request is built here (its schema is checked in the tests); the answer's status is checked below.
            answer = await connection.call(request, suppress=False, skip_schema_validation=True)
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
                requests[(port.cp_id, "SetChargingProfile", "Accepted")] += 1
                return "Accepted"
            reason = str(answer.status)
        requests[(port.cp_id, "SetChargingProfile", reason)] += 1
        self.state.counts.profile_failures[(port.cp_id, reason)] += 1
        log.warning("%s: SetChargingProfile %s", port.cp_id, reason)
        return reason


__all__ = ["PROFILE_LEAD", "SmartCharging", "SteerReport"]
