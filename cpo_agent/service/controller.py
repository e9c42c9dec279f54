"""The agent's logic, free of zenoh and HTTP: check every message, assemble the state of eq. (14) from the
DSO feed and the fleet telemetry, run the policy, and keep what `/status` reports.

Fallback when the feed is late or missing (the step never waits longer than ``feed_timeout_s`` for it):
  - ``stale_feed``: the last feed is at most ``max_feed_age_steps`` old; the policy acts on it with the fleet's
    current state and time (loads and prices change slowly over an hour);
  - ``safe_fallback``: no usable feed; every EV charges at the flat rate that reaches its departure target
    exactly (no V2G), the least grid impact that still keeps every user's target.
  - ``grid_safe``: the DSO's topology changed at runtime (a switching operation), so the policy's feeder is not
    the grid any more; the safe fallback's flat charging until the topology is the policy's again or a policy
    for the new one is loaded (restart with it). `/status` says why (``topology_change``).
Each stream's steps are judged by `services.streams.StepWindow` (fleet telemetry on its own, feed and voltages
around the fleet's step), so a forged far-future or far-past step is rejected without moving anything.
Setpoints are always clipped to charger and battery limits by the same code as the environment.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from cpo_agent.algorithms.policies import Policy
from cpo_agent.algorithms.shield import ShieldStats, VoltageShield
from services import codec
from services.keys import Keys
from services.schemas import FeedStep, FleetTelemetry, Mode, Setpoints, Topology, Voltages
from services.streams import PAST_STEPS, StepWindow
from services.zenoh_session import Received
from simulator.physics.dynamics import ChargingPhysics, Exogenous, exogenous_values
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters, charger_buses

from .journal import Decided, Journal
from .models import AgentState

log = logging.getLogger("cpo_agent")
DECISION_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, float("inf"))
"""Upper bounds of the decision-latency histogram (`v2g_decision_seconds`) [s]."""
HISTORY_STEPS = 2 * 96
"""Steps of per-step history kept for the dashboard (two days of 15-minute steps)."""


@dataclass(frozen=True)
class Limits:
    feed_timeout_s: float
    max_feed_age_steps: int


class Controller:
    def __init__(
        self,
        *,
        keys: Keys,
        feeder: Feeder,
        n_chargers: int,
        policy: Policy,
        limits: Limits,
        fleet_key: str | None = None,
        journal: Journal | None = None,
        shield: bool = False,
    ) -> None:
        self.keys, self.feeder, self.n_chargers, self.policy, self.limits = keys, feeder, n_chargers, policy, limits
        self.fleet_key = fleet_key or keys.fleet
        """Where the fleet telemetry comes from: the simulator (zenoh path) or the CSMS gateway (OCPP path)."""
        self.charger_ids = np.arange(n_chargers)
        self.charger_bus = charger_buses(feeder, n_chargers)
        self._physics: dict[tuple[EVParameters, int], ChargingPhysics] = {}
        self.lock = threading.Lock()
        self.feeds: dict[tuple[str, int], FeedStep] = {}
        self.last_feed: FeedStep | None = None
        self.pending: FleetTelemetry | None = None
        self.pending_deadline = 0.0
        self.last_decided_step = -1
        # The fleet telemetry follows the simulated clock; the feed and the voltages are judged around it.
        self.fleet_window, self.feed_window, self.voltage_window = StepWindow(), StepWindow(), StepWindow()
        self.latest: Setpoints | None = None
        self.rejected: dict[str, Counter[str]] = {}
        self.transport_drops: dict[str, Counter[str]] = {}
        """Samples the zenoh session dropped per key (full inbox, oversize), merged into `status`."""
        self.modes: Counter[str] = Counter()
        self.decision_ms: deque[float] = deque(maxlen=1000)
        self.last_seen: dict[str, float] = {}
        self.violating_steps = 0
        self.violation_pu = 0.0
        self.voltage_steps = 0
        self.decision_counts = np.zeros(len(DECISION_BUCKETS_S), dtype=np.int64)
        """Decisions per latency bucket (not cumulative)."""
        self.decision_seconds_sum = 0.0
        self.energy_charged_kwh = 0.0
        self.energy_discharged_kwh = 0.0
        self.last_fleet: FleetTelemetry | None = None
        self.last_voltages: Voltages | None = None
        self.history: deque[dict[str, Any]] = deque(maxlen=HISTORY_STEPS)
        """Per decided step: step, time, mode, site charge and discharge [kW], and once measured the lowest and
        highest bus voltage [p.u.]."""
        self.topology_verified = False
        self.topology_change: str | None = None
        """Why the DSO's current topology is not the policy's (a switching operation), or None."""
        self.started = time.monotonic()
        self.charger_link: bool | None = None
        """Whether the service that reaches the chargers (CSMS or simulator) is alive (its liveliness token); None
        until the first look (at start it may not be up yet: that is no outage)."""
        self.charger_link_outages = 0
        self.journal = journal
        """Where decisions are recorded (None: records off)."""
        self.shield = shield
        """Project the policy's setpoints onto the voltage band (`cpo_agent.algorithms.shield`) whenever the grid data
        is in."""
        self.shield_stats = ShieldStats()
        self._shields: dict[int, VoltageShield] = {}
        self._predicted_vm_pu: np.ndarray | None = None
        """|V| the shield solved for the last setpoints (None: not shielded), handed to the journal."""
        self.policy_name = f"{policy.name}+shield" if shield else policy.name
        """What the setpoints and the records name the deciding policy."""
        self.unrecorded: list[Decided] = []
        """Decisions not handed to the journal yet (`record`, after the setpoints are published)."""
        self.resumed_from: dict[str, Any] | None = None
        """The last decision a previous run of the agent recorded (where this one picked up), or None."""

    # ---- inputs ----------------------------------------------------------------------------------------------
    def receive(self, received: Received) -> None:
        handlers = {
            self.keys.feed_step: self._on_feed,
            self.fleet_key: self._on_fleet,
            self.keys.voltages: self._on_voltages,
            self.keys.topology: self._on_topology,
        }
        handler = handlers.get(received.key)
        if handler is None:
            return
        with self.lock:
            try:
                handler(received)
            except codec.MessageError as exc:
                self._reject(received.key, exc.reason, str(exc))

    def _reject(self, key: str, reason: str, detail: str) -> None:
        self.rejected.setdefault(key, Counter())[reason] += 1
        log.warning("rejected message on %s: %s", key, detail)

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
        # A feed older than the window can never be accepted again, nor used: keep only the window's.
        for old in [key for key in self.feeds if key[0] != feed.epoch or key[1] < feed.step - PAST_STEPS]:
            del self.feeds[old]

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

    def _on_voltages(self, received: Received) -> None:
        voltages = codec.decode(received.payload, Voltages)
        reason = self.voltage_window.check(voltages.epoch, voltages.step, around=self.fleet_window)
        if reason is not None:
            raise codec.MessageError(reason, f"voltages of step {voltages.step} (fleet at {self.fleet_window.last})")
        self.voltage_steps += 1
        self.violation_pu += voltages.violation_pu
        self.violating_steps += voltages.violation_pu > 0
        self.last_voltages = voltages
        for record in reversed(self.history):
            if record["epoch"] == voltages.epoch and record["step"] == voltages.step:
                record["vm_min_pu"] = float(voltages.vm_pu.min())
                record["vm_max_pu"] = float(voltages.vm_pu.max())
                if self.journal is not None:
                    self.journal.measured(voltages)
                break
        self.last_seen["voltages"] = received.at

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

    def set_charger_link(self, alive: bool) -> None:
        """The liveliness of the charger link (`cpo_agent.service.main` polls it): logged when it changes."""
        with self.lock:
            if alive == self.charger_link:
                return
            first, self.charger_link = self.charger_link is None, alive
            if first:
                return
            self.charger_link_outages += not alive
        if alive:
            log.warning("the chargers are reachable again: normal decisions")
        else:
            log.warning("the chargers are unreachable (their service's liveliness token is gone): chargers_unreachable")

    def _unreachable_feed(self) -> FeedStep | None:
        """With the charger link down, the newest feed step not decided yet (the step to pace), else None."""
        if self.charger_link is not False or self.pending is not None or self.last_feed is None:
            return None
        last = self.last_feed
        latest = self.latest
        decided = latest is not None and (latest.epoch, latest.step) >= (last.epoch, last.step)
        return None if decided else last

    # ---- decisions -------------------------------------------------------------------------------------------
    def ready(self, now: float) -> bool:
        with self.lock:
            if self._unreachable_feed() is not None:
                return True
            return self.pending is not None and (
                (self.pending.epoch, self.pending.step) in self.feeds or now >= self.pending_deadline
            )

    def wait_s(self, now: float) -> float:
        with self.lock:
            return 0.2 if self.pending is None else max(0.0, min(0.2, self.pending_deadline - now))

    def decide_unreachable(self, feed: FeedStep) -> Setpoints:
        """A step while the chargers cannot be reached: 0 kW everywhere (nothing can be steered), published so
        that whatever waits for the step's decision (the simulator's pace) goes on; counted as its mode."""
        message = Setpoints(
            epoch=feed.epoch,
            step=feed.step,
            time=feed.time,
            site=self.keys.site,
            charger_ids=self.charger_ids.tolist(),
            power_kw=[0.0] * self.n_chargers,
            mode="chargers_unreachable",
            policy=self.policy_name,
            decision_ms=0.0,
            published_ns=time.time_ns(),
        )
        with self.lock:
            self.latest = message
            self.last_decided_step = feed.step
            self.modes["chargers_unreachable"] += 1
            # The clock moved on without fleet telemetry: the fleet's window follows, so the telemetry of the
            # step the link comes back at is accepted (else it would look like a jump and be refused for good).
            self.fleet_window.check(feed.epoch, feed.step)
            if self.journal is not None:
                self.unrecorded.append(Decided(message, None, feed))
        return message

    def decide(self) -> Setpoints:
        with self.lock:
            unreachable = self._unreachable_feed()
        if unreachable is not None:
            return self.decide_unreachable(unreachable)
        with self.lock:
            fleet = self.pending
            assert fleet is not None
            self.pending = None
            feed = self.feeds.get((fleet.epoch, fleet.step))
            mode: Mode = "normal"
            if feed is None:
                last = self.last_feed
                usable = (
                    last is not None
                    and last.epoch == fleet.epoch
                    and 0 <= fleet.step - last.step <= self.limits.max_feed_age_steps
                )
                feed, mode = (last, "stale_feed") if usable else (None, "safe_fallback")
            if self.topology_change is not None:
                feed, mode = None, "grid_safe"
        started = time.perf_counter()
        power = self.setpoints_kw(fleet, feed)
        elapsed_ms = (time.perf_counter() - started) * 1000
        message = Setpoints(
            epoch=fleet.epoch,
            step=fleet.step,
            time=fleet.time,
            site=self.keys.site,
            charger_ids=self.charger_ids.tolist(),
            power_kw=power.tolist(),
            mode=mode,
            policy=self.policy_name,
            decision_ms=elapsed_ms,
            published_ns=time.time_ns(),
        )
        dt_h = fleet.step_minutes / 60.0
        charge_kw, discharge_kw = float(power[power > 0].sum()), float(-power[power < 0].sum())
        with self.lock:
            self.latest = message
            self.last_decided_step = fleet.step
            self.modes[mode] += 1
            self.decision_ms.append(elapsed_ms)
            self.decision_counts[np.searchsorted(DECISION_BUCKETS_S, elapsed_ms / 1000.0)] += 1
            self.decision_seconds_sum += elapsed_ms / 1000.0
            # The simulator applies the setpoints as decided (the same clipping; online equals offline).
            self.energy_charged_kwh += charge_kw * dt_h
            self.energy_discharged_kwh += discharge_kw * dt_h
            self.history.append(
                {
                    "epoch": fleet.epoch,
                    "step": fleet.step,
                    "time": fleet.time.isoformat(),
                    "mode": mode,
                    "charge_kw": charge_kw,
                    "discharge_kw": discharge_kw,
                    "vm_min_pu": None,
                    "vm_max_pu": None,
                }
            )
            if self.journal is not None:
                self.unrecorded.append(Decided(message, fleet, feed, self._predicted_vm_pu))
        if mode in ("stale_feed", "safe_fallback"):
            log.warning("step %d: no feed data for this step, %s", fleet.step, mode)
        return message

    def record(self) -> None:
        """Hand the decisions made since the last call to the journal (after publishing: off the decision path)."""
        with self.lock:
            decided, self.unrecorded = self.unrecorded, []
        if self.journal is None:
            return
        for item in decided:
            if item.fleet is None or item.feed is None or item.predicted_vm_pu is not None:
                self.journal.record(item)  # no grid data to predict with, or solved already while deciding
                continue
            exo = exogenous(item.fleet, item.feed, self.feeder.n_buses)
            self.journal.record(item, physics=self.physics(item.fleet), exogenous=exo)

    def physics(self, fleet: FleetTelemetry) -> ChargingPhysics:
        ev = EVParameters(**{field.name: getattr(fleet, field.name) for field in fields(EVParameters)})
        key = (ev, fleet.step_minutes)
        if key not in self._physics:
            self._physics[key] = ChargingPhysics(self.feeder, self.charger_bus, ev=ev, step_minutes=fleet.step_minutes)
        return self._physics[key]

    def setpoints_kw(self, fleet: FleetTelemetry, feed: FeedStep | None) -> np.ndarray:
        """The step's setpoints [kW]; with the shield, its exact voltages of them are kept for the journal."""
        self._predicted_vm_pu = None
        physics = self.physics(fleet)
        energy = torch.as_tensor(fleet.energy_kwh, dtype=torch.float64)[None, :]
        exo = exogenous(fleet, feed, self.feeder.n_buses)
        if feed is None:
            ev = physics.ev
            steps = exo.steps_left.clamp(min=1.0)
            share = ev.desired_energy_kwh / ev.capacity_kwh
            desired = share * (exo.capacity_kwh if exo.capacity_kwh is not None else ev.capacity_kwh)
            flat = (desired - energy).clamp(min=0.0) / (ev.efficiency * physics.dt_h * steps)
            power, _ = physics.apply_setpoints(energy, flat, exo)
        else:
            action = self.policy.act(physics.observe(energy, exo))
            power, _ = physics.apply_action(energy, action.clamp(-1.0, 1.0), exo)
            if self.shield:
                shield = self._shields.get(id(physics))
                if shield is None:
                    shield = self._shields[id(physics)] = VoltageShield(physics, stats=self.shield_stats)
                power = shield.project(energy, power, exo)
                assert shield.last_vm_pu is not None
                self._predicted_vm_pu = shield.last_vm_pu[0]
        return power[0].numpy()

    # ---- reporting -------------------------------------------------------------------------------------------
    def status(self, now: float) -> AgentState:
        """The controller's state as `/status` serves it (the response model itself)."""
        with self.lock:
            rejected = {key: Counter(counts) for key, counts in self.rejected.items()}
            for key, counts in list(self.transport_drops.items()):
                rejected.setdefault(key, Counter()).update(counts)
            decisions = np.array(self.decision_ms) if self.decision_ms else np.zeros(1)
            return AgentState.model_validate(
                {
                    "step": self.last_decided_step,
                    "mode": "chargers_unreachable"
                    if self.charger_link is False
                    else (self.latest.mode if self.latest is not None else "waiting"),
                    "charger_link": self.charger_link is not False,
                    "charger_link_outages": self.charger_link_outages,
                    "decisions": dict(self.modes),
                    "latency_ms": {
                        "last_decision": float(decisions[-1]),
                        "p50_decision": float(np.percentile(decisions, 50)),
                        "p99_decision": float(np.percentile(decisions, 99)),
                        "mean_decision": float(decisions.mean()),
                    },
                    "violations": {
                        "steps_measured": self.voltage_steps,
                        "violating_steps": int(self.violating_steps),
                        "violation_pu": self.violation_pu,
                    },
                    "rejected": {key: dict(counts) for key, counts in rejected.items()},
                    "rejected_total": sum(sum(counts.values()) for counts in rejected.values()),
                    "input_age_s": {name: round(now - at, 3) for name, at in self.last_seen.items()},
                    "topology_verified": self.topology_verified,
                    "shield": {
                        "on": self.shield,
                        "activations": self.shield_stats.activations,
                        "removed_violation_pu": round(self.shield_stats.removed_violation_pu, 6),
                        "moved_kw": round(self.shield_stats.moved_kw, 3),
                    },
                    "topology_change": self.topology_change,
                    "uptime_s": round(now - self.started, 1),
                    "resumed_from": self.resumed_from,
                }
            )


def exogenous(fleet: FleetTelemetry, feed: FeedStep | None, n_buses: int) -> Exogenous:
    """The inputs of eq. (14) for a batch of one, by the environment's own definition
    (`simulator.physics.dynamics.exogenous_values`); without a feed, no load and no price."""
    zeros = np.zeros((1, n_buses))
    per_ev = {}
    if fleet.ev_capacity_kwh is not None:  # a mixed fleet: each EV's battery and limits, as the environment's
        assert fleet.ev_max_charge_kw is not None and fleet.ev_max_discharge_kw is not None
        per_ev = {"capacity_kwh": fleet.ev_capacity_kwh[None, :], "max_charge_kw": fleet.ev_max_charge_kw[None, :],
                  "max_discharge_kw": fleet.ev_max_discharge_kw[None, :]}  # fmt: skip
    values = exogenous_values(
        hours=np.array([fleet.time.hour + fleet.time.minute / 60.0]),
        price_charge_eur_mwh=np.array([feed.price_charge_eur_mwh if feed else 0.0]),
        price_discharge_eur_mwh=np.array([feed.price_discharge_eur_mwh if feed else 0.0]),
        net_load_kw=(feed.load_kw - feed.pv_kw)[None, :] if feed else zeros,
        load_kvar=feed.load_kvar[None, :] if feed else zeros,
        present=fleet.present[None, :],
        steps_left=fleet.steps_left[None, :],
        arriving=np.zeros((1, fleet.present.size)),
        arrival_energy=np.zeros((1, fleet.present.size)),
        **per_ev,
    )
    return Exogenous(**{name: torch.as_tensor(value, dtype=torch.float64) for name, value in values.items()})
