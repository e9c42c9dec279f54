"""The agent's logic, free of zenoh and HTTP, in three parts under one lock: the input gate
(`cpo_agent.service.gate`: every message checked, what passed kept), the decision (`cpo_agent.service.decision`:
which feed, which mode, which setpoints; functions of their inputs), and the statistics
(`cpo_agent.service.statistics`: what `/status`, `/metrics` and the dashboard report). The controller sequences
them: a step is decided once its fleet telemetry and feed are in (or the feed's wait is over), and its decisions
go to the journal after they are published.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import numpy as np
import torch

from cpo_agent.algorithms.policies import Policy, takes_forecasts
from cpo_agent.algorithms.shield import DEFAULT_LOOKAHEAD, ShieldStats, VoltageShield
from cpo_agent.algorithms.site_limit import cap_site_kw
from services.keys import Keys
from services.schemas import FeedStep, FleetTelemetry, Mode, Setpoints, Topology, Voltages
from services.zenoh_session import Received
from simulator.physics.dynamics import ChargingPhysics
from simulator.physics.feeders import Feeder

from .decision import Observed, PhysicsCache, act, choose_feed, exogenous, observe, power_kw
from .dso import DsoStanding
from .gate import InputGate, Limits
from .journal import Decided, Journal
from .models import AgentState
from .statistics import Statistics
from .ven import Ven

__all__ = ["Controller", "LastMeasured", "Limits", "Prepared"]

log = logging.getLogger("cpo_agent")
LIMITS_AHEAD = 96
"""Steps of the DSO's limits a planning policy is handed (a day; the MPC reads its window's)."""


@dataclass
class Prepared:
    """A step half decided (`Controller.prepare`): what the policy acts on, and what the setpoints need after."""

    fleet: FleetTelemetry
    feed: FeedStep | None
    mode: Mode
    physics: ChargingPhysics
    observed: Observed
    forecast_used: bool
    started: float
    """time.perf_counter() when the decision began (its decision_ms counts from here)."""


@dataclass(frozen=True)
class LastMeasured:
    """What the site last reported: its bus voltages after the last applied step and the EVs plugged in."""

    vm_min_pu: float | None
    vm_max_pu: float | None
    violation_pu: float | None
    """Voltage outside the band at that step, summed [p.u.] (None: nothing measured yet)."""
    evs_connected: int


@dataclass(frozen=True)
class LiveView:
    """The latest inputs and decision, read together under the controller's lock (what the live routes show)."""

    latest: Setpoints | None
    fleet: FleetTelemetry | None
    voltages: Voltages | None
    feed: FeedStep | None
    chargers_unreachable: bool
    history: list[dict[str, Any]]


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
        shield_lookahead: float = DEFAULT_LOOKAHEAD,
        ven: Ven | None = None,
        limits_only: bool = False,
        redecide_on_limit: bool = False,
        floor_margin_steps: float | None = None,
    ) -> None:
        self.keys, self.feeder, self.n_chargers, self.policy, self.limits = keys, feeder, n_chargers, policy, limits
        self.lock = threading.Lock()
        self.gate = InputGate(
            keys=keys,
            feeder=feeder,
            n_chargers=n_chargers,
            limits=limits,
            fleet_key=fleet_key or keys.fleet,
            wants_forecast=takes_forecasts(policy) and not limits_only,  # limits only: no DSO forecast comes
        )
        self.stats = Statistics()
        self.physics = PhysicsCache(feeder, self.gate.charger_bus)
        self.latest: Setpoints | None = None
        self.last_decided_step = -1
        self.started = time.monotonic()
        self.journal = journal
        """Where decisions are recorded (None: records off)."""
        self.shield = shield
        """Project the policy's setpoints onto the voltage band (`cpo_agent.algorithms.shield`) whenever the grid data
        is in."""
        self.shield_lookahead = shield_lookahead if self.gate.wants_forecast else 0.0  # no forecast: none to read
        self.shield_stats = ShieldStats()
        self._shields: dict[int, VoltageShield] = {}
        self.floor_margin_steps = floor_margin_steps if shield else None
        """The in-band departure floor's margin the shielded decisions are raised to (`decision.power_kw`), or None."""
        floored = "+floor" if self.floor_margin_steps is not None else ""
        self.policy_name = f"{policy.name}{floored}+shield" if shield else policy.name
        """What the setpoints and the records name the deciding policy (limits only: each EV flat to its target
        within the DSO's limit, ``limits_only`` as in the offline tables; never shielded: the shield needs the
        network)."""
        self.limits_only = limits_only and ven is not None
        """The DSO sends limits alone (no feed: every step ``dso_limits``); with a VEN but not limits only, the
        policy acts on the feed and the limit is kept by the shield's LP (or the cut, without the shield)."""
        if self.limits_only:
            self.policy_name = "limits_only"
        self.unrecorded: list[Decided] = []
        """Decisions not handed to the journal yet (`record`, after the setpoints are published)."""
        self.resumed_from: dict[str, Any] | None = None
        """The last decision a previous run of the agent recorded (where this one picked up), or None."""
        self.active = True
        """Whether this agent decides the site; False: a standby that takes the inputs in and decides nothing
        while another agent holds the site (`cpo_agent.service.main`)."""
        self.takeovers = 0
        self.decider_epoch = 0
        """The site's lease epoch this agent decides under (`cpo_agent.service.leadership`), stamped on every
        setpoints; 0: no lease (records off, liveliness tokens alone)."""
        self.step_downs = 0
        """Times this agent found its lease taken (it had been frozen or cut off) and stood by."""
        self.ven = ven
        """The CPO's VEN when the DSO speaks OpenADR 3 (limits only, no feed: every step ``dso_limits``); None:
        the DSO feed over zenoh."""
        self.dso = DsoStanding(n_chargers)
        self.redecide_on_limit = redecide_on_limit
        """Re-apply a changed DSO limit to the last decided step at once (OCPP: the chargers hold their profile
        until the next one, so a cut published mid-step reaches them within seconds, not at the next step)."""
        self._policy_kw: np.ndarray | None = None
        """The last decided step's setpoints before the DSO's limit."""
        self._ven_changes = -1

    # ---- inputs ----------------------------------------------------------------------------------------------
    def receive(self, received: Received) -> None:
        with self.lock:
            voltages = self.gate.receive(received)
            if voltages is not None and self.stats.measured(voltages) and self.journal is not None:
                self.journal.measured(voltages)
            if voltages is not None and voltages.import_kw is not None and self.ven is not None:
                under = self.dso.measured(voltages.epoch, voltages.step, voltages.import_kw)
                if under is not None:
                    self.ven.measured(self.keys.site, under.time, voltages.import_kw)
                    if self.journal is not None:
                        self.journal.dso_measured(self.keys.site, under)

    def verify_topology(self, topology: Topology) -> None:
        """At start: the DSO's topology must be the policy's feeder (`MessageError` ends the service)."""
        with self.lock:
            self.gate.verify_topology(topology)

    def set_charger_link(self, alive: bool) -> None:
        """The liveliness of the charger link (`cpo_agent.service.main` polls it): logged when it changes."""
        with self.lock:
            changed = self.gate.set_charger_link(alive)
        if not changed:
            return
        if alive:
            log.warning("the chargers are reachable again: normal decisions")
        else:
            log.warning("the chargers are unreachable (their service's liveliness token is gone): chargers_unreachable")

    def _unreachable_feed(self) -> FeedStep | None:
        latest = self.latest
        return self.gate.unreachable_feed((latest.epoch, latest.step) if latest is not None else None)

    # ---- decisions -------------------------------------------------------------------------------------------
    def ready(self, now: float) -> bool:
        with self.lock:
            if not self.active:  # a standby: the step's inputs were taken in (the windows follow), none decided
                if self.gate.pending is not None and self.gate.pending_ready(now):
                    self.gate.take_pending()
                return False
            return self._unreachable_feed() is not None or self.gate.pending_ready(now)

    def take_over(self, decider_epoch: int = 0) -> None:
        """Become the site's deciding agent (the one that held it is gone) under lease ``decider_epoch``."""
        with self.lock:
            self.active = True
            self.takeovers += 1
            self.decider_epoch = decider_epoch

    def step_down(self) -> None:
        """Stand by: another agent holds the site's lease now."""
        with self.lock:
            self.active = False
            self.step_downs += 1

    def idle(self) -> bool:
        """Nothing pending: no input can make this site ready but a new one."""
        with self.lock:
            return self.gate.pending is None and self._unreachable_feed() is None

    def wait_s(self, now: float) -> float:
        with self.lock:
            return self.gate.wait_s(now)

    def decide_unreachable(self, feed: FeedStep) -> Setpoints:
        """A step while the chargers cannot be reached: 0 kW everywhere (nothing can be steered), published so
        that whatever waits for the step's decision (the simulator's pace) goes on; counted as its mode."""
        message = Setpoints(
            epoch=feed.epoch, step=feed.step, time=feed.time, site=self.keys.site,
            charger_ids=self.gate.charger_ids.tolist(), power_kw=[0.0] * self.n_chargers, mode="chargers_unreachable",
            policy=self.policy_name, decision_ms=0.0, published_ns=time.time_ns(), decider=self.decider_epoch,
        )  # fmt: skip
        with self.lock:
            self.latest = message
            self.last_decided_step = feed.step
            self.stats.modes["chargers_unreachable"] += 1
            # The clock moved on without fleet telemetry: the fleet's window follows, so the telemetry of the
            # step the link comes back at is accepted (else it would look like a jump and be refused for good).
            self.gate.fleet_window.check(feed.epoch, feed.step)
            if self.journal is not None:
                self.unrecorded.append(Decided(message, None, feed))
        return message

    def decide(self) -> Setpoints:
        """Decide the pending step alone (`prepare`, the policy, `finish`); a fleet of sites batches instead
        (`cpo_agent.service.sites`)."""
        prepared = self.prepare()
        if isinstance(prepared, Setpoints):
            return prepared
        observed = prepared.observed
        action = act(self.policy, [observed])[0] if observed.observation is not None else None
        return self.finish(prepared, action)

    def prepare(self) -> Prepared | Setpoints:
        """The first half of deciding the pending step: its feed, mode and observation (the policy's action is
        the caller's, so that many sites share one forward pass); a step while the chargers are unreachable is
        decided at once (its setpoints returned)."""
        with self.lock:
            unreachable = self._unreachable_feed()
        if unreachable is not None:
            return self.decide_unreachable(unreachable)
        with self.lock:
            fleet, own_feed, forecast = self.gate.take_pending()
            feed, mode = (
                (None, "dso_limits")
                if self.limits_only
                else choose_feed(
                    fleet,
                    own_feed,
                    self.gate.last_feed,
                    max_feed_age_steps=self.limits.max_feed_age_steps,
                    topology_change=self.gate.topology_change,
                )
            )
        started = time.perf_counter()
        physics = self.physics.of(fleet)
        # This step's forecast with its own feed only, to a policy that waits for it (the shield reads the same).
        forecast = forecast if mode == "normal" and self.gate.wants_forecast else None
        observed = observe(fleet, feed, physics=physics, forecast=forecast, policy=self.policy)
        if self.ven is not None and hasattr(self.policy, "take_site_limits"):  # the limits ahead, for a planner
            step = timedelta(minutes=fleet.step_minutes)
            observed.site_limits = [self.ven.in_force(self.keys.site, fleet.time + k * step).limit
                                    for k in range(LIMITS_AHEAD)]  # fmt: skip
        return Prepared(fleet, feed, mode, physics, observed, forecast is not None, started)

    def finish(self, prepared: Prepared, action: torch.Tensor | None) -> Setpoints:
        """The second half: the setpoints of the policy's action (shielded), counted and queued for the journal."""
        fleet, feed, mode, physics = prepared.fleet, prepared.feed, prepared.mode, prepared.physics
        shield = self._shield_of(physics) if self.shield else None
        in_force = self.ven.in_force(self.keys.site, fleet.time) if self.ven is not None else None
        if in_force is not None and shield is not None and action is not None:
            # The DSO's limit inside the shield's LP (a row on the site's total): the band kept within the limit.
            policy_power, _ = power_kw(prepared.observed, action, physics=physics)
            power, predicted_vm_pu = power_kw(prepared.observed, action, physics=physics, shield=shield,
                                              site_limit=in_force.limit)  # fmt: skip
        else:
            power, predicted_vm_pu = power_kw(prepared.observed, action, physics=physics, shield=shield,
                                              floor_margin_steps=self.floor_margin_steps)  # fmt: skip
            policy_power = power
            if in_force is not None:  # the DSO's limit at the grid connection, on top of every per-charger limit
                power, predicted_vm_pu = cap_site_kw(power, in_force.limit), None
        elapsed_ms = (time.perf_counter() - prepared.started) * 1000
        message = Setpoints(
            epoch=fleet.epoch,
            step=fleet.step,
            time=fleet.time,
            site=self.keys.site,
            charger_ids=self.gate.charger_ids.tolist(),
            power_kw=power.tolist(),
            mode=mode,
            policy=self.policy_name,
            decision_ms=elapsed_ms,
            published_ns=time.time_ns(),
            decider=self.decider_epoch,
        )
        with self.lock:
            self.latest = message
            self.last_decided_step = fleet.step
            used = prepared.forecast_used if self.gate.wants_forecast and mode == "normal" else None
            self.stats.decided(message, step_minutes=fleet.step_minutes, forecast_used=used)
            under = None
            if in_force is not None:
                self._policy_kw = policy_power
                self._ven_changes = self.ven.changes if self.ven is not None else -1
                under = self.dso.decided(
                    fleet.epoch, fleet.step, fleet.time, in_force, policy_power, power,
                    published_ns=message.published_ns, step_hours=fleet.step_minutes / 60.0,
                )  # fmt: skip
            if self.journal is not None:
                self.unrecorded.append(Decided(message, fleet, feed, predicted_vm_pu, under))
        if mode in ("stale_feed", "safe_fallback"):
            log.warning("site %s, step %d: no feed data for this step, %s", self.keys.site, fleet.step, mode)
        return message

    def limit_changed(self) -> Setpoints | None:
        """The last decided step's setpoints again, cut to the DSO's limit now in force, when that limit is not the
        one they were cut to (a new event version, or safe mode entered or left); None otherwise."""
        ven = self.ven
        if ven is None or not self.redecide_on_limit or ven.changes == self._ven_changes:
            return None
        with self.lock:
            self._ven_changes = ven.changes
            latest, policy_kw = self.latest, self._policy_kw
            under = self.dso.steps[-1] if self.dso.steps else None
            if not self.active or latest is None or under is None or policy_kw is None:
                return None
            if (latest.epoch, latest.step) != (under.epoch, under.step):
                return None
        in_force = ven.in_force(self.keys.site, under.time)
        if in_force.limit == under.in_force.limit and in_force.source == under.in_force.source:
            return None
        power = cap_site_kw(policy_kw, in_force.limit)
        message = latest.model_copy(update={"power_kw": power.tolist(), "published_ns": time.time_ns()})
        with self.lock:
            self.latest = message
            again = self.dso.decided(
                under.epoch, under.step, under.time, in_force, policy_kw, power,
                published_ns=message.published_ns, step_hours=0.0,
            )  # fmt: skip
            if self.journal is not None:
                self.unrecorded.append(Decided(message, None, None, None, again, recut=True))
        log.info("site %s, step %d: the DSO's limit changed mid-step (%s %s kW); setpoints re-cut",
                 self.keys.site, under.step, in_force.source, in_force.limit.import_kw)  # fmt: skip
        return message

    def _shield_of(self, physics: ChargingPhysics) -> VoltageShield:
        key = id(physics)
        if key not in self._shields:
            self._shields[key] = VoltageShield(physics, lookahead=self.shield_lookahead, stats=self.shield_stats)
        return self._shields[key]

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
            self.journal.record(item, physics=self.physics.of(item.fleet), exogenous=exo)

    # ---- reporting -------------------------------------------------------------------------------------------
    def last_measured(self) -> LastMeasured:
        """The last measured voltages and fleet telemetry, as the fleet overview and the metrics show them."""
        with self.lock:
            voltages, fleet = self.gate.last_voltages, self.gate.last_fleet
        return LastMeasured(
            vm_min_pu=None if voltages is None else float(voltages.vm_pu.min()),
            vm_max_pu=None if voltages is None else float(voltages.vm_pu.max()),
            violation_pu=None if voltages is None else voltages.violation_pu,
            evs_connected=0 if fleet is None else int(fleet.present.sum()),
        )

    def live(self) -> LiveView:
        """The latest setpoints, fleet telemetry, voltages and feed, and the dashboard's history, at one moment."""
        with self.lock:
            gate = self.gate
            return LiveView(
                latest=self.latest, fleet=gate.last_fleet, voltages=gate.last_voltages, feed=gate.last_feed,
                chargers_unreachable=gate.charger_link is False, history=[dict(r) for r in self.stats.history],
            )  # fmt: skip

    def status(self, now: float) -> AgentState:
        """The controller's state as `/status` serves it (the response model itself)."""
        with self.lock:
            gate, stats = self.gate, self.stats
            rejected = gate.rejections()
            return AgentState.model_validate(
                {
                    "step": self.last_decided_step,
                    "mode": "chargers_unreachable"
                    if gate.charger_link is False
                    else (self.latest.mode if self.latest is not None else "waiting"),
                    "charger_link": gate.charger_link is not False,
                    "charger_link_outages": gate.charger_link_outages,
                    "decisions": dict(stats.modes),
                    "latency_ms": stats.latency_ms(),
                    "violations": {
                        "steps_measured": stats.voltage_steps,
                        "violating_steps": int(stats.violating_steps),
                        "violation_pu": stats.violation_pu,
                    },
                    "rejected": {key: dict(counts) for key, counts in rejected.items()},
                    "rejected_total": sum(sum(counts.values()) for counts in rejected.values()),
                    "input_age_s": {name: round(now - at, 3) for name, at in gate.last_seen.items()},
                    "topology_verified": gate.topology_verified,
                    "shield": {
                        "on": self.shield,
                        "lookahead": self.shield_lookahead,
                        "floor_margin_steps": self.floor_margin_steps,
                        "activations": self.shield_stats.activations,
                        "removed_violation_pu": round(self.shield_stats.removed_violation_pu, 6),
                        "moved_kw": round(self.shield_stats.moved_kw, 3),
                    },
                    "topology_change": gate.topology_change,
                    "forecast": {"used": stats.forecasts_used, "missing": stats.forecasts_missing}
                    if gate.wants_forecast
                    else None,
                    "uptime_s": round(now - self.started, 1),
                    "role": "active" if self.active else "standby",
                    "takeovers": self.takeovers,
                    "decider_epoch": self.decider_epoch,
                    "step_downs": self.step_downs,
                    "resumed_from": self.resumed_from,
                    "dso": None if self.ven is None else {**self.dso.summary(), "ven": self.ven.status()},
                }
            )
