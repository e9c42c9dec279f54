"""Per-scenario distributions of the Table II metrics (the paper's Fig. 7), drawn from an evaluation JSON alone.

    python -m cpo_agent.reports.scale_plots --json docs/results/table2_123bus.json --out docs/figures/123bus

Writes ``metrics_violin.png``: one panel per metric, one violin (with its box) per policy.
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

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
PANELS = (
    ("total_reward", "total reward"),
    ("user_satisfaction_pct", "user satisfaction [%]"),
    ("voltage_violation_pu", "voltage violation [p.u.]"),
    ("voltage_violation_steps", "steps with a violation"),
    ("costs_eur", "profit [€]"),
    ("energy_discharged_mwh", "energy discharged [MWh]"),
)


def violin_figure(payload: dict, path: Path) -> Path:
    """Violin and box plots of each Table II metric per policy, from an evaluation JSON."""
    policies = list(payload["policies"])
    figure, axes = plt.subplots(2, 3, figsize=(14, 7))
    for axis, (key, label) in zip(axes.flat, PANELS, strict=True):
        data = [np.array([row[key] for row in payload["policies"][p]["scenarios"]], dtype=float) for p in policies]
        spread = [d if np.ptp(d) > 0 else d + np.linspace(-1e-9, 1e-9, d.size) for d in data]  # violins need spread
        axis.violinplot(spread, showextrema=False)
        axis.boxplot(data, widths=0.15, showfliers=False)
        axis.set_xticks(range(1, len(policies) + 1), policies, rotation=30, ha="right")
        axis.set_title(label)
    n = len(next(iter(payload["policies"].values()))["scenarios"])
    figure.suptitle(f"{payload['feeder']}, {payload['chargers']} chargers: {n} scenarios (seed {payload['seed']})")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


@app.command()
def main(
    json_path: Annotated[Path, typer.Option("--json", help="an evaluation JSON of cpo_agent.algorithms.evaluate")],
    out: Annotated[Path, typer.Option(help="folder for metrics_violin.png")],
) -> None:
    """Draw the scale study's violin plots from an evaluation JSON."""
    print(violin_figure(json.loads(json_path.read_text()), out / "metrics_violin.png"))


if __name__ == "__main__":
    app()
