"""The simulator's Prometheus metrics: what the physical world measured (applied powers, voltages) and what
it rejected, read at scrape time from the running tally."""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from prometheus_client import CollectorRegistry
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from services.keys import Keys


@dataclass
class Tally:
    """Running totals of the replay, updated by the simulator loop."""

    keys: Keys
    rejected: Counter[str] = field(default_factory=Counter)
    dropped: dict[str, Counter[str]] = field(default_factory=dict)
    steps: int = 0
    missed_setpoints: int = 0
    vm_pu: np.ndarray | None = None
    violation_pu: float = 0.0
    violating_steps: int = 0
    charged_kwh: float = 0.0
    discharged_kwh: float = 0.0
    lock: threading.Lock = field(default_factory=threading.Lock)

    def rejections(self) -> Counter[str]:
        """Setpoints rejected by reason: those decoded and refused, and those the session dropped unread."""
        with self.lock:
            return Counter(self.rejected) + Counter(self.dropped.get(self.keys.setpoints, Counter()))

    def step(self, power_kw: np.ndarray, vm_pu: np.ndarray, violation_pu: float, *, dt_h: float) -> None:
        """Count one applied step."""
        with self.lock:
            self.steps += 1
            self.vm_pu = vm_pu
            self.violation_pu += violation_pu
            self.violating_steps += violation_pu > 0
            self.charged_kwh += float(power_kw[power_kw > 0].sum()) * dt_h
            self.discharged_kwh += float(-power_kw[power_kw < 0].sum()) * dt_h


class SimulatorCollector(Collector):
    def __init__(self, tally: Tally) -> None:
        self.tally = tally

    def collect(self) -> Iterator[Metric]:
        t = self.tally
        rejected = t.rejections()
        with t.lock:
            vm = t.vm_pu
            values = (t.steps, t.missed_setpoints, t.violation_pu, t.violating_steps, t.charged_kwh, t.discharged_kwh)
        steps, missed, violation, violating, charged, discharged = values
        family = CounterMetricFamily(
            "v2g_rejected_messages", "Setpoints rejected per reason.", labels=["key", "reason"]
        )
        for reason, count in sorted(rejected.items()):
            family.add_metric([t.keys.setpoints, reason], count)
        yield family
        yield CounterMetricFamily("v2g_steps", "Steps applied to the grid.", value=steps)
        yield CounterMetricFamily(
            "v2g_missed_setpoints", "Steps without valid setpoints (chargers idle).", value=missed
        )
        if vm is not None:
            yield GaugeMetricFamily(
                "v2g_bus_voltage_min_pu", "Lowest bus voltage of the last step [p.u.].", value=float(vm.min())
            )
            yield GaugeMetricFamily(
                "v2g_bus_voltage_max_pu", "Highest bus voltage of the last step [p.u.].", value=float(vm.max())
            )
        yield CounterMetricFamily(
            "v2g_voltage_violation_pu", "Summed voltage outside 0.95-1.05 p.u. [p.u.].", value=violation
        )
        yield CounterMetricFamily("v2g_violating_steps", "Steps with any bus outside the band.", value=violating)
        yield CounterMetricFamily("v2g_energy_charged_kwh", "Energy charged, as applied [kWh].", value=charged)
        yield CounterMetricFamily(
            "v2g_energy_discharged_kwh", "Energy discharged (V2G), as applied [kWh].", value=discharged
        )


def registry_for(tally: Tally) -> CollectorRegistry:
    """A registry holding only the simulator's metrics."""
    registry = CollectorRegistry(auto_describe=True)
    registry.register(SimulatorCollector(tally))
    return registry
