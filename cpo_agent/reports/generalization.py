"""Generalisation to unseen load levels (the paper's Fig. 6): policies trained at load 1.0 evaluated at others.

    python -m cpo_agent.reports.generalization --policy pi_td3 --policy td3 --policy cafap --policy no_charging \
        --scenarios 20 --seed 2 --out docs/results/generalization

Writes one evaluation JSON per load multiplier (the shape of `cpo_agent.algorithms.evaluate --json`), then a markdown
table and ``generalization.png`` made from those JSON files alone (``--from-json`` redraws without evaluating).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import typer

from cpo_agent.algorithms.evaluation import evaluate_policy
from cpo_agent.algorithms.registry import load_policy
from simulator.physics import feeders, scenario
from simulator.physics.runtime import set_threads

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
MULTIPLIERS = (0.5, 0.75, 1.0, 1.1, 1.25)
PANELS = (
    ("total_reward", "total reward"),
    ("voltage_violation_steps", "steps with a violation"),
    ("user_satisfaction_pct", "user satisfaction [%]"),
    ("costs_eur", "profit [€]"),
)


def summarise(folder: Path) -> tuple[list[float], dict[str, dict[str, list[tuple[float, float]]]]]:
    """Mean and std of each policy's metrics per load multiplier from a study folder's JSON files."""
    files = sorted(folder.glob("load_*.json"), key=lambda p: float(p.stem.split("_")[1]))
    multipliers: list[float] = []
    table: dict[str, dict[str, list[tuple[float, float]]]] = {}
    for path in files:
        payload = json.loads(path.read_text())
        multipliers.append(float(payload["load_multiplier"]))
        for policy, block in payload["policies"].items():
            for key, _ in PANELS:
                values = np.array([row[key] for row in block["scenarios"]], dtype=float)
                table.setdefault(policy, {}).setdefault(key, []).append((values.mean(), values.std()))
    return multipliers, table


@app.command()
def main(
    out: Annotated[Path, typer.Option(help="folder for the JSON files, table and figure")],
    policy: Annotated[list[str] | None, typer.Option(help="policies to evaluate")] = None,
    feeder: Annotated[str, typer.Option(help="34bus, 123bus, simbench:<code> or pandapower:<path.json>")] = "34bus",
    chargers: Annotated[int | None, typer.Option(help="ports (default 150 on 34bus, 500 on 123bus)")] = None,
    scenarios: Annotated[int, typer.Option(help="scenarios per load level")] = 20,
    seed: Annotated[int, typer.Option(help="seed of the scenarios")] = 2,
    from_json: Annotated[bool, typer.Option(help="only redraw from the JSON files in --out")] = False,
) -> None:
    """Evaluate policies at several load multipliers and plot how they generalise."""
    set_threads(1)
    chargers = chargers or scenario.default_chargers(feeder)
    out.mkdir(parents=True, exist_ok=True)
    if not from_json:
        grid = feeders.load(feeder)
        agents = [load_policy(name, feeder=grid, n_chargers=chargers) for name in policy or ["cafap", "no_charging"]]
        for multiplier in MULTIPLIERS:
            evaluation_set = scenario.generate_many(
                grid, count=scenarios, seed=seed, n_chargers=chargers, load_multiplier=multiplier
            )
            results = {
                a.name: {"scenarios": evaluate_policy(a, grid, evaluation_set, show_progress=True).scenarios}
                for a in agents
            }
            payload = {
                "feeder": feeder,
                "seed": seed,
                "chargers": chargers,
                "load_multiplier": multiplier,
                "policies": results,
            }
            (out / f"load_{multiplier:g}.json").write_text(json.dumps(payload, indent=1) + "\n")
            print(f"load x{multiplier:g}: evaluated {len(agents)} policies on {scenarios} scenarios")
    multipliers, table = summarise(out)
    lines = [
        "| policy | load x | " + " | ".join(label for _, label in PANELS) + " |",
        "|---|---:|" + "---:|" * len(PANELS),
    ]
    for name, metrics in table.items():
        for k, multiplier in enumerate(multipliers):
            cells = [f"{metrics[key][k][0]:.4g} ± {metrics[key][k][1]:.3g}" for key, _ in PANELS]
            lines.append(f"| {name} | {multiplier:g} | " + " | ".join(cells) + " |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    figure, axes = plt.subplots(1, len(PANELS), figsize=(4 * len(PANELS), 3.6))
    for axis, (key, label) in zip(axes, PANELS, strict=True):
        for name, metrics in table.items():
            means = np.array([m for m, _ in metrics[key]])
            stds = np.array([s for _, s in metrics[key]])
            axis.errorbar(multipliers, means, yerr=stds, marker="o", capsize=3, label=name)
        axis.set_xlabel("load multiplier")
        axis.set_title(label)
        axis.grid(alpha=0.3)
    axes[0].legend()
    figure.tight_layout()
    figure.savefig(out / "generalization.png", dpi=110)
    print(f"wrote {out / 'table.md'} and {out / 'generalization.png'}")


if __name__ == "__main__":
    app()
