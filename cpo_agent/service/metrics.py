"""The agent's Prometheus metrics (`GET /metrics`), read from the controllers at scrape time so that they always
agree with `/status`; every per-site series carries the label ``site``."""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from .controller import Controller
from .gate import LAG_BUCKETS_S
from .models import AgentState
from .sites import SiteFleet
from .statistics import DECISION_BUCKETS_S

MODES = ("normal", "stale_feed", "safe_fallback", "grid_safe", "dso_limits")


@dataclass
class _Snapshot:
    site: str
    status: AgentState
    counts: list[int]
    seconds_sum: float
    charged_kwh: float
    discharged_kwh: float
    vm_min_pu: float | None
    vm_max_pu: float | None
    connected: int
    shield_activations: int
    shield_removed_pu: float
    dso: dict[str, Any] | None
    lag: dict[str, tuple[list[int], float]]
    """Per input (feed, forecast): its lag histogram's cumulative counts and sum [s]."""


def _snapshot(c: Controller) -> _Snapshot:
    status, measured = c.status(time.monotonic()), c.last_measured()
    with c.lock:
        return _Snapshot(
            site=c.keys.site,
            status=status,
            counts=[int(n) for n in c.stats.decision_counts.cumsum()],
            seconds_sum=c.stats.decision_seconds_sum,
            charged_kwh=c.stats.energy_charged_kwh,
            discharged_kwh=c.stats.energy_discharged_kwh,
            vm_min_pu=measured.vm_min_pu,
            vm_max_pu=measured.vm_max_pu,
            connected=measured.evs_connected,
            shield_activations=c.shield_stats.activations,
            shield_removed_pu=c.shield_stats.removed_violation_pu,
            dso=None if c.ven is None else c.dso.summary(),
            lag={name: ([int(n) for n in lag.counts.cumsum()], lag.seconds_sum) for name, lag in c.gate.lag.items()},
        )


class AgentCollector(Collector):
    """Every metric of the agent, from one consistent snapshot of each site's controller."""

    def __init__(self, fleet: SiteFleet) -> None:
        self.fleet = fleet

    def collect(self) -> Iterator[Metric]:
        sites = [_snapshot(c) for c in self.fleet.controllers.values()]
        decisions = CounterMetricFamily("v2g_decisions", "Decisions taken per mode.", labels=["site", "mode"])
        for s in sites:
            for mode in sorted(set(MODES) | set(s.status.decisions)):
                decisions.add_metric([s.site, mode], s.status.decisions.get(mode, 0))
        yield decisions
        histogram = HistogramMetricFamily(
            "v2g_decision_seconds", "Time the policy took to decide a step [s].", labels=["site"]
        )
        for s in sites:
            buckets = [
                (("+Inf" if le == float("inf") else repr(le)), n)
                for le, n in zip(DECISION_BUCKETS_S, s.counts, strict=True)
            ]
            histogram.add_metric([s.site], buckets, sum_value=s.seconds_sum)
        yield histogram
        yield _lag_histogram(sites)
        rejected = CounterMetricFamily(
            "v2g_rejected_messages",
            "Messages rejected per key expression and reason.",
            labels=["site", "key", "reason"],
        )
        age = GaugeMetricFamily(
            "v2g_input_age_seconds", "Seconds since the newest message of each input.", labels=["site", "input"]
        )
        for s in sites:
            for key, reasons in sorted(s.status.rejected.items()):
                for reason, count in sorted(reasons.items()):
                    rejected.add_metric([s.site, key, reason], count)
            for name, seconds in sorted(s.status.input_age_s.items()):
                age.add_metric([s.site, name], seconds)
        yield rejected
        yield age
        per_site: list[tuple[type[CounterMetricFamily] | type[GaugeMetricFamily], str, str, str]] = [
            (GaugeMetricFamily, "v2g_bus_voltage_min_pu", "Lowest bus voltage of the last measured step [p.u.].",
             "vm_min_pu"),
            (GaugeMetricFamily, "v2g_bus_voltage_max_pu", "Highest bus voltage of the last measured step [p.u.].",
             "vm_max_pu"),
            (CounterMetricFamily, "v2g_voltage_violation_pu",
             "Summed bus voltage outside 0.95-1.05 p.u. so far [p.u.].", "violation_pu"),
            (CounterMetricFamily, "v2g_violating_steps", "Measured steps with any bus outside the band so far.",
             "violating_steps"),
            (GaugeMetricFamily, "v2g_evs_connected", "EVs connected at the last fleet telemetry.", "connected"),
            (CounterMetricFamily, "v2g_energy_charged_kwh", "Energy of the charging setpoints so far [kWh].",
             "charged_kwh"),
            (CounterMetricFamily, "v2g_energy_discharged_kwh",
             "Energy of the discharging (V2G) setpoints so far [kWh].", "discharged_kwh"),
            (CounterMetricFamily, "v2g_shield_activations", "Decisions whose setpoints the voltage shield changed.",
             "shield_activations"),
            (CounterMetricFamily, "v2g_shield_removed_violation_pu",
             "Predicted voltage violation the shield removed from the policy's setpoints, summed [p.u.].",
             "shield_removed_pu"),
        ]  # fmt: skip
        for family, name, documentation, field in per_site:
            metric = family(name, documentation, labels=["site"])
            for s in sites:
                value = _value(s, field)
                if value is not None:  # no voltages measured yet: no series (as before the first step)
                    metric.add_metric([s.site], value)
            yield metric
        yield from _dso_metrics(sites)
        recovered = CounterMetricFamily(
            "v2g_decisions_recovered", "Decisions a gone decider published for the site but had not recorded, "
            "recorded by this agent from what it witnessed as the standby.", labels=["site"],
        )  # fmt: skip
        for witness in self.fleet.witnesses.values():
            recovered.add_metric([witness.controller.keys.site], witness.recovered)
        yield recovered
        spool_errors = CounterMetricFamily(
            "v2g_spool_errors", "Published steps the agent could not keep in its spool, and spool files it could not "
            "read back at start (cpo_agent.service.spool).", labels=["site"],
        )  # fmt: skip
        for site, spool in self.fleet.spools.items():
            spool_errors.add_metric([site], spool.errors)
        yield spool_errors


def _lag_histogram(sites: list[_Snapshot]) -> Metric:
    """How long after each step's fleet telemetry its feed (and forecast) came: a ``stale_feed`` step is a feed
    later than ``feed_timeout_s``, and this histogram tells an operator how near the others come to it."""
    lag = HistogramMetricFamily(
        "v2g_input_lag_seconds", "Time from a step's fleet telemetry to its DSO feed (or forecast) [s]; 0: it came "
        "first.", labels=["site", "input"],
    )  # fmt: skip
    for s in sites:
        for name, (counts, seconds_sum) in sorted(s.lag.items()):
            buckets = [
                (("+Inf" if le == float("inf") else repr(le)), n) for le, n in zip(LAG_BUCKETS_S, counts, strict=True)
            ]
            lag.add_metric([s.site, name], buckets, sum_value=seconds_sum)
    return lag


def _dso_metrics(sites: list[_Snapshot]) -> Iterator[Metric]:
    """The DSO's OpenADR 3 limits (only sites that get them have series)."""
    limit = GaugeMetricFamily("v2g_dso_limit_kw", "The DSO's capacity limit in force at the site's grid connection "
                              "[kW], by direction (import, export).", labels=["site", "direction"])  # fmt: skip
    exceeded = CounterMetricFamily("v2g_dso_limit_exceeded", "Decided steps whose measured import (or export) was "
                                   "above the DSO's limit beyond the profiles' rounding.", labels=["site"])  # fmt: skip
    capped = CounterMetricFamily("v2g_dso_capped_steps", "Steps whose setpoints the DSO's limit cut.", labels=["site"])
    safe = CounterMetricFamily("v2g_dso_safe_mode_steps", "Steps decided under the safe-mode limit (the VTN lost, "
                               "or no interval covered the step).", labels=["site"])  # fmt: skip
    for s in sites:
        if s.dso is None:
            continue
        for direction in ("import", "export"):
            if s.dso[f"{direction}_limit_kw"] is not None:
                limit.add_metric([s.site, direction], s.dso[f"{direction}_limit_kw"])
        exceeded.add_metric([s.site], s.dso["exceeded_steps"])
        capped.add_metric([s.site], s.dso["capped_steps"])
        safe.add_metric([s.site], s.dso["safe_mode_steps"])
    yield from (limit, exceeded, capped, safe)


def _value(s: _Snapshot, field: str) -> float | None:
    if field == "violation_pu":
        return s.status.violations.violation_pu
    if field == "violating_steps":
        return s.status.violations.violating_steps
    value: float | None = getattr(s, field)
    return value


def registry_for(fleet: SiteFleet | Controller) -> CollectorRegistry:
    """A registry holding only the agent's metrics (no process defaults, so tests see exactly these)."""
    registry = CollectorRegistry(auto_describe=True)
    registry.register(AgentCollector(fleet if isinstance(fleet, SiteFleet) else SiteFleet([fleet])))
    return registry
