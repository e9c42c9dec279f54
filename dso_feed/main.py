"""The DSO feed service loop: publish the feeder topology (and answer queries for it), then for every step the
simulated clock announces publish that step's bus loads, PV and prices from the replayed scenario."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry
from prometheus_client import Counter as Counter_

from services import codec
from services.keys import CONTROL_MESSAGE_BYTES, Keys
from services.lifecycle import run_service, serve_metrics
from services.schemas import Clock, FeedForecast
from services.streams import RESYNC_STEPS, StepWindow
from simulator.physics.scenario import profiles_note
from simulator.physics.scenario_source import ScenarioSource

from .config import FeedSettings
from .feed import feed_message, forecast_message, topology_message

log = logging.getLogger("dso_feed")


@dataclass
class Served:
    """One feeder instance the feed serves: its keys, its day and the window of its site's clock."""

    keys: Keys
    source: ScenarioSource
    window: StepWindow = field(default_factory=lambda: StepWindow(resync_after=RESYNC_STEPS))
    """The simulated clock may return steps ahead (a healed partition): it resyncs."""


def feed_registry() -> tuple[CollectorRegistry, Counter_, Counter_, Counter_]:
    """The feed's metrics: rejected clock messages per key and reason, feed steps and forecasts published."""
    registry = CollectorRegistry()
    rejected_total = Counter_(
        "v2g_rejected_messages", "Clock messages rejected per reason.", ["key", "reason"], registry=registry
    )
    published_total = Counter_("v2g_feed_steps", "Feed steps published.", registry=registry)
    forecasts_total = Counter_("v2g_feed_forecasts", "Rolling forecasts published.", registry=registry)
    return registry, rejected_total, published_total, forecasts_total


def run(settings: FeedSettings, stop: threading.Event) -> Counter[str]:
    """Serve until ``stop`` is set; returns the counts of rejected clock messages by reason."""
    served = [Served(site.keys, ScenarioSource(**settings.case_of(site))) for site in settings.feed_sites()]
    by_clock = {s.keys.clock: s for s in served}
    rejected: Counter[str] = Counter()
    registry, rejected_total, published_total, forecasts_total = feed_registry()
    horizon = settings.forecast_horizon_steps

    def forecast(source: ScenarioSource, step: int, epoch: str) -> FeedForecast:
        return forecast_message(
            source, step, epoch, horizon_steps=horizon, error=settings.forecast_error, seed=settings.forecast_seed
        )

    setting = "DSO_FEED_METRICS_PORT (launcher: --feed-metrics-port)"
    metrics = serve_metrics(registry, host=settings.metrics_host, port=settings.metrics_port, setting=setting)
    with settings.open_session() as session:
        for one in served:
            keys, source = one.keys, one.source
            topology = codec.encode(topology_message(source.feeder))
            session.serve(keys.topology, topology)
            session.subscribe(keys.clock, max_bytes=CONTROL_MESSAGE_BYTES)
            session.declare(keys.feed_step, *((keys.forecast,) if horizon else ()))
            session.publish(keys.topology, topology)
            session.announce(keys.alive("dso_feed"))
            step_size = len(codec.encode(feed_message(source, 0, "warm-up-epoch")))
            session.warm_when_alive(keys.feed_step, token=keys.alive("cpo_agent"), size=step_size, stop=stop)
            if horizon:
                size = len(codec.encode(forecast(source, 0, "warm-up-epoch")))
                session.warm_when_alive(keys.forecast, token=keys.alive("cpo_agent"), size=size, stop=stop)
            log.info("serving %s (%d buses) to site %s; %s", keys.feeder, source.feeder.n_buses, keys.site,
                     profiles_note(source.feeder_name, source.profiles))  # fmt: skip
        while not stop.is_set():
            received = session.next(timeout_s=0.2)
            one_of = by_clock.get(received.key) if received is not None else None
            if received is None or one_of is None:
                continue
            keys, source = one_of.keys, one_of.source
            try:
                clock = codec.decode(received.payload, Clock)
            except codec.MessageError as exc:
                rejected[exc.reason] += 1
                rejected_total.labels(keys.clock, exc.reason).inc()
                log.warning("rejected clock message on %s: %s", received.key, exc)
                continue
            reason = one_of.window.check(clock.epoch, clock.step)
            if reason is not None:
                rejected[reason] += 1
                rejected_total.labels(keys.clock, reason).inc()
                log.warning("rejected clock step %d (epoch %s): %s", clock.step, clock.epoch, reason)
                continue
            message = feed_message(source, clock.step, clock.epoch)
            message = message.model_copy(update={"published_ns": time.time_ns()})
            session.publish(keys.feed_step, codec.encode(message))
            published_total.inc()
            if horizon:  # after the step itself: a policy that does not read the forecast never waits for it
                ahead = forecast(source, clock.step, clock.epoch).model_copy(update={"published_ns": time.time_ns()})
                session.publish(keys.forecast, codec.encode(ahead))
                forecasts_total.inc()
        for one in served:
            rejected.update(session.dropped.get(one.keys.clock, Counter()))
    if metrics is not None:
        metrics.shutdown()
    log.info("stopped; rejected %s", dict(rejected) or "nothing")
    return rejected


def main() -> None:
    """``python -m dso_feed``."""
    run_service(FeedSettings, "dso_feed", run, command="python -m dso_feed")
