"""What the agent counts about its decisions and the voltages measured after them: modes, decision latency,
energy of the setpoints, violation, and the per-step history the dashboard draws (not locked itself: the
controller holds its lock around every call)."""

from __future__ import annotations

from collections import Counter, deque
from typing import Any

import numpy as np

from services.schemas import Setpoints, Voltages

DECISION_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25, 0.5, 1.0, float("inf"))
"""Upper bounds of the decision-latency histogram (`v2g_decision_seconds`) [s]."""
HISTORY_STEPS = 2 * 96
"""Steps of per-step history kept for the dashboard (two days of 15-minute steps)."""


class Statistics:
    def __init__(self) -> None:
        self.modes: Counter[str] = Counter()
        self.decision_ms: deque[float] = deque(maxlen=1000)
        self.decision_counts = np.zeros(len(DECISION_BUCKETS_S), dtype=np.int64)
        """Decisions per latency bucket (not cumulative)."""
        self.decision_seconds_sum = 0.0
        self.energy_charged_kwh = 0.0
        self.energy_discharged_kwh = 0.0
        self.voltage_steps = 0
        self.violating_steps = 0
        self.violation_pu = 0.0
        self.forecasts_used = 0
        self.forecasts_missing = 0
        """Decisions on their own feed planned on the step's forecast, and those whose forecast did not come."""
        self.history: deque[dict[str, Any]] = deque(maxlen=HISTORY_STEPS)
        """Per decided step: step, time, mode, site charge and discharge [kW], and once measured the lowest and
        highest bus voltage [p.u.]."""

    def decided(self, message: Setpoints, *, step_minutes: float, forecast_used: bool | None = None) -> None:
        """Count a decision the policy (or a fallback) made from fleet telemetry; ``forecast_used``: whether a
        decision that should have planned on the DSO's forecast had it (None: none was due)."""
        if forecast_used is not None:
            self.forecasts_used += forecast_used
            self.forecasts_missing += not forecast_used
        power = np.asarray(message.power_kw, dtype=float)
        charge_kw, discharge_kw = float(power[power > 0].sum()), float(-power[power < 0].sum())
        self.modes[message.mode] += 1
        self.decision_ms.append(message.decision_ms)
        self.decision_counts[np.searchsorted(DECISION_BUCKETS_S, message.decision_ms / 1000.0)] += 1
        self.decision_seconds_sum += message.decision_ms / 1000.0
        # The simulator applies the setpoints as decided (the same clipping; online equals offline).
        dt_h = step_minutes / 60.0
        self.energy_charged_kwh += charge_kw * dt_h
        self.energy_discharged_kwh += discharge_kw * dt_h
        self.history.append(
            {
                "epoch": message.epoch,
                "step": message.step,
                "time": message.time.isoformat(),
                "mode": message.mode,
                "charge_kw": charge_kw,
                "discharge_kw": discharge_kw,
                "vm_min_pu": None,
                "vm_max_pu": None,
            }
        )

    def measured(self, voltages: Voltages) -> bool:
        """Count the voltages measured after a step; True when they belong to a decided step of the history."""
        self.voltage_steps += 1
        self.violation_pu += voltages.violation_pu
        self.violating_steps += voltages.violation_pu > 0
        for record in reversed(self.history):
            if record["epoch"] == voltages.epoch and record["step"] == voltages.step:
                record["vm_min_pu"] = float(voltages.vm_pu.min())
                record["vm_max_pu"] = float(voltages.vm_pu.max())
                return True
        return False

    def latency_ms(self) -> dict[str, float]:
        """The last, median, 99th-percentile and mean decision time of the last 1000 decisions [ms]."""
        decisions = np.array(self.decision_ms) if self.decision_ms else np.zeros(1)
        return {
            "last_decision": float(decisions[-1]),
            "p50_decision": float(np.percentile(decisions, 50)),
            "p99_decision": float(np.percentile(decisions, 99)),
            "mean_decision": float(decisions.mean()),
        }
