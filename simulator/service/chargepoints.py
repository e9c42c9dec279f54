"""The emulated charging site: one OCPP charge point per charger (`simulator.service.station`), driven by the
replayed scenario exactly as the direct path is.

Each step, before the simulated clock announces it, every connected charge point tells the CSMS what changed at its
port (`simulator.service.reports`). Every request is answered before the clock goes out, so the CSMS's fleet
telemetry for the step is complete. Then each charge point keeps the TxProfile the CSMS sends it for the step
(`EmulatedSite.profiles`), and the grid simulator applies those powers through the battery model of
`simulator.physics.dynamics`.

What a charge point does not get (it rejected the profile, it is disconnected, none came in time) it does not
draw: 0 kW for that step, as the direct path idles without setpoints.
"""

from __future__ import annotations

import asyncio
import logging
import random
import ssl
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from websockets.exceptions import WebSocketException

from services.charge_points import ChargePointCredentials
from services.ocpp.dialects import DIALECTS, VERSIONS
from services.schemas import FleetTelemetry
from simulator.physics.fleet import EVParameters

from .inbox import ProfileInbox, Received
from .reports import report
from .station import EmulatedChargePoint

log = logging.getLogger("simulator")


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
                DIALECTS["ocpp2.0.1"] if c.charger_id in only else VERSIONS[versions[c.charger_id % len(versions)]],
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
        link = point.link
        if point.connected or not link.booted or time.monotonic() < link.next_reconnect:
            return
        try:
            await point.connect(self.url, self.tls, now=now, open_timeout_s=self.retry.open_timeout_s)
        except (OSError, TimeoutError, WebSocketException) as error:
            retry = self.retry
            wait = retry.wait_minimum_s * 2 ** min(link.reconnect_attempts, retry.repeat_times)
            link.reconnect_attempts += 1
            link.next_reconnect = time.monotonic() + wait + self.random.uniform(0.0, retry.random_range_s)
            log.debug("%s: reconnection %d failed (%s)", point.cp_id, link.reconnect_attempts, error)
            return
        self.reconnections[point.credentials.charger_id] += 1
        link.reconnect_attempts = 0
        log.info("%s reconnected", point.cp_id)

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
                report(
                    point,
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
