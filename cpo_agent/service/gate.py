"""The agent's input gate: every message is checked here and only what passes is kept (no policy, no counters
of decisions). Each stream's steps are judged by `services.streams.StepWindow` (fleet telemetry on its own,
feed and voltages around the fleet's step), so a forged far-future or far-past step is rejected without moving
anything; the DSO's topology is compared with the policy's feeder; the charger link's liveliness is tracked."""

from __future__ import annotations

import logging
from collections import Counter
from dataclasses import dataclass

import numpy as np

from services import codec
from services.keys import Keys
from services.schemas import FeedForecast, FeedStep, FleetTelemetry, Topology, Voltages
from services.streams import PAST_STEPS, RESYNC_STEPS, StepWindow
from services.zenoh_session import Received
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import charger_buses

log = logging.getLogger("cpo_agent")


LAG_BUCKETS_S = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, float("inf"))
"""Upper bounds of the input-lag histogram (`v2g_input_lag_seconds`) [s]."""


class Lag:
    """How long after a step's fleet telemetry one input of that step came (0: it was in first), as a histogram:
    a ``stale_feed`` step is a feed later than ``feed_timeout_s``, and this says by how much, and how often the
    inputs come near it. An input that comes after its step was decided is counted too (it is what was late)."""

    def __init__(self) -> None:
        self.counts = np.zeros(len(LAG_BUCKETS_S), dtype=np.int64)
        """Inputs per lag bucket (not cumulative)."""
        self.seconds_sum = 0.0
        self.max_s = 0.0

    def add(self, lag_s: float) -> None:
        lag_s = max(0.0, lag_s)
        self.counts[np.searchsorted(LAG_BUCKETS_S, lag_s)] += 1
        self.seconds_sum += lag_s
        self.max_s = max(self.max_s, lag_s)


@dataclass(frozen=True)
class Limits:
    feed_timeout_s: float
    """How long a step waits for its DSO feed data once the fleet telemetry is in."""
    max_feed_age_steps: int
    """Up to this many steps old, the last feed stands in for a missing one."""


class InputGate:
    """What the agent accepted from its four inputs (feed, fleet telemetry, voltages, topology); not locked
    itself (the controller holds its lock around every call)."""

    def __init__(
        self, *, keys: Keys, feeder: Feeder, n_chargers: int, limits: Limits, fleet_key: str, wants_forecast: bool
    ) -> None:
        self.keys, self.feeder, self.n_chargers, self.limits = keys, feeder, n_chargers, limits
        self.wants_forecast = wants_forecast
        """Whether the policy reads the DSO's forecast: then it is taken in, and a step waits for it too."""
        self.forecasts: dict[tuple[str, int], FeedForecast] = {}
        self.fleet_key = fleet_key
        """Where the fleet telemetry comes from: the simulator (zenoh path) or the CSMS gateway (OCPP path)."""
        self.charger_ids = np.arange(n_chargers)
        self.charger_bus = charger_buses(feeder, n_chargers)
        self.feeds: dict[tuple[str, int], FeedStep] = {}
        self.last_feed: FeedStep | None = None
        self.pending: FleetTelemetry | None = None
        """The fleet telemetry of the step to decide next (None: nothing to decide)."""
        self.pending_deadline = 0.0
        # The fleet telemetry follows the simulated clock; the feed and the voltages are judged around it.
        # The fleet telemetry is the simulated clock: after a partition it may come back steps ahead (resync).
        self.fleet_window = StepWindow(resync_after=RESYNC_STEPS)
        self.feed_window, self.voltage_window = StepWindow(), StepWindow()
        self.forecast_window = StepWindow()
        self.fleet_at: dict[tuple[str, int], float] = {}
        """When each recent step's fleet telemetry came (`received.at`), to measure its inputs' lag."""
        self.lag = {"feed": Lag(), "forecast": Lag()} if wants_forecast else {"feed": Lag()}
        self._lag_open: dict[str, set[tuple[str, int]]] = {name: set() for name in self.lag}
        """Per input, the recent steps whose fleet came before it (its lag is measured when it comes)."""
        self.rejected: dict[str, Counter[str]] = {}
        self.transport_drops: dict[str, Counter[str]] = {}
        """Samples the zenoh session dropped per key (full inbox, oversize), merged into the status."""
        self.last_seen: dict[str, float] = {}
        self.last_fleet: FleetTelemetry | None = None
        self.last_voltages: Voltages | None = None
        self.topology_verified = False
        self.topology_change: str | None = None
        """Why the DSO's current topology is not the policy's (a switching operation), or None."""
        self.charger_link: bool | None = None
        """Whether the service that reaches the chargers (CSMS or simulator) is alive (its liveliness token); None
        until the first look (at start it may not be up yet: that is no outage)."""
        self.charger_link_outages = 0

    def receive(self, received: Received) -> Voltages | None:
        """Check one sample and keep it if it passes (a rejection is counted and logged); the accepted voltages
        are returned for the statistics."""
        handlers = {
            self.keys.feed_step: self._on_feed,
            self.fleet_key: self._on_fleet,
            self.keys.voltages: self._on_voltages,
            self.keys.topology: self._on_topology,
            **({self.keys.forecast: self._on_forecast} if self.wants_forecast else {}),
        }
        handler = handlers.get(received.key)
        if handler is None:
            return None
        try:
            return handler(received)
        except codec.MessageError as exc:
            self.rejected.setdefault(received.key, Counter())[exc.reason] += 1
            log.warning("rejected message on %s: %s", received.key, exc)
            return None

    def rejections(self) -> dict[str, Counter[str]]:
        """Rejected messages per key and reason, the transport's drops included."""
        rejected = {key: Counter(counts) for key, counts in self.rejected.items()}
        for key, counts in list(self.transport_drops.items()):
            rejected.setdefault(key, Counter()).update(counts)
        return rejected

    def _on_feed(self, received: Received) -> None:
        feed = codec.decode(received.payload, FeedStep)
        if feed.feeder != self.feeder.name or feed.load_kw.size != self.feeder.n_buses:
            raise codec.MessageError("wrong_shape", f"feed for {feed.feeder} with {feed.load_kw.size} buses")
        # Judged around the fleet telemetry's clock; while the chargers are unreachable no fleet comes, so the
        # feed (the simulated clock's other voice) is judged on its own and paces the outage's decisions.
        reason = self.feed_window.check(
            feed.epoch, feed.step, around=self.fleet_window if self.charger_link is not False else None
        )
        if reason is not None:
            raise codec.MessageError(
                reason, f"feed step {feed.step} of {feed.epoch} (fleet at {self.fleet_window.last})"
            )
        self.feeds[(feed.epoch, feed.step)] = feed
        self.last_feed = feed
        self.last_seen["feed"] = received.at
        self._came("feed", (feed.epoch, feed.step), received.at)
        # A feed older than the window can never be accepted again, nor used: keep only the window's.
        for old in [key for key in self.feeds if key[0] != feed.epoch or key[1] < feed.step - PAST_STEPS]:
            del self.feeds[old]

    def _on_forecast(self, received: Received) -> None:
        forecast = codec.decode(received.payload, FeedForecast)
        if forecast.feeder != self.feeder.name or forecast.n_buses != self.feeder.n_buses:
            raise codec.MessageError("wrong_shape", f"forecast for {forecast.feeder} with {forecast.n_buses} buses")
        reason = self.forecast_window.check(forecast.epoch, forecast.step, around=self.fleet_window)
        if reason is not None:
            raise codec.MessageError(reason, f"forecast of step {forecast.step} (fleet at {self.fleet_window.last})")
        self.forecasts[(forecast.epoch, forecast.step)] = forecast
        self.last_seen["forecast"] = received.at
        self._came("forecast", (forecast.epoch, forecast.step), received.at)
        for old in [k for k in self.forecasts if k[0] != forecast.epoch or k[1] < forecast.step - PAST_STEPS]:
            del self.forecasts[old]

    def _on_fleet(self, received: Received) -> None:
        fleet = codec.decode(received.payload, FleetTelemetry)
        if fleet.charger_ids.size != self.n_chargers or not np.array_equal(fleet.charger_ids, self.charger_ids):
            unknown = sorted(set(fleet.charger_ids.tolist()) - set(self.charger_ids.tolist()))
            raise codec.MessageError("unknown_charger", f"charger ids {unknown[:5]} are not this site's")
        if not np.array_equal(fleet.charger_bus, self.charger_bus):
            raise codec.MessageError("wrong_shape", "chargers sit on other buses than the policy was trained for")
        reason = self.fleet_window.check(fleet.epoch, fleet.step)
        if reason is not None:
            raise codec.MessageError(reason, f"fleet step {fleet.step} of {fleet.epoch} after {self.fleet_window.last}")
        if self.pending is not None:
            log.warning(
                "fleet step %d arrived before step %d was decided; dropping the older", fleet.step, self.pending.step
            )
        self.pending = fleet
        self.last_fleet = fleet
        self.pending_deadline = received.at + self.limits.feed_timeout_s
        self.last_seen["fleet"] = received.at
        self._fleet_came((fleet.epoch, fleet.step), received.at)

    def _fleet_came(self, step: tuple[str, int], at: float) -> None:
        """The fleet of ``step`` is in: an input already in has lag 0, the others are measured when they come."""
        self.fleet_at[step] = at
        for old in [k for k in self.fleet_at if k[0] != step[0] or k[1] < step[1] - PAST_STEPS]:
            del self.fleet_at[old]
        arrived = {"feed": step in self.feeds, "forecast": step in self.forecasts}
        for name, open_steps in self._lag_open.items():
            open_steps.intersection_update(self.fleet_at)
            if arrived[name]:
                self.lag[name].add(0.0)
            else:
                open_steps.add(step)

    def _came(self, name: str, step: tuple[str, int], at: float) -> None:
        if step in self._lag_open[name]:
            self._lag_open[name].discard(step)
            self.lag[name].add(at - self.fleet_at[step])

    def _on_voltages(self, received: Received) -> Voltages:
        voltages = codec.decode(received.payload, Voltages)
        reason = self.voltage_window.check(voltages.epoch, voltages.step, around=self.fleet_window)
        if reason is not None:
            raise codec.MessageError(reason, f"voltages of step {voltages.step} (fleet at {self.fleet_window.last})")
        self.last_voltages = voltages
        self.last_seen["voltages"] = received.at
        return voltages

    def _on_topology(self, received: Received) -> None:
        topology = codec.decode(received.payload, Topology)
        if topology.feeder != self.feeder.name:
            raise codec.MessageError("wrong_feeder", f"topology of {topology.feeder} on {self.feeder.name}'s key")
        self.last_seen["topology"] = received.at
        change = self.topology_difference(topology)
        if change != self.topology_change:
            if change is None:
                log.warning("the DSO's topology is the policy's again: back to normal decisions")
            else:
                log.warning("the DSO's topology changed (%s): grid_safe decisions until a fitting policy", change)
        self.topology_change = change
        self.topology_verified = change is None

    def topology_difference(self, topology: Topology) -> str | None:
        """What differs between the DSO's topology and the policy's feeder, or None."""
        f = self.feeder
        if topology.n_buses != f.n_buses or len(topology.line_from) != f.n_lines:
            return (
                f"{topology.n_buses} buses and {len(topology.line_from)} lines, the policy's {f.name} has "
                f"{f.n_buses} and {f.n_lines}"
            )
        switched = np.flatnonzero(
            (np.asarray(topology.line_from) != f.line_from) | (np.asarray(topology.line_to) != f.line_to)
        )
        changed = np.flatnonzero(~np.isclose(topology.r_ohm, f.r_ohm) | ~np.isclose(topology.x_ohm, f.x_ohm))
        if switched.size or changed.size:
            return f"lines {sorted({*switched.tolist(), *changed.tolist()})[:5]} differ from the policy's {f.name}"
        return self._level_difference(topology)

    def _level_difference(self, topology: Topology) -> str | None:
        """A multi-level grid's ratios, bus voltages, slack voltage, ratings and shunts against the policy's feeder
        (a message without them says the paper's defaults: one level, t = 1, no shunts, no ratings)."""
        f = self.feeder
        for (what, said), (_, own) in zip(_levels(topology, f.n_buses, f.n_lines), _levels_of_feeder(f), strict=True):
            if said.shape != own.shape or not np.allclose(said, own, rtol=1e-9, atol=1e-12):  # inf == inf: unrated
                return f"{what} differ from the policy's {f.name}"
        return None

    def verify_topology(self, topology: Topology) -> None:
        """At start: the DSO's topology must be the policy's feeder (`MessageError` ends the service)."""
        f = self.feeder
        difference = "another feeder" if topology.feeder != f.name else self.topology_difference(topology)
        if difference is not None:
            raise codec.MessageError(
                "wrong_topology", f"the DSO's {topology.feeder} is not the policy's {f.name}: {difference}"
            )
        self.topology_verified = True

    def set_charger_link(self, alive: bool) -> bool:
        """Take the charger link's liveliness; True when it changed after the first look (worth a log line)."""
        if alive == self.charger_link:
            return False
        first, self.charger_link = self.charger_link is None, alive
        if first:
            return False
        self.charger_link_outages += not alive
        return True

    def unreachable_feed(self, decided: tuple[str, int] | None) -> FeedStep | None:
        """With the charger link down, the newest feed step not decided yet (the step to pace), else None;
        ``decided``: the (epoch, step) of the last decision."""
        if self.charger_link is not False or self.pending is not None or self.last_feed is None:
            return None
        last = self.last_feed
        done = decided is not None and decided >= (last.epoch, last.step)
        return None if done else last

    def pending_ready(self, now: float) -> bool:
        """Whether the pending step can be decided: its feed (and, for a forecast policy, its forecast) is in, or
        its wait for them is over."""
        if self.pending is None:
            return False
        step = (self.pending.epoch, self.pending.step)
        inputs = step in self.feeds and (not self.wants_forecast or step in self.forecasts)
        return inputs or now >= self.pending_deadline

    def wait_s(self, now: float) -> float:
        """How long the service may wait for the next sample before looking again."""
        return 0.2 if self.pending is None else max(0.0, min(0.2, self.pending_deadline - now))

    def take_pending(self) -> tuple[FleetTelemetry, FeedStep | None, FeedForecast | None]:
        """The fleet telemetry to decide, the feed and the forecast of its step (None: not in); the step is no
        longer pending."""
        fleet = self.pending
        assert fleet is not None, "take_pending() only when pending_ready()"
        self.pending = None
        step = (fleet.epoch, fleet.step)
        return fleet, self.feeds.get(step), self.forecasts.get(step)


def _levels(topology: Topology, n_buses: int, n_branches: int) -> list[tuple[str, np.ndarray]]:
    """What a topology message says of a grid's levels, ratios, shunts and ratings (its defaults where absent)."""

    def rated(values: list[float | None] | None) -> np.ndarray:
        return np.full(n_branches, np.inf) if values is None else np.array([np.inf if v is None else v for v in values])

    return [
        ("bus voltage levels", np.full(n_buses, topology.v_base_kv) if topology.bus_vn_kv is None
         else np.asarray(topology.bus_vn_kv)),
        ("transformer ratios", np.ones(n_branches) if topology.tap_ratio is None else np.asarray(topology.tap_ratio)),
        ("substation voltages", np.array([topology.slack_vm_pu])),
        ("ratings at the sending ends", rated(topology.rating_from_ka)),
        ("ratings at the receiving ends", rated(topology.rating_to_ka)),
        ("branch shunts", np.zeros((n_branches, 4)) if topology.branch_shunt_pu is None
         else np.asarray(topology.branch_shunt_pu)),
        ("bus shunts", np.zeros((n_buses, 2)) if topology.bus_shunt_pu is None else np.asarray(topology.bus_shunt_pu)),
    ]  # fmt: skip


def _levels_of_feeder(f: Feeder) -> list[tuple[str, np.ndarray]]:
    """The same of the policy's feeder, in `_levels`' order."""
    assert f.bus_vn_kv is not None and f.tap_ratio is not None and f.rating_from_ka is not None
    assert f.rating_to_ka is not None and f.shunt_from_pu is not None and f.shunt_to_pu is not None
    assert f.shunt_bus_pu is not None
    return [
        ("bus voltage levels", f.bus_vn_kv),
        ("transformer ratios", f.tap_ratio),
        ("substation voltages", np.array([f.slack_vm_pu])),
        ("ratings at the sending ends", f.rating_from_ka),
        ("ratings at the receiving ends", f.rating_to_ka),
        ("branch shunts", np.stack([f.shunt_from_pu.real, f.shunt_from_pu.imag, f.shunt_to_pu.real,
                                    f.shunt_to_pu.imag], axis=1)),
        ("bus shunts", np.stack([f.shunt_bus_pu.real, f.shunt_bus_pu.imag], axis=1)),
    ]  # fmt: skip
