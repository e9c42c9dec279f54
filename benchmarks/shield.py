"""Decision time per step with and without the voltage shield, as the agent decides online (a batch of one, one
torch thread), over a replayed day per case: the shipped PI-TD3 on 34-bus/150 (the demo's day) and on 123-bus/500
(the feeder's stressed default).

    python -m benchmarks.shield --json docs/benchmarks/shield.json

The peer is the same policy's decision without the shield, in the same run; "with the shield" is the agent's second
half of a decision (`cpo_agent.service.decision.power_kw`: the in-band departure floor of the feeder's validated
margin, else the shield; ``shield_without_floor``: the shield alone on the same inputs at each step, timed in turn
before and after it, the same-run peer of the floor), whose cost is on the steps where a bus is predicted out of
the band (elsewhere it is one power flow), its look-ahead included where the policy reads the DSO's forecast
(`cpo_agent.algorithms.lookahead`: the shield prices on the forecast the policy was handed).
Bars (issue: the brain): p99 ≤ 5 ms at 150 chargers and ≤ 20 ms at 500 (``meets_bar``; 30 ms at 500 before
that issue). A second peer is the MPC on the DSO's
forecast (``--policy mpc --forecast dso``) over the same day, decided the same way (``mpc_dso``; the issue "a brain
that beats the planner" asks the shipped brain for at most a tenth of its decision time:
``mpc_p50_over_shielded_p50`` and ``mpc_p99_over_shielded_p99``). ``--no-mpc`` leaves it out. ``--repeats N``
times each case's day N times, the agent's and the MPC's in turn, and pools the steps (``per_repeat``: each day's
own p99 ratio), since one day's p99 at 96 steps is its second-slowest step.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import typer

from benchmarks.common import machine, write_json
from cpo_agent.algorithms.departure_floor import VALIDATED_MARGIN_STEPS
from cpo_agent.algorithms.mpc import ForecastMPCPolicy
from cpo_agent.algorithms.policies import ForecastPolicy
from cpo_agent.algorithms.registry import load_policy
from cpo_agent.algorithms.shield import VoltageShield
from cpo_agent.service.decision import Observed, power_kw
from simulator.physics.env import ChargingEnv
from simulator.physics.forecast import dso_forecast
from simulator.physics.runtime import set_threads
from simulator.physics.scenario_source import ScenarioSource

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
CASES = (("34bus", 150, 1), ("123bus", 500, 1))
"""(feeder, chargers, scenario index of seed 1)."""
BARS_P99_MS = {150: 5.0, 500: 20.0}
"""The decision-time bar per charger count [ms, p99 with the shield]."""


def stats(values: list[float]) -> dict[str, float | None]:
    """p50, p99 and the largest of the times [ms] (None when there are none)."""
    if not values:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None}
    return {
        "p50_ms": round(float(np.percentile(values, 50)), 3),
        "p99_ms": round(float(np.percentile(values, 99)), 3),
        "max_ms": round(float(np.max(values)), 3),
    }


def mpc_times_ms(feeder: str, chargers: int, index: int) -> list[float]:
    """The forecast MPC's decision time per step [ms] over the same day, the DSO's forecast handed over first (as
    the evaluation and the online agent do; drawing the forecast is not counted)."""
    source = ScenarioSource(feeder, chargers=chargers, seed=1, steps=96, scenario_index=index)
    policy = load_policy("mpc", feeder=source.feeder, n_chargers=chargers, forecast="dso")
    assert isinstance(policy, ForecastMPCPolicy)
    day = source.day(0)
    env = ChargingEnv(source.feeder, n_chargers=chargers)
    observation, done, times = env.reset([day]), False, []
    while not done:
        policy.take_forecasts([dso_forecast(day, env.t, horizon=policy.forecast_horizon, error=policy.forecast_error)])
        started = time.perf_counter()
        action = policy.act(observation)
        times.append((time.perf_counter() - started) * 1000)
        result = env.step(action)
        observation, done = result.observation, result.done
    return times


def measure(feeder: str, chargers: int, index: int) -> dict[str, Any]:
    source = ScenarioSource(feeder, chargers=chargers, seed=1, steps=96, scenario_index=index)
    policy = load_policy("pi_td3", feeder=source.feeder, n_chargers=chargers)
    env = ChargingEnv(source.feeder, n_chargers=chargers)
    day = source.day(0)
    observation, done = env.reset([day]), False
    assert env.physics is not None
    shield, peer = VoltageShield(env.physics), VoltageShield(env.physics)
    margin = VALIDATED_MARGIN_STEPS.get(feeder)  # the agent's default floor for the shipped file
    plain_ms: list[float] = []
    shielded_ms: list[float] = []
    active_ms: list[float] = []
    unfloored_ms: list[float] = []
    while not done:
        made = None
        if isinstance(policy, ForecastPolicy):  # an actor that reads the DSO's forecast: handed it as online
            made = [dso_forecast(day, env.t, horizon=policy.forecast_horizon, error=policy.forecast_error)]
            policy.take_forecasts(made)
        started = time.perf_counter()
        action = policy.act(observation)
        env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)  # the policy's setpoints alone
        plain = time.perf_counter() - started
        before = shield.stats.activations
        observed = Observed(env.energy, env.exo_now, observation, made[0] if made else None)
        times: dict[bool, float] = {}
        for floored in (True, False) if len(plain_ms) % 2 else (False, True):  # the peer in turn first and second
            started = time.perf_counter()  # the agent's second half: the in-band floor, else the shield (ahead)
            if floored:
                shielded, _ = power_kw(observed, action, physics=env.physics, shield=shield, floor_margin_steps=margin)
            else:
                power_kw(observed, action, physics=env.physics, shield=peer)  # the shield without the floor
            times[floored] = time.perf_counter() - started
        extra = times[True]
        unfloored_ms.append((plain + times[False]) * 1000)
        plain_ms.append(plain * 1000)
        shielded_ms.append((plain + extra) * 1000)
        if shield.stats.activations > before:
            active_ms.append((plain + extra) * 1000)
        result = env.step_setpoints(torch.as_tensor(shielded, dtype=torch.float64)[None, :])
        observation, done = result.observation, result.done
    return {
        "feeder": feeder,
        "chargers": chargers,
        "activations": shield.stats.activations,
        "lp_solves": shield.stats.lp_solves,
        "floor_margin_steps": margin,
        "times_ms": {"plain": plain_ms, "shielded": shielded_ms, "active": active_ms, "unfloored": unfloored_ms},
    }


def summary(days: list[dict[str, Any]], mpc_days: list[list[float]]) -> dict[str, Any]:
    """One case's times over its repeated days, pooled (each day's steps once per repeat), with the MPC's."""
    pooled = {k: [t for day in days for t in day["times_ms"][k]] for k in ("plain", "shielded", "active", "unfloored")}
    plain_ms, shielded_ms = pooled["plain"], pooled["shielded"]
    first = days[0]
    result: dict[str, Any] = {
        "feeder": first["feeder"],
        "chargers": first["chargers"],
        "steps": len(plain_ms),
        "repeats": len(days),
        "activations": sum(day["activations"] for day in days),
        "lp_solves": sum(day["lp_solves"] for day in days),
        "without_shield": stats(plain_ms),
        "with_shield": stats(shielded_ms),
        "activated_steps": stats(pooled["active"]),
        "shield_without_floor": stats(pooled["unfloored"]),
        "floor_margin_steps": first["floor_margin_steps"],
        "p99_with_over_without": round(float(np.percentile(shielded_ms, 99) / np.percentile(plain_ms, 99)), 2),
        "meets_bar": bool(np.percentile(shielded_ms, 99) <= BARS_P99_MS[first["chargers"]]),
    }
    if mpc_days:
        result["mpc_dso"] = stats([t for day in mpc_days for t in day])
        for q in ("p50", "p99"):
            result[f"mpc_{q}_over_shielded_{q}"] = round(
                result["mpc_dso"][f"{q}_ms"] / result["with_shield"][f"{q}_ms"], 1
            )
        result["per_repeat"] = [  # the same ratio per day: how much one day's p99 says
            {
                "with_shield_p99_ms": stats(day["times_ms"]["shielded"])["p99_ms"],
                "mpc_p99_ms": stats(mpc)["p99_ms"],
                "mpc_p99_over_shielded_p99": round(
                    float(np.percentile(mpc, 99) / np.percentile(day["times_ms"]["shielded"], 99)), 1
                ),
            }
            for day, mpc in zip(days, mpc_days, strict=True)
        ]
    return result


@app.command()
def main(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    mpc: Annotated[bool, typer.Option(help="also time the forecast MPC over the same day (the peer)")] = True,
    repeats: Annotated[int, typer.Option(min=1, help="days per case, the agent's and the MPC's in turn, pooled")] = 1,
) -> None:
    """Time each step's decision with and without the shield (and the forecast MPC's)."""
    set_threads(1)
    results = []
    for feeder, chargers, index in CASES:
        days, mpc_days = [], []
        for _ in range(repeats):  # in turn, so that a drifting machine slows both alike
            days.append(measure(feeder, chargers, index))
            if mpc:
                mpc_days.append(mpc_times_ms(feeder, chargers, index))
        r = summary(days, mpc_days)
        if mpc:
            peer = r["mpc_dso"]
            print(f"{feeder}/{chargers}: mpc --forecast dso p50/p99 {peer['p50_ms']}/{peer['p99_ms']} ms")
        results.append(r)
        w, wo, act = r["with_shield"], r["without_shield"], r["activated_steps"]
        print(
            f"{feeder}/{chargers}: decision p50/p99 {wo['p50_ms']}/{wo['p99_ms']} ms alone, {w['p50_ms']}/{w['p99_ms']}"
            f" ms with the shield ({r['activations']} of {r['steps']} steps changed; those p99 {act['p99_ms']} ms; bar"
            f" {BARS_P99_MS[chargers]:g} ms {'met' if r['meets_bar'] else 'missed'})"
        )
    write_json(
        str(json_path) if json_path else None,
        {"machine": machine(), "bars_p99_ms": {str(k): v for k, v in BARS_P99_MS.items()}, "results": results},
    )


if __name__ == "__main__":
    app()
