"""The DSO feed: the feeder topology (published at start, answered by query), and for every step the simulated
clock announces, that step's bus loads, PV and prices from the replayed scenario."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter

import pandas as pd

from services import codec
from services.bus import Bus
from services.keys import Keys
from services.schemas import Clock, FeedStep, Topology
from services.world import ScenarioSource
from simulator.feeders import Feeder

from .config import FeedSettings

log = logging.getLogger("dso_feed")


def topology_message(feeder: Feeder) -> Topology:
    return Topology(
        feeder=feeder.name,
        n_buses=feeder.n_buses,
        s_base_kva=feeder.s_base_kva,
        v_base_kv=feeder.v_base_kv,
        line_from=feeder.line_from.tolist(),
        line_to=feeder.line_to.tolist(),
        r_ohm=feeder.r_ohm.tolist(),
        x_ohm=feeder.x_ohm.tolist(),
    )


def feed_message(source: ScenarioSource, step: int) -> FeedStep:
    day, t = source.locate(step)
    return FeedStep(
        step=step,
        time=pd.Timestamp(day.timestamps[t]).to_pydatetime(),
        feeder=day.feeder,
        price_charge_eur_mwh=float(day.price_charge_eur_mwh[t]),
        price_discharge_eur_mwh=float(day.price_discharge_eur_mwh[t]),
        load_kw=day.load_kw[t],
        load_kvar=day.load_kvar[t],
        pv_kw=day.pv_kw[t],
        published_ns=0,
    )


def run(settings: FeedSettings, stop: threading.Event) -> Counter[str]:
    """Serve until ``stop`` is set; returns the counts of rejected clock messages by reason."""
    source = ScenarioSource(settings)
    keys = Keys(settings.feeder, settings.site)
    rejected: Counter[str] = Counter()
    last_step = -1
    with Bus(settings.router) as bus:
        topology = codec.encode(topology_message(source.feeder))
        bus.serve(keys.topology, topology)
        bus.subscribe(keys.clock)
        bus.declare(keys.feed_step)
        bus.publish(keys.topology, topology)
        bus.announce(keys.alive("dso_feed"))
        step_size = len(codec.encode(feed_message(source, 0)))
        bus.warm_when_alive(keys.feed_step, token=keys.alive("cpo_agent"), size=step_size, stop=stop)
        log.info("serving %s (%d buses) to site %s", source.feeder.name, source.feeder.n_buses, settings.site)
        while not stop.is_set():
            received = bus.next(timeout_s=0.2)
            if received is None:
                continue
            try:
                clock = codec.decode(received.payload, Clock)
            except codec.MessageError as exc:
                rejected[exc.reason] += 1
                log.warning("rejected clock message on %s: %s", received.key, exc)
                continue
            if clock.step <= last_step and clock.step != 0:
                reason = "duplicate" if clock.step == last_step else "out_of_order"
                rejected[reason] += 1
                log.warning("rejected clock step %d after step %d (%s)", clock.step, last_step, reason)
                continue
            last_step = clock.step
            message = feed_message(source, clock.step).model_copy(update={"published_ns": time.time_ns()})
            bus.publish(keys.feed_step, codec.encode(message))
    log.info("stopped; rejected %s", dict(rejected) or "nothing")
    return rejected
