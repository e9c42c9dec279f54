"""The agent's Prometheus metrics (`GET /metrics`), read from the controller at scrape time so that they always
agree with `/status`."""

from __future__ import annotations

import time
from collections.abc import Iterator

from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector

from .controller import Controller
from .statistics import DECISION_BUCKETS_S

MODES = ("normal", "stale_feed", "safe_fallback", "grid_safe")


class AgentCollector(Collector):
    """Every metric of the agent, from one consistent snapshot of the controller."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller

    def collect(self) -> Iterator[Metric]:
        c = self.controller
        status = c.status(time.monotonic())
        with c.lock:
            counts = c.stats.decision_counts.copy()
            seconds_sum = c.stats.decision_seconds_sum
            charged, discharged = c.stats.energy_charged_kwh, c.stats.energy_discharged_kwh
            voltages, fleet = c.gate.last_voltages, c.gate.last_fleet
        decisions = CounterMetricFamily("v2g_decisions", "Decisions taken per mode.", labels=["mode"])
        for mode in sorted(set(MODES) | set(status.decisions)):
            decisions.add_metric([mode], status.decisions.get(mode, 0))
        yield decisions
        cumulative = counts.cumsum()
        buckets = [
            (("+Inf" if le == float("inf") else repr(le)), int(n))
            for le, n in zip(DECISION_BUCKETS_S, cumulative, strict=True)
        ]
        yield HistogramMetricFamily(
            "v2g_decision_seconds", "Time the policy took to decide a step [s].", buckets=buckets, sum_value=seconds_sum
        )
        rejected = CounterMetricFamily(
            "v2g_rejected_messages", "Messages rejected per key expression and reason.", labels=["key", "reason"]
        )
        for key, reasons in sorted(status.rejected.items()):
            for reason, count in sorted(reasons.items()):
                rejected.add_metric([key, reason], count)
        yield rejected
        age = GaugeMetricFamily(
            "v2g_input_age_seconds", "Seconds since the newest message of each input.", labels=["input"]
        )
        for name, seconds in sorted(status.input_age_s.items()):
            age.add_metric([name], seconds)
        yield age
        if voltages is not None:
            yield GaugeMetricFamily(
                "v2g_bus_voltage_min_pu",
                "Lowest bus voltage of the last measured step [p.u.].",
                value=float(voltages.vm_pu.min()),
            )
            yield GaugeMetricFamily(
                "v2g_bus_voltage_max_pu",
                "Highest bus voltage of the last measured step [p.u.].",
                value=float(voltages.vm_pu.max()),
            )
        violations = status.violations
        yield CounterMetricFamily(
            "v2g_voltage_violation_pu",
            "Summed bus voltage outside 0.95-1.05 p.u. so far [p.u.].",
            value=violations.violation_pu,
        )
        yield CounterMetricFamily(
            "v2g_violating_steps",
            "Measured steps with any bus outside the band so far.",
            value=violations.violating_steps,
        )
        connected = 0 if fleet is None else int(fleet.present.sum())
        yield GaugeMetricFamily("v2g_evs_connected", "EVs connected at the last fleet telemetry.", value=connected)
        yield CounterMetricFamily(
            "v2g_energy_charged_kwh", "Energy of the charging setpoints so far [kWh].", value=charged
        )
        yield CounterMetricFamily(
            "v2g_energy_discharged_kwh", "Energy of the discharging (V2G) setpoints so far [kWh].", value=discharged
        )
        shield = self.controller.shield_stats
        yield CounterMetricFamily(
            "v2g_shield_activations",
            "Decisions whose setpoints the voltage shield changed.",
            value=shield.activations,
        )
        yield CounterMetricFamily(
            "v2g_shield_removed_violation_pu",
            "Predicted voltage violation the shield removed from the policy's setpoints, summed [p.u.].",
            value=shield.removed_violation_pu,
        )


def registry_for(controller: Controller) -> CollectorRegistry:
    """A registry holding only the agent's metrics (no process defaults, so tests see exactly these)."""
    registry = CollectorRegistry(auto_describe=True)
    registry.register(AgentCollector(controller))
    return registry
