"""The simulator service loop. Each step: announce the clock (the DSO feed answers with that step's data),
publish the fleet's telemetry, wait for the agent's setpoints (at most ``setpoint_timeout_s``), apply them
through the environment's own step, run the power flow and publish the measured voltages."""

from __future__ import annotations

import json
import logging
import threading
import time
import uuid
from collections import Counter
from typing import Any

import numpy as np

from services import codec
from services.clock import StepClock
from services.keys import Keys, payload_limit_bytes
from services.lifecycle import run_service, serve_metrics
from services.schemas import Setpoints
from services.zenoh_session import ZenohSession
from simulator.env import ChargingEnv
from simulator.runtime import set_threads
from simulator.scenario_source import ScenarioSource

from .config import SimSettings
from .metrics import Tally, registry_for
from .site_day import SiteDay

log = logging.getLogger("simulator")
WARMUP_GRACE_S = 0.5
"""Pause after the peers are up, for the agent to warm its setpoints route (see `services.zenoh_session.WARMUP`)."""


def wait_for_peers(session: ZenohSession, keys: Keys, settings: SimSettings, stop: threading.Event) -> None:
    deadline = time.monotonic() + settings.wait_for_peers_s
    for service in ("dso_feed", "cpo_agent"):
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
    with settings.open_session() as session:
        tally.dropped = session.dropped
        session.subscribe(keys.setpoints, max_bytes=payload_limit_bytes(source.feeder.n_buses, settings.chargers))
        session.declare(keys.clock, keys.fleet, keys.voltages)
        session.announce(keys.alive("simulator"))
        wait_for_peers(session, keys, settings, stop)
        epoch = uuid.uuid4().hex[:16]  # a new replay: receivers recognise the restart by it
        log.info("replay epoch %s", epoch)
        world = SiteDay(env, source.day(0), site=settings.site, first_step=0, epoch=epoch)
        session.warm(keys.clock, size=len(codec.encode(world.clock())))
        session.warm(keys.fleet, size=len(codec.encode(world.telemetry())))
        session.warm(keys.voltages, size=16 * source.feeder.n_buses + 256)
        stop.wait(WARMUP_GRACE_S)
        day = 0
        clock = StepClock(settings.step_seconds)
        while not stop.is_set() and (settings.days == 0 or day < settings.days):
            if day > 0:
                first_step = day * source.n_steps
                world = SiteDay(env, source.day(day), site=settings.site, first_step=first_step, epoch=epoch)
            log.info("day %d: %s, %d EV sessions", day, world.time, world.scenario.n_sessions)
            while not world.done and not stop.is_set():
                if not clock.wait_next(stop):
                    break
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
    if metrics is not None:
        metrics.shutdown()
    rejected, missed = dict(tally.rejections()), tally.missed_setpoints
    summary = {"days": days, "rejected": rejected, "missed_setpoints": missed, "steps": len(applied)}
    if settings.summary_dir is not None:
        settings.summary_dir.mkdir(parents=True, exist_ok=True)
        (settings.summary_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        np.save(settings.summary_dir / "power_kw.npy", np.array(applied).reshape(len(applied), settings.chargers))
        np.save(settings.summary_dir / "vm_pu.npy", np.array(vm_pu).reshape(len(vm_pu), source.feeder.n_buses))
    log.info("stopped after %d steps; %d without setpoints; rejected %s", len(applied), missed, rejected)
    return summary


def await_setpoints(
    session: ZenohSession, world: SiteDay, timeout_s: float, rejected: Counter[str], stop: threading.Event
) -> Setpoints | None:
    deadline = time.monotonic() + timeout_s
    while not stop.is_set():
        received = session.next(timeout_s=min(0.2, deadline - time.monotonic()))
        if received is not None:
            setpoints = world.check_setpoints(received.payload, rejected)
            if setpoints is not None:
                return setpoints
        if time.monotonic() >= deadline:
            return None
    return None


def main() -> None:
    """``python -m simulator.service``."""
    run_service(SimSettings, "simulator", run)
