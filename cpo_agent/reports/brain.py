r"""The brain against the planner: a trained policy's seeds against the forecast MPC and the oracle, the issue's
targets checked on the same scenarios.

    python -m cpo_agent.reports.brain --run runs/s9/eval_1.0.json --run runs/s10/eval_1.0.json ... \\
        --baselines docs/results/imitate/baselines_1.0.json --json docs/results/imitate/brain_1.0.json

Each ``--run`` is one training seed's evaluation JSON (``python -m cpo_agent.algorithms.evaluate --shield --json``)
holding the policy alone (``--policy``, default ``pi_td3``) and through the shield (``<policy>+shield``); the
``--baselines`` file has ``mpc_dso`` and ``oracle`` rows on the same scenarios (feeder, seed, count, load). Printed per
row (the policy alone and shielded): the mean total reward over seeds ± sd (ddof 1, over the seeds' means), the ratio
to the MPC's and the gap to the oracle's, the violation against the oracle's, satisfaction, the number of
scenario-days on which the shielded policy is below the policy alone (summed over seeds), the scenario-days on which
a row is at or above the MPC's day (paired, summed over seeds; the days differ far more than the policies), and
the mean voltage violation per bus and step in p.u. (the day's violation over its non-slack buses and steps: the
unit of NREL's safe-RL result on the IEEE 123-bus feeder, 0.0011 → 0.0002 p.u.).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from simulator.physics import feeders, scenario

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def _case(data: dict[str, Any]) -> tuple[Any, ...]:
    first = next(iter(data["policies"].values()))["scenarios"]
    return data["feeder"], data["seed"], data["chargers"], data["load_multiplier"], len(first)


def _column(data: dict[str, Any], policy: str, metric: str) -> np.ndarray:
    if policy not in data["policies"]:
        raise typer.BadParameter(f"no {policy!r} row (the file has {', '.join(data['policies'])})")
    return np.array([row[metric] for row in data["policies"][policy]["scenarios"]], dtype=float)


def per_bus_step_pu(data: dict[str, Any], policy: str) -> float:
    """Mean |violation| per non-slack bus and step [p.u.] over the scenarios (a day's violation / (buses × steps))."""
    grid = feeders.load(data["feeder"])
    steps = data.get("n_steps") or scenario.DEFAULT_STEPS  # the evaluation's episodes (it writes no count)
    return float(np.mean(np.abs(_column(data, policy, "voltage_violation_pu"))) / ((grid.n_buses - 1) * steps))


def summarise(runs: list[dict[str, Any]], baselines: dict[str, Any], policy: str) -> dict[str, Any]:
    """The rows and the baselines' numbers (module doc); every run and the baselines on the same scenarios."""
    cases = {_case(run) for run in runs} | {_case(baselines)}
    if len(cases) != 1:
        raise typer.BadParameter(f"the runs and the baselines were evaluated on different scenarios: {sorted(cases)}")
    mpc, oracle = (float(_column(baselines, name, "total_reward").mean()) for name in ("mpc_dso", "oracle"))
    oracle_violation = float(np.abs(_column(baselines, "oracle", "voltage_violation_pu")).mean())
    mpc_days = _column(baselines, "mpc_dso", "total_reward")
    rows = [_row(runs, name, mpc, oracle, oracle_violation, mpc_days) for name in (policy, f"{policy}+shield")]
    worse = [int((_column(run, f"{policy}+shield", "total_reward") < _column(run, policy, "total_reward")).sum())
             for run in runs]  # fmt: skip
    return {
        "case": dict(zip(("feeder", "seed", "chargers", "load_multiplier", "scenarios"), cases.pop(), strict=True)),
        "mpc_dso_reward": mpc,
        "oracle_reward": oracle,
        "oracle_violation_pu": oracle_violation,
        "mpc_dso_satisfaction_pct": float(_column(baselines, "mpc_dso", "user_satisfaction_pct").mean()),
        "oracle_per_bus_step_violation_pu": per_bus_step_pu(baselines, "oracle"),
        "mpc_dso_per_bus_step_violation_pu": per_bus_step_pu(baselines, "mpc_dso"),
        "shielded_below_alone_scenarios": sum(worse),
        "scenario_days": sum(len(_column(run, policy, "total_reward")) for run in runs),
        "rows": rows,
    }


def _sd(values: np.ndarray) -> float:
    """Over seeds (ddof 1); 0 for one seed."""
    return float(values.std(ddof=1)) if len(values) > 1 else 0.0


def _row(
    runs: list[dict[str, Any]], name: str, mpc: float, oracle: float, oracle_violation: float, mpc_days: np.ndarray
) -> dict[str, Any]:
    rewards = np.array([_column(run, name, "total_reward").mean() for run in runs])
    violations = np.array([np.abs(_column(run, name, "voltage_violation_pu")).mean() for run in runs])
    satisfaction = np.array([_column(run, name, "user_satisfaction_pct").mean() for run in runs])
    return {
        "policy": name,
        "seeds": len(runs),
        "reward_mean": float(rewards.mean()),
        "reward_sd": _sd(rewards),
        "per_seed_reward": rewards.tolist(),
        "reward_over_mpc": float(rewards.mean() / mpc),
        "gap_to_oracle_pct": float(100 * (oracle - rewards.mean()) / abs(oracle)),
        "violation_pu_mean": float(violations.mean()),
        "violation_over_oracle": float(violations.mean() / oracle_violation),
        "satisfaction_pct_mean": float(satisfaction.mean()),
        "satisfaction_pct_sd": _sd(satisfaction),
        "per_bus_step_violation_pu": float(np.mean([per_bus_step_pu(run, name) for run in runs])),
        "days_at_or_above_mpc": int(sum((_column(run, name, "total_reward") >= mpc_days).sum() for run in runs)),
    }


def markdown(summary: dict[str, Any]) -> str:
    """The rows as a table, then the baselines' line."""
    lines = ["| policy | seeds | total reward | ÷ MPC's | below the oracle | violation [p.u.] | × oracle's | "
             "satisfaction [%] | per bus-step [p.u.] | days ≥ MPC |", "|" + "---|" * 10]  # fmt: skip
    for r in summary["rows"]:
        cells = [r["policy"], str(r["seeds"]), f"{r['reward_mean']:.0f} ± {r['reward_sd']:.0f}",
                 f"{r['reward_over_mpc']:.2f}", f"{r['gap_to_oracle_pct']:.1f} %", f"{r['violation_pu_mean']:.3f}",
                 f"{r['violation_over_oracle']:.2f}",
                 f"{r['satisfaction_pct_mean']:.1f} ± {r['satisfaction_pct_sd']:.1f}",
                 f"{r['per_bus_step_violation_pu']:.2e}", str(r["days_at_or_above_mpc"])]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    s = summary
    lines.append(
        f"\nmpc_dso {s['mpc_dso_reward']:.0f} ({s['mpc_dso_satisfaction_pct']:.1f} %, "
        f"{s['mpc_dso_per_bus_step_violation_pu']:.2e} per bus-step), oracle {s['oracle_reward']:.0f} "
        f"({s['oracle_violation_pu']:.3f} p.u., {s['oracle_per_bus_step_violation_pu']:.2e} per bus-step); shielded "
        f"below alone on {s['shielded_below_alone_scenarios']} of {s['scenario_days']} scenario-days"
    )
    return "\n".join(lines)


@app.command()
def main(
    run: Annotated[list[Path], typer.Option(help="one training seed's evaluation JSON (alone and +shield rows)")],
    baselines: Annotated[Path, typer.Option(help="an evaluation JSON with mpc_dso and oracle rows, same scenarios")],
    policy: Annotated[str, typer.Option(help="the row name of the policy alone")] = "pi_td3",
    json_path: Annotated[Path | None, typer.Option("--json", help="write the summary here")] = None,
) -> None:
    """Print the brain's seeds against the forecast MPC and the oracle."""
    summary = summarise([_load(p) for p in run], _load(baselines), policy)
    summary["runs"] = [str(p) for p in run]
    summary["baselines"] = str(baselines)
    print(markdown(summary))
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(summary, indent=1) + "\n")


if __name__ == "__main__":
    app()
