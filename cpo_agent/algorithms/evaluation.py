"""Run policies over scenarios and collect the metrics of Table II."""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from cpo_agent.algorithms.departure_floor import act_on
from cpo_agent.algorithms.lookahead import DEFAULT_LOOKAHEAD
from cpo_agent.algorithms.policies import ForecastPolicy, PlanningPolicy, Policy, is_planner
from cpo_agent.algorithms.progress import Progress
from cpo_agent.algorithms.shield import ShieldStats, VoltageShield
from simulator.physics.env import ChargingEnv
from simulator.physics.feeders import Feeder
from simulator.physics.forecast import dso_forecast
from simulator.physics.scenario import Scenario

METRICS: tuple[tuple[str, str, str], ...] = (
    ("costs_eur", "Costs [€]", "{:.0f}"),
    ("user_satisfaction_pct", "User satisfaction [%]", "{:.1f}"),
    ("voltage_violations_per_bus", "Total V.V. per bus [-]", "{:.1f}"),
    ("voltage_violation_steps", "Total V.V. per step [-]", "{:.1f}"),
    ("voltage_violation_pu", "Voltage violation [p.u.]", "{:.3f}"),
    ("energy_charged_mwh", "Tot. energy ch. [MWh]", "{:.2f}"),
    ("energy_discharged_mwh", "Tot. energy dis. [MWh]", "{:.2f}"),
    ("total_reward", "Total reward [-]", "{:.4g}"),
)
THERMAL_METRICS: tuple[tuple[str, str, str], ...] = (
    ("overloaded_branch_steps", "Overloaded branch-steps [-]", "{:.1f}"),
    ("worst_loading_pct", "Worst loading [%]", "{:.1f}"),
)
"""Columns a table adds on a grid with rated branches (an imported one; the paper's feeders have no ratings)."""


@dataclass
class Evaluation:
    """One policy's per-scenario Table II metrics (and voltages, when recorded)."""

    policy: str
    scenarios: list[dict[str, float]]
    voltages: np.ndarray | None
    """[T, n_scenarios, n_buses] when recorded."""
    shield: dict[str, float] | None = None
    """What the shield did (activations, scenario-steps, violation removed [p.u.], setpoints moved [kW])."""


def evaluate_policy(
    policy: Policy,
    feeder: Feeder,
    scenarios: Sequence[Scenario],
    *,
    batch_size: int = 50,
    record_voltages: bool = False,
    show_progress: bool = False,
    shield: bool = False,
    shield_lookahead: float = DEFAULT_LOOKAHEAD,
    shield_forecast: bool = False,
    shield_forecast_steps: int = 0,
) -> Evaluation:
    """One episode per scenario, ``batch_size`` scenarios stepped together; step_time_s is the policy's
    decision time per step and scenario (batched calls amortised over the batch), the shield's included.
    ``shield``: every step's setpoints through `cpo_agent.algorithms.shield.VoltageShield` (the row is named
    ``<policy>+shield``; a planner is never shielded), looking ahead with weight ``shield_lookahead`` on the
    forecast a `ForecastPolicy` is handed (``shield_forecast``: a forecast drawn for the shield of any other policy
    too, an experiment; ``shield_forecast_steps``: the shield handed that many steps of the forecast the policy reads
    its own steps of, an experiment: the agent hands both the policy's). ``show_progress`` counts scenario-steps."""
    if shield and is_planner(policy):
        raise ValueError(f"{policy.name} plans whole scenarios: the shield is for step-by-step policies")
    name = f"{policy.name}+shield" if shield else policy.name
    stats = ShieldStats()
    rows: list[dict[str, float]] = []
    voltages = []
    total = sum(s.n_steps for s in scenarios)
    bar = Progress(total, desc=f"evaluate {name}", unit="scenario-steps", enabled=show_progress)
    for start in range(0, len(scenarios), batch_size):
        chunk = list(scenarios[start : start + batch_size])
        env = ChargingEnv(feeder, n_chargers=chunk[0].n_chargers, record_voltages=record_voltages)
        observation = env.reset(chunk)
        decision_s, done = 0.0, False
        if isinstance(policy, PlanningPolicy):  # planners (the oracle) see the whole batch of scenarios up front
            started = time.perf_counter()
            policy.plan(chunk)
            decision_s += time.perf_counter() - started
        assert env.physics is not None
        guard = VoltageShield(env.physics, lookahead=shield_lookahead, stats=stats) if shield else None
        while not done:
            made = None
            if isinstance(policy, ForecastPolicy):  # the DSO's forecast of this step, drawn as the feed does
                h, error = policy.forecast_horizon, policy.forecast_error
                reach = max(h, shield_forecast_steps)
                made = [dso_forecast(s, env.t, horizon=reach, error=error, seed=start + k) for k, s in enumerate(chunk)]
                policy.take_forecasts([f.first(h) for f in made] if reach > h else made)
            elif guard is not None and shield_forecast:  # the shield alone reads it (the agent never does this)
                made = [dso_forecast(s, env.t, seed=start + k) for k, s in enumerate(chunk)]
            started = time.perf_counter()
            action = act_on(policy, observation, env.physics, env.energy, env.exo_now)
            if guard is not None:
                power, _ = env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)
                power = guard.project(env.energy, power, env.exo_now, forecasts=made)  # looks ahead on the same
            decision_s += time.perf_counter() - started
            result = env.step(action) if guard is None else env.step_setpoints(power)
            observation, done = result.observation, result.done
            bar.update(len(chunk))
        solve_times = getattr(policy, "solve_times_s", None)
        lp_rewards = getattr(policy, "lp_rewards", None)
        for k, row in enumerate(env.metrics.per_scenario()):
            row["step_time_s"] = decision_s / env.n_steps / len(chunk)
            if solve_times is not None:
                row["solve_time_s"] = float(solve_times[k])
            if lp_rewards is not None:
                row["lp_reward"] = float(lp_rewards[k])
            rows.append(row)
        if record_voltages:
            voltages.append(np.stack(env.voltage_history))
    bar.close()
    evaluation = Evaluation(name, rows, np.concatenate(voltages, axis=1) if voltages else None)
    if shield:
        evaluation.shield = {
            "activations": stats.activations,
            "steps": stats.steps,
            "removed_violation_pu": stats.removed_violation_pu,
            "moved_kw": stats.moved_kw,
        }
    return evaluation


def markdown_table(evaluations: Sequence[Evaluation]) -> str:
    """Mean ± std over scenarios per policy, in the layout of the paper's Table II (with `THERMAL_METRICS` where
    any branch was loaded, i.e. on a rated grid)."""
    rated = any(row.get("worst_loading_pct", 0.0) > 0 for e in evaluations for row in e.scenarios)
    metrics = METRICS + (THERMAL_METRICS if rated else ())
    header = ["Algorithm", *[label for _, label, _ in metrics], "Step time [s/step]"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for evaluation in evaluations:
        cells = [evaluation.policy]
        for key, _, fmt in metrics:
            values = np.array([row[key] for row in evaluation.scenarios], dtype=float)
            cells.append(f"{fmt.format(values.mean())} ± {fmt.format(values.std())}")
        step = np.mean([row["step_time_s"] for row in evaluation.scenarios])
        cells.append(f"{step:.2g}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
