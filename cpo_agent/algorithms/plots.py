"""Figures like the paper's Fig. 4 (voltage at a bus over a day) and Fig. 5 (per-bus voltage box plots)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from cpo_agent.algorithms.evaluation import Evaluation


def voltage_plots(evaluations: Sequence[Evaluation], directory: str | Path, *, feeder: str) -> list[Path]:
    """Write ``voltage_day.png`` and ``voltage_per_bus.png``; returns their paths."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    recorded = [e for e in evaluations if e.voltages is not None]
    if not recorded:
        return []
    first = recorded[0].voltages
    assert first is not None
    weakest_bus = int(np.argmin(first[:, 0, :].min(axis=0)))
    day = slice(0, min(96, first.shape[0]))

    figure, axis = plt.subplots(figsize=(8, 4))
    for evaluation in recorded:
        assert evaluation.voltages is not None
        axis.plot(np.arange(first.shape[0])[day] / 4, evaluation.voltages[day, 0, weakest_bus], label=evaluation.policy)
    axis.axhline(0.95, color="k", linestyle="--", linewidth=0.8)
    axis.axhline(1.05, color="k", linestyle="--", linewidth=0.8)
    axis.set_xlabel("hours from episode start")
    axis.set_ylabel(f"|V| at bus index {weakest_bus} [p.u.]")
    axis.set_title(f"{feeder}: voltage at the weakest bus, scenario 0, first day")
    axis.legend()
    figure.tight_layout()
    day_path = directory / "voltage_day.png"
    figure.savefig(day_path, dpi=120)
    plt.close(figure)

    n_buses = first.shape[2]
    figure, axis = plt.subplots(figsize=(max(8, n_buses * 0.35), 4.5))
    width = 0.8 / len(recorded)
    for k, evaluation in enumerate(recorded):
        assert evaluation.voltages is not None
        data = evaluation.voltages.reshape(-1, n_buses)
        positions = np.arange(n_buses) + (k - (len(recorded) - 1) / 2) * width
        parts = axis.boxplot(data, positions=positions, widths=width * 0.9, showfliers=False, patch_artist=True)
        color = f"C{k}"
        for box in parts["boxes"]:
            box.set_facecolor(color)
        axis.plot([], [], color=color, linewidth=6, label=evaluation.policy)
    axis.axhline(0.95, color="k", linestyle="--", linewidth=0.8)
    axis.set_xticks(np.arange(n_buses)[::2], [str(b) for b in np.arange(n_buses)[::2]])
    axis.set_xlabel("bus index")
    axis.set_ylabel("|V| [p.u.]")
    axis.set_title(f"{feeder}: per-bus voltage over all steps and scenarios")
    axis.legend()
    figure.tight_layout()
    box_path = directory / "voltage_per_bus.png"
    figure.savefig(box_path, dpi=120)
    plt.close(figure)
    return [day_path, box_path]
