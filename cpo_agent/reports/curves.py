"""Convergence curves from training runs' ``evaluations.csv`` (like the paper's Fig. 3).

    python -m cpo_agent.reports.curves --run pi_td3=runs/pi_td3-s0 --run td3=runs/td3-s0 \
        --out docs/figures/convergence.png

Several ``--run`` entries with the same label are averaged (mean over seeds, on the common evaluation points), with
a band of ± one sd over the seeds.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from pathlib import Path
from typing import Annotated

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import typer

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def read_run(folder: Path) -> dict[str, np.ndarray]:
    """A run folder's ``evaluations.csv``, or such a CSV file itself."""
    with (folder if folder.is_file() else folder / "evaluations.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    if not rows:
        raise typer.BadParameter(f"{folder} has no evaluations yet")
    return {key: np.array([float(r[key]) for r in rows]) for key in rows[0]}


@app.command()
def main(
    run: Annotated[list[str], typer.Option(help="LABEL=FOLDER or LABEL=CSV; repeat labels to average seeds")],
    out: Annotated[Path, typer.Option(help="PNG to write")],
    title: Annotated[str, typer.Option(help="figure title")] = "34-bus, 150 chargers: validation reward",
    until_minutes: Annotated[float | None, typer.Option(help="drop evaluations after this training time")] = None,
) -> None:
    """Draw validation curves from runs' evaluations.csv files."""
    groups: dict[str, list[dict[str, np.ndarray]]] = defaultdict(list)
    for entry in run:
        label, _, folder = entry.partition("=")
        if not folder:
            raise typer.BadParameter(f"expected LABEL=FOLDER, got {entry!r}", param_hint="--run")
        data = read_run(Path(folder))
        if until_minutes is not None:
            keep = data["wall_s"] <= until_minutes * 60
            data = {key: values[keep] for key, values in data.items()}
        groups[label].append(data)
    figure, (by_steps, by_time) = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for label, runs in groups.items():
        points = min(len(r["env_steps"]) for r in runs)
        rewards = np.array([r["mean_reward"][:points] for r in runs])
        reward = rewards.mean(axis=0)
        steps = runs[0]["env_steps"][:points]
        wall = np.mean([r["wall_s"][:points] for r in runs], axis=0) / 60
        suffix = f" ({len(runs)} seeds, ± sd)" if len(runs) > 1 else ""
        for axis, x in ((by_steps, steps), (by_time, wall)):
            (line,) = axis.plot(x, reward, marker=".", label=label + suffix)
            if len(runs) > 1:
                sd = rewards.std(axis=0, ddof=1)
                axis.fill_between(x, reward - sd, reward + sd, color=line.get_color(), alpha=0.2)
    by_steps.set_xlabel("environment steps (transitions)")
    by_time.set_xlabel("training wall-clock [min]")
    by_steps.set_ylabel("mean validation reward")
    for axis in (by_steps, by_time):
        axis.grid(alpha=0.3)
        axis.legend()
    figure.suptitle(title)
    figure.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(out, dpi=120)
    print(f"wrote {out}")


if __name__ == "__main__":
    app()
