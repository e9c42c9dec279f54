"""How hard a load level stresses a feeder's voltages, and how much of it the EVs control: the scan that chose
the 123-bus default load multiplier.

    python -m cpo_agent.reports.stress --feeder 123bus --multiplier 2.5 --multiplier 2.75 --multiplier 3 \
        --scenarios 50 --seed 1 --json docs/results/stress_123bus.json

For each multiplier, No Charging, CAFAP and "all discharging" (`discharge_all`) run the same scenarios. A level
*stresses* the feeder when No Charging leaves the 0.95-1.05 band in at least ``--min-out-of-band`` of the
scenarios and CAFAP's mean violation [p.u.] is at least ``--min-cafap-worse`` worse than No Charging's: the grid
is already in trouble without EVs, and uncoordinated charging makes it measurably worse. The range the EVs
control is the gap between all-discharging and CAFAP (violation and lowest voltage per scenario).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.policies import heuristic
from simulator.physics import feeders, scenario
from simulator.physics.runtime import set_threads

__all__ = ["POLICIES", "stress_level"]

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)

POLICIES = ("no_charging", "cafap", "discharge_all")


def stress_level(
    feeder: feeders.Feeder,
    *,
    load_multiplier: float,
    scenarios: int,
    seed: int,
    n_chargers: int,
    min_out_of_band: float = 0.8,
    min_cafap_worse: float = 0.1,
) -> dict[str, Any]:
    """The three reference policies on ``scenarios`` scenarios of ``seed`` at one load level, summarised."""
    evaluation_set = scenario.generate_many(
        feeder, count=scenarios, seed=seed, n_chargers=n_chargers, load_multiplier=load_multiplier
    )
    level: dict[str, Any] = {"load_multiplier": load_multiplier, "policies": {}}
    for name in POLICIES:
        evaluation = evaluate_policy(
            heuristic(name, n_chargers), feeder, evaluation_set, batch_size=scenarios, record_voltages=True
        )
        assert evaluation.voltages is not None
        violation_pu = np.array([row["voltage_violation_pu"] for row in evaluation.scenarios])
        steps = np.array([row["voltage_violation_steps"] for row in evaluation.scenarios])
        lowest_pu = evaluation.voltages[:, :, 1:].min(axis=(0, 2))
        level["policies"][name] = {
            "out_of_band_share": float(np.mean(steps > 0)),
            "violation_pu_mean": float(violation_pu.mean()),
            "violation_pu_median": float(np.median(violation_pu)),
            "violation_steps_mean": float(steps.mean()),
            "lowest_voltage_pu_mean": float(lowest_pu.mean()),
            "per_scenario": {
                "voltage_violation_pu": violation_pu.tolist(),
                "voltage_violation_steps": steps.tolist(),
                "lowest_voltage_pu": lowest_pu.tolist(),
            },
        }
    base, cafap, discharge = (level["policies"][name] for name in POLICIES)
    worse = (cafap["violation_pu_mean"] - base["violation_pu_mean"]) / min(base["violation_pu_mean"], -1e-12)
    level["cafap_worse_than_no_charging"] = float(worse)
    level["ev_range"] = {
        "violation_pu_mean": discharge["violation_pu_mean"] - cafap["violation_pu_mean"],
        "lowest_voltage_pu_mean": discharge["lowest_voltage_pu_mean"] - cafap["lowest_voltage_pu_mean"],
    }
    level["stressed"] = bool(base["out_of_band_share"] >= min_out_of_band and worse >= min_cafap_worse)
    return level


@app.command()
def main(
    multiplier: Annotated[list[float], typer.Option(help="load multipliers to scan; repeat for several")],
    feeder: Annotated[str, typer.Option(help="34bus, 123bus, simbench:<code> or pandapower:<path.json>")] = "123bus",
    chargers: Annotated[int | None, typer.Option(help="ports (default 150 on 34bus, 500 on 123bus)")] = None,
    scenarios: Annotated[int, typer.Option(help="scenarios per level")] = 50,
    seed: Annotated[int, typer.Option(help="seed of the scenarios")] = 1,
    min_out_of_band: Annotated[float, typer.Option(help="share of scenarios No Charging must leave the band")] = 0.8,
    min_cafap_worse: Annotated[float, typer.Option(help="how much worse CAFAP's mean p.u. violation must be")] = 0.1,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the scan here")] = None,
) -> None:
    """Scan load multipliers: does No Charging leave the band, is CAFAP worse, how much do the EVs control."""
    set_threads(1)
    try:
        grid = feeders.load(feeder)
    except feeders.FeederError as exc:
        raise typer.BadParameter(str(exc), param_hint="--feeder") from exc
    if scenarios < 1:
        raise typer.BadParameter("must be >= 1", param_hint="--scenarios")
    n_chargers = chargers or scenario.default_chargers(feeder)
    levels = []
    print(
        f"{feeder}, {n_chargers} chargers, {scenarios} scenarios of seed {seed}; stressed = No Charging out of band"
        f" in >= {min_out_of_band:.0%} and CAFAP >= {min_cafap_worse:.0%} worse in p.u.\n"
    )
    print(
        "| load | No Charging out of band | No Charging V.V. [p.u.] | CAFAP V.V. [p.u.] | CAFAP worse |"
        " all discharging V.V. [p.u.] | EV range, lowest V [p.u.] | stressed |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for value in multiplier:
        level = stress_level(
            grid,
            load_multiplier=value,
            scenarios=scenarios,
            seed=seed,
            n_chargers=n_chargers,
            min_out_of_band=min_out_of_band,
            min_cafap_worse=min_cafap_worse,
        )
        levels.append(level)
        base, cafap, discharge = (level["policies"][name] for name in POLICIES)
        print(
            f"| {value:g} | {base['out_of_band_share']:.0%} | {base['violation_pu_mean']:.3f}"
            f" (median {base['violation_pu_median']:.3f}) | {cafap['violation_pu_mean']:.3f}"
            f" (median {cafap['violation_pu_median']:.3f}) | {level['cafap_worse_than_no_charging']:.0%}"
            f" | {discharge['violation_pu_mean']:.3f} | {level['ev_range']['lowest_voltage_pu_mean']:.4f}"
            f" | {'yes' if level['stressed'] else 'no'} |",
            flush=True,
        )
    stressed = [level["load_multiplier"] for level in levels if level["stressed"]]
    print(f"\nlowest stressed level scanned: x{min(stressed):g}" if stressed else "\nno scanned level is stressed")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "feeder": feeder,
            "chargers": n_chargers,
            "scenarios": scenarios,
            "seed": seed,
            "min_out_of_band": min_out_of_band,
            "min_cafap_worse": min_cafap_worse,
            "levels": levels,
        }
        json_path.write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {json_path}")


if __name__ == "__main__":
    app()
