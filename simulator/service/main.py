"""The simulator service loop. Each step: announce the clock (the DSO feed answers with that step's data),
publish the fleet's telemetry, wait for the agent's setpoints (at most ``setpoint_timeout_s``), apply them
through the environment's own step, run the power flow and publish the measured voltages.

How the chargers take the decision is the link ``chargers_via`` names, chosen once at start
(`simulator.service.links`): the setpoints direct over zenoh, or emulated OCPP charge points behind the CSMS
gateway whose charging profiles are the powers applied."""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services import codec
from services.clock import StepClock
from services.keys import Keys, payload_limit_bytes
from services.lifecycle import run_service, serve_metrics
from services.zenoh_session import ZenohSession
from simulator.physics.env import ChargingEnv
from simulator.physics.runtime import set_threads
from simulator.physics.scenario_source import ScenarioSource

from . import snapshot
from .config import SimSettings
from .links import ChargerLink, link_for
from .metrics import Tally, registry_for
from .site_day import SiteDay, without_ports

log = logging.getLogger("simulator")
WARMUP_GRACE_S = 0.5
"""Pause after the peers are up, for the agent to warm its setpoints route (see `services.zenoh_session.WARMUP`)."""


def wait_for_peers(
    session: ZenohSession, keys: Keys, settings: SimSettings, peers: tuple[str, ...], stop: threading.Event
) -> None:
    deadline = time.monotonic() + settings.wait_for_peers_s
    for service in peers:
        while not session.alive(keys.alive(service), timeout_s=0.5):
            if stop.is_set() or time.monotonic() > deadline:
                log.warning("%s is not up after %.0f s; starting anyway", service, settings.wait_for_peers_s)
                return
            time.sleep(0.2)


@dataclass
class Replay:
    """What a replay has done so far: the day it is on, its epoch, and every day's row, setpoints and voltages
    (kept in the state file, so that a restarted simulator picks up where it was)."""

    day: int
    epoch: str
    days: list[dict[str, Any]] = field(default_factory=list)
    applied: list[np.ndarray] = field(default_factory=list)
    vm_pu: list[np.ndarray] = field(default_factory=list)


def run(settings: SimSettings, stop: threading.Event) -> dict[str, Any]:
    """Replay ``settings.days`` days (or until ``stop``); returns the summary it also writes."""
    set_threads(1)
    source = ScenarioSource(**settings.replay_case())
    keys = settings.keys
    env = ChargingEnv(source.feeder, n_chargers=settings.chargers)
    tally = Tally(keys)
    setting = "SIM_METRICS_PORT (launcher: --simulator-metrics-port)"
    metrics = serve_metrics(
        registry_for(tally), host=settings.metrics_host, port=settings.metrics_port, setting=setting
    )
    external = sorted(set(settings.external_charge_points))
    limit = payload_limit_bytes(source.feeder.n_buses, settings.chargers)
    link = link_for(settings)
    with settings.open_session() as session:
        tally.dropped = session.dropped
        link.open(session, keys, max_bytes=limit)
        session.declare(keys.clock, keys.voltages)
        session.announce(keys.alive("simulator"))
        peers = link.peers if settings.dso_feed else tuple(p for p in link.peers if p != "dso_feed")
        wait_for_peers(session, keys, settings, peers, stop)
        case = {k: str(v) for k, v in settings.replay_case().items()} | {"site": settings.site}
        saved = snapshot.load(settings.state_file, case) if settings.state_file is not None else None
        if saved is not None and settings.days and saved.day >= settings.days:
            saved = None  # that replay finished its days: a simulator started again begins a new one
        replay = resume(settings, saved)
        world = SiteDay(env, without_ports(source.day(replay.day), external), site=settings.site,
                        first_step=replay.day * source.n_steps, epoch=replay.epoch)  # fmt: skip
        if saved is not None:
            fast_forward(world, saved.applied, external, tally)
            tally.missed_setpoints = saved.missed_setpoints
            tally.rejected.update(saved.rejected)
            log.info("resuming replay %s at step %d (day %d) from %s", replay.epoch, world.step, replay.day,
                     settings.state_file)  # fmt: skip
        else:
            log.info("replay epoch %s", replay.epoch)
        session.warm(keys.clock, size=len(codec.encode(world.clock())))
        session.warm(keys.voltages, size=16 * source.feeder.n_buses + 256)
        link.start(session, world, keys, points=saved.points if saved is not None else None)
        stop.wait(WARMUP_GRACE_S)
        try:
            replay_days(settings, source, env, session, link, tally, stop, replay, world, case)
        finally:
            transactions = link.transactions()
            link.close()
    if metrics is not None:
        metrics.shutdown()
    return write_summary(settings, source.feeder.n_buses, replay, tally, transactions)


def resume(settings: SimSettings, saved: snapshot.Snapshot | None) -> Replay:
    """A new replay (its own epoch: receivers recognise it), or the saved one with its days so far."""
    if saved is None:
        return Replay(day=0, epoch=uuid.uuid4().hex[:16])
    replay = Replay(day=saved.day, epoch=saved.epoch)
    if settings.state_file is not None:
        replay.days = saved.days
        replay.applied, replay.vm_pu = snapshot.load_days(settings.state_file)
    return replay


def replay_days(
    settings: SimSettings, source: ScenarioSource, env: ChargingEnv, session: ZenohSession, link: ChargerLink,
    tally: Tally, stop: threading.Event, replay: Replay, world: SiteDay, case: dict[str, str],
) -> None:  # fmt: skip
    """Step the days at the configured pace, each step's voltages published and counted, the state kept."""
    keys, clock, external = (
        settings.keys,
        StepClock(settings.step_seconds),
        sorted(set(settings.external_charge_points)),
    )
    first = True
    while not stop.is_set() and (settings.days == 0 or replay.day < settings.days):
        if not first:
            scenario = without_ports(source.day(replay.day), external)
            world = SiteDay(env, scenario, site=settings.site, first_step=replay.day * source.n_steps,
                            epoch=replay.epoch)  # fmt: skip
        first = False
        log.info("day %d: %s, %d EV sessions", replay.day, world.time, world.scenario.n_sessions)
        while not world.done and not stop.is_set():
            if not clock.wait_next(stop):
                break
            voltages = link.step(session, world, keys, tally, stop)
            session.publish(keys.voltages, codec.encode(voltages))
            dt_h = world.scenario.step_minutes / 60.0
            tally.step(world.applied[-1], voltages.vm_pu, voltages.violation_pu, dt_h=dt_h)
            if settings.state_file is not None:
                keep(settings.state_file, case, replay.epoch, replay.day, world, replay.days, link, tally)
        if world.done:
            row = {"day": replay.day, "start": str(world.scenario.start), **env.metrics.per_scenario()[0],
                   "ev_sessions": world.scenario.n_sessions}  # fmt: skip
            replay.days.append(row)
            log.info("day %d done: %s", replay.day, json.dumps(row))
        replay.applied.extend(world.applied)
        replay.vm_pu.extend(world.vm_pu)
        replay.day += 1
        if world.done and settings.state_file is not None:
            snapshot.save_days(settings.state_file, replay.applied, replay.vm_pu)
            keep(settings.state_file, case, replay.epoch, replay.day, None, replay.days, link, tally)


def write_summary(
    settings: SimSettings, n_buses: int, replay: Replay, tally: Tally, transactions: dict[str, Any] | None
) -> dict[str, Any]:
    """The replay's summary (days, rejections, steps without setpoints; the stations' transactions on OCPP),
    written with its setpoints and voltages to ``summary_dir``."""
    applied, vm_pu = replay.applied, replay.vm_pu
    rejected, missed = dict(tally.rejections()), tally.missed_setpoints
    summary = {"days": replay.days, "rejected": rejected, "missed_setpoints": missed, "steps": len(applied)}
    if transactions is not None:
        # Each emulated station's transactions with the energy the simulator applied (what a CSMS should bill).
        summary["transactions"] = transactions
    if settings.summary_dir is not None:
        settings.summary_dir.mkdir(parents=True, exist_ok=True)
        (settings.summary_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        np.save(settings.summary_dir / "power_kw.npy", np.array(applied).reshape(len(applied), settings.chargers))
        np.save(settings.summary_dir / "vm_pu.npy", np.array(vm_pu).reshape(len(vm_pu), n_buses))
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
    link: ChargerLink, tally: Tally,
) -> None:  # fmt: skip
    """The replay's progress after a step (``world`` None: the day is over, the next starts from its first step)."""
    applied = snapshot.as_rows(world.applied) if world is not None else []
    points = link.points_state()
    snapshot.save(path, snapshot.Snapshot(
        case=case, epoch=epoch, day=day, applied=applied, days=days, points=points,
        missed_setpoints=tally.missed_setpoints, rejected=dict(tally.rejected),
    ))  # fmt: skip


def main() -> None:
    """``python -m simulator.service``."""
    run_service(SimSettings, "simulator", run, command="python -m simulator.service")
