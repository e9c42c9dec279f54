"""The simulator service loop. Each step: announce the clock (the DSO feed answers with that step's data),
publish the fleet's telemetry, wait for the agent's setpoints (at most ``setpoint_timeout_s``), apply them
through the environment's own step, run the power flow and publish the measured voltages.

With ``chargers_via = "ocpp"`` the chargers are emulated OCPP charge points behind the CSMS gateway instead: each
step they report to the CSMS first (which publishes the fleet telemetry on the clock), and the powers applied are
the charging profiles they received, plus the power external charge points reported, as load on their bus."""

from __future__ import annotations

import gc
import json
import logging
import threading
import time
import uuid
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from services import codec
from services.charge_points import load_site
from services.clock import StepClock
from services.keys import Keys, payload_limit_bytes
from services.lifecycle import run_service, serve_metrics
from services.schemas import MeteredPower, Setpoints
from services.zenoh_session import Received, ZenohSession
from simulator.physics.env import ChargingEnv
from simulator.physics.runtime import set_threads
from simulator.physics.scenario_source import ScenarioSource

from . import snapshot
from .chargepoints import EmulatedSite, LoopThread
from .config import SimSettings
from .metrics import Tally, registry_for
from .site_day import SiteDay, without_ports

log = logging.getLogger("simulator")
WARMUP_GRACE_S = 0.5
"""Pause after the peers are up, for the agent to warm its setpoints route (see `services.zenoh_session.WARMUP`)."""


def wait_for_peers(session: ZenohSession, keys: Keys, settings: SimSettings, stop: threading.Event) -> None:
    deadline = time.monotonic() + settings.wait_for_peers_s
    peers = ("dso_feed", "cpo_agent") + (("csms",) if settings.chargers_via == "ocpp" else ())
    for service in peers:
        while not session.alive(keys.alive(service), timeout_s=0.5):
            if stop.is_set() or time.monotonic() > deadline:
                log.warning("%s is not up after %.0f s; starting anyway", service, settings.wait_for_peers_s)
                return
            time.sleep(0.2)


def run(settings: SimSettings, stop: threading.Event) -> dict[str, Any]:
    """Replay ``settings.days`` days (or until ``stop``); returns the summary it also writes."""
    set_threads(1)
    source = ScenarioSource(**settings.replay_case())
    keys = Keys(settings.feeder, settings.site)
    env = ChargingEnv(source.feeder, n_chargers=settings.chargers)
    tally = Tally(keys)
    setting = "SIM_METRICS_PORT (launcher: --simulator-metrics-port)"
    metrics = serve_metrics(
        registry_for(tally), host=settings.metrics_host, port=settings.metrics_port, setting=setting
    )
    days: list[dict[str, Any]] = []
    applied: list[np.ndarray] = []
    vm_pu: list[np.ndarray] = []
    ocpp = settings.chargers_via == "ocpp"
    external = sorted(set(settings.external_charge_points))
    limit = payload_limit_bytes(source.feeder.n_buses, settings.chargers)
    site: OcppSite | None = None
    with settings.open_session() as session:
        tally.dropped = session.dropped
        session.subscribe(keys.setpoints, max_bytes=limit)
        if ocpp:
            session.subscribe(keys.csms_metered, max_bytes=limit)
        session.declare(keys.clock, keys.voltages, *(() if ocpp else (keys.fleet,)))
        session.announce(keys.alive("simulator"))
        wait_for_peers(session, keys, settings, stop)
        case = {k: str(v) for k, v in settings.replay_case().items()} | {"site": settings.site}
        saved = snapshot.load(settings.state_file, case) if settings.state_file is not None else None
        if saved is not None and settings.days and saved.day >= settings.days:
            saved = None  # that replay finished its days: a simulator started again begins a new one
        day = saved.day if saved is not None else 0
        epoch = saved.epoch if saved is not None else uuid.uuid4().hex[:16]  # receivers recognise a new replay
        if saved is not None and settings.state_file is not None:
            days = saved.days
            applied, vm_pu = snapshot.load_days(settings.state_file)
        world = SiteDay(env, without_ports(source.day(day), external), site=settings.site,
                        first_step=day * source.n_steps, epoch=epoch)  # fmt: skip
        if saved is not None:
            fast_forward(world, saved.applied, external, tally)
            tally.missed_setpoints = saved.missed_setpoints
            tally.rejected.update(saved.rejected)
            log.info("resuming replay %s at step %d (day %d) from %s", epoch, world.step, day, settings.state_file)
        else:
            log.info("replay epoch %s", epoch)
        session.warm(keys.clock, size=len(codec.encode(world.clock())))
        if not ocpp:
            session.warm(keys.fleet, size=len(codec.encode(world.telemetry())))
        session.warm(keys.voltages, size=16 * source.feeder.n_buses + 256)
        if ocpp:
            site = OcppSite(settings, world, points=saved.points if saved is not None else None)
        stop.wait(WARMUP_GRACE_S)
        clock = StepClock(settings.step_seconds)
        first = True
        try:
            while not stop.is_set() and (settings.days == 0 or day < settings.days):
                if not first:
                    first_step = day * source.n_steps
                    scenario = without_ports(source.day(day), external)
                    world = SiteDay(env, scenario, site=settings.site, first_step=first_step, epoch=epoch)
                first = False
                log.info("day %d: %s, %d EV sessions", day, world.time, world.scenario.n_sessions)
                while not world.done and not stop.is_set():
                    if not clock.wait_next(stop):
                        break
                    if site is not None:
                        voltages = site.step(session, world, keys, tally, stop)
                    else:
                        session.publish(keys.clock, codec.encode(world.clock()))
                        session.publish(keys.fleet, codec.encode(world.telemetry()))
                        setpoints = await_setpoints(session, world, settings.setpoint_timeout_s, tally.rejected, stop)
                        if setpoints is None:
                            tally.missed_setpoints += 1
                            log.warning("no valid setpoints for step %d: chargers idle at 0 kW", world.step)
                        voltages = world.apply(setpoints)
                    session.publish(keys.voltages, codec.encode(voltages))
                    dt_h = world.scenario.step_minutes / 60.0
                    tally.step(world.applied[-1], voltages.vm_pu, voltages.violation_pu, dt_h=dt_h)
                    if settings.state_file is not None:
                        keep(settings.state_file, case, epoch, day, world, days, site, tally)
                if world.done:
                    days.append(
                        {
                            "day": day,
                            "start": str(world.scenario.start),
                            **env.metrics.per_scenario()[0],
                            "ev_sessions": world.scenario.n_sessions,
                        }
                    )
                    log.info("day %d done: %s", day, json.dumps(days[-1]))
                applied.extend(world.applied)
                vm_pu.extend(world.vm_pu)
                day += 1
                if world.done and settings.state_file is not None:
                    snapshot.save_days(settings.state_file, applied, vm_pu)
                    keep(settings.state_file, case, epoch, day, None, days, site, tally)
        finally:
            transactions = site.transactions() if site is not None else {}
            if site is not None:
                site.close()
    if metrics is not None:
        metrics.shutdown()
    rejected, missed = dict(tally.rejections()), tally.missed_setpoints
    summary = {"days": days, "rejected": rejected, "missed_setpoints": missed, "steps": len(applied)}
    if site is not None:
        # Each emulated station's transactions with the energy the simulator applied (what a CSMS should bill).
        summary["transactions"] = transactions
    if settings.summary_dir is not None:
        settings.summary_dir.mkdir(parents=True, exist_ok=True)
        (settings.summary_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        np.save(settings.summary_dir / "power_kw.npy", np.array(applied).reshape(len(applied), settings.chargers))
        np.save(settings.summary_dir / "vm_pu.npy", np.array(vm_pu).reshape(len(vm_pu), source.feeder.n_buses))
    log.info("stopped after %d steps; %d without setpoints; rejected %s", len(applied), missed, rejected)
    return summary


def fast_forward(world: SiteDay, applied: list[list[float]], external: list[int], tally: Tally) -> None:
    """Step a fresh world through the powers a previous run applied: the same energies, metrics and voltages."""
    for row in applied:
        power = np.asarray(row, dtype=float)
        voltages = world.apply_power(power, source="agent", external_kw={c: float(power[c]) for c in external})
        tally.step(world.applied[-1], voltages.vm_pu, voltages.violation_pu, dt_h=world.scenario.step_minutes / 60.0)


def keep(
    path: Any, case: dict[str, Any], epoch: str, day: int, world: SiteDay | None, days: list[dict[str, Any]],
    site: OcppSite | None, tally: Tally,
) -> None:  # fmt: skip
    """The replay's progress after a step (``world`` None: the day is over, the next starts from its first step)."""
    applied = snapshot.as_rows(world.applied) if world is not None else []
    points = snapshot.points_state(site.site) if site is not None else {}
    snapshot.save(path, snapshot.Snapshot(
        case=case, epoch=epoch, day=day, applied=applied, days=days, points=points,
        missed_setpoints=tally.missed_setpoints, rejected=dict(tally.rejected),
    ))  # fmt: skip


class OcppSite:
    """The emulated OCPP charge points of the site, on their own event loop, stepped with the world."""

    def __init__(self, settings: SimSettings, world: SiteDay, *, points: dict[str, Any] | None = None) -> None:
        if settings.charge_points is None or not settings.charge_points.is_file():
            raise FileNotFoundError(
                f"no charge point credentials at {settings.charge_points}: set SIM_CHARGE_POINTS to the site.json "
                "of python -m services.charge_points (the launcher writes <out>/charge_points/)"
            )
        self.settings = settings
        self.external = sorted(set(settings.external_charge_points))
        # The charge points trust the OCPP CA, which signs the CSMS's wss:// certificate (services.certs).
        ca_file = None if settings.insecure or settings.certs is None else settings.certs / "ocpp_ca.pem"
        self.site = EmulatedSite(
            load_site(settings.charge_points),
            url=settings.csms_url,
            ca_file=ca_file,
            ev=world.scenario.ev,
            step_minutes=world.scenario.step_minutes,
            charging_only=settings.ocpp201_chargers,
            rejects_profiles=settings.ocpp_reject_profiles,
            versions=settings.ocpp_versions,
        )
        for point in self.site.points.values():
            point.replay = world.epoch
        if points:  # resumed: the charge points keep their transactions, registers and seqNo (no reboot)
            snapshot.restore_points(self.site, points)
        self.loop = LoopThread()
        self.loop.run(self.site.connect_all(now=world.time.to_pydatetime()), timeout_s=120)
        gc.freeze()  # connected charge points live all day: keep full collections off them (as the CSMS does)
        self.metered: dict[int, float] = {}

    def transactions(self) -> dict[str, dict[str, Any]]:
        """Every transaction the emulated stations ran: charge point, kWh charged and discharged as applied."""
        return {
            transaction: {
                "charge_point_id": point.credentials.charge_point_id,
                "energy_charged_kwh": charged,
                "energy_discharged_kwh": discharged,
            }
            for point in self.site.points.values()
            for transaction, (charged, discharged) in point.energy_kwh_by_transaction.items()
        }

    def step(self, session: ZenohSession, world: SiteDay, keys: Keys, tally: Tally, stop: threading.Event) -> Any:
        """One step through OCPP: reports, clock, the agent's decision, profiles, then the power flow.

        The powers come from the charging profiles alone. The agent's setpoints only pace the day: waiting for
        them keeps the clock in step with the agent when no EV is plugged in and no profile would come (without
        it the clock ran ahead of the fleet telemetry and the agent rejected feed steps as implausible)."""
        telemetry = world.telemetry()
        last = world.applied[-1] if world.env.t > 0 else np.zeros(world.scenario.n_chargers)
        self.loop.run(self.site.report(telemetry, last), timeout_s=60)
        session.publish(keys.clock, codec.encode(world.clock()))
        start = world.time.to_pydatetime()
        timeout_s = self.settings.setpoint_timeout_s

        def take_metered(received: Received) -> bool:
            return self._take_metered(received, world, keys, tally.rejected)

        decided = await_setpoints(session, world, timeout_s, tally.rejected, stop, other=take_metered)
        profiles = self.loop.run(self.site.profiles(start, timeout_s=timeout_s), timeout_s=timeout_s + 30)
        power = np.zeros(world.scenario.n_chargers)
        for charger, kw in profiles.items():
            power[charger] = kw
        expected = int(telemetry.present.sum())
        if decided is None or (expected and not profiles):
            tally.missed_setpoints += 1
            what = "no decision of the agent" if decided is None else "no charging profile"
            log.warning("%s for step %d: chargers without a profile idle at 0 kW", what, world.step)
        while (received := session.next(timeout_s=0.0)) is not None:  # what came in while the profiles did
            if not take_metered(received):
                world.check_setpoints(received.payload, tally.rejected)  # late or repeated: counted, not used
        external = {c: self.metered.get(c, 0.0) for c in self.external}
        return world.apply_power(power, source="agent" if profiles else "idle_fallback", external_kw=external)

    def _take_metered(self, received: Received, world: SiteDay, keys: Keys, rejected: Counter[str]) -> bool:
        """Take in a sample of the CSMS's metered power (the external ports' load); False for the setpoints."""
        if received.key == keys.setpoints:
            return False
        try:
            message = codec.decode(received.payload, MeteredPower)
        except codec.MessageError as exc:
            rejected[exc.reason] += 1
            log.warning("rejected metered power: %s", exc)
            return True
        if message.site != world.site or message.epoch != world.epoch:
            rejected["wrong_epoch" if message.site == world.site else "wrong_site"] += 1
            return True
        self.metered.update(zip(message.charger_ids, message.power_kw, strict=True))
        return True

    def close(self) -> None:
        try:
            self.loop.run(self.site.close(), timeout_s=30)
        finally:
            self.loop.close()


def await_setpoints(
    session: ZenohSession,
    world: SiteDay,
    timeout_s: float,
    rejected: Counter[str],
    stop: threading.Event,
    *,
    other: Callable[[Received], bool] | None = None,
) -> Setpoints | None:
    """The valid setpoints of the world's step, or None after ``timeout_s``; ``other`` takes the samples of any
    other subscribed key (it returns False for a setpoints sample)."""
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        received = session.next(timeout_s=min(0.2, deadline - time.monotonic()))
        if received is not None and (other is None or not other(received)):
            setpoints = world.check_setpoints(received.payload, rejected)
            if setpoints is not None:
                return setpoints
        if time.monotonic() >= deadline:
            return None
    return None


def main() -> None:
    """``python -m simulator.service``."""
    run_service(SimSettings, "simulator", run, command="python -m simulator.service")
