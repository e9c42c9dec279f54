r"""Table II over training seeds: mean ± sd across seeds of each seed's mean over the evaluation scenarios.

    python -m cpo_agent.reports.seeds --run "PI-TD3=runs/s3/eval_1.0.json" --run "PI-TD3=runs/s4/eval_1.0.json" \\
        --run "TD3=runs/t3/eval_1.0.json" ... --json docs/results/seeds_34bus.json

Each ``--run`` is LABEL=FILE, FILE an evaluation JSON (``python -m cpo_agent.algorithms.evaluate --json``) of one
trained policy, or FILE#POLICY for that policy's row of a file of several (``eval.json#pi_td3+shield``); repeat a
label once per seed. Files of several load multipliers give one row per label and load. Every
seed of a row must have been evaluated on the same scenarios (feeder, seed, count, load): the scores are the
paper's reward whatever the training reward was. The sd is over seeds (ddof 1), so it says how much the result
depends on the training seed, not how the scenarios vary.
"""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from cpo_agent.algorithms.evaluation import METRICS, THERMAL_METRICS

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def read(path: Path) -> tuple[tuple[Any, ...], dict[str, np.ndarray]]:
    """(the evaluated case, per-scenario arrays of each metric) of an evaluation JSON of one policy, or of the
    policy named after a ``#`` (``eval.json#pi_td3+shield``)."""
    file, _, policy = str(path).partition("#")
    data = json.loads(Path(file).read_text())
    policies = data["policies"]
    if policy:
        if policy not in policies:
            raise typer.BadParameter(f"{file} has no policy {policy!r} (it has {', '.join(policies)})")
        policies = {policy: policies[policy]}
    if len(policies) != 1:
        raise typer.BadParameter(f"{path} holds {len(policies)} policies; one per file, or name one: FILE#POLICY")
    scenarios = next(iter(policies.values()))["scenarios"]
    case = (data["feeder"], data["seed"], data["chargers"], data["load_multiplier"], len(scenarios))
    names = [name for name, _, _ in METRICS + THERMAL_METRICS if name in scenarios[0]]
    return case, {name: np.array([s[name] for s in scenarios], dtype=float) for name in names}


def aggregate(runs: list[tuple[str, Path]]) -> list[dict[str, Any]]:
    """One row per (label, load): per-seed means and their mean and sd."""
    groups: dict[tuple[str, float], list[tuple[Path, tuple[Any, ...], dict[str, np.ndarray]]]] = defaultdict(list)
    for label, path in runs:
        case, metrics = read(path)
        groups[(label, case[3])].append((path, case, metrics))
    rows = []
    for (label, load), members in groups.items():
        cases = {case for _, case, _ in members}
        if len(cases) != 1:
            raise typer.BadParameter(f"{label} at load {load}: seeds evaluated on different scenarios {cases}")
        (feeder, seed, chargers, _, count) = cases.pop()
        names = set.intersection(*(set(m) for _, _, m in members))
        per_seed = {
            name: [float(m[name].mean()) for _, _, m in members]
            for name, _, _ in METRICS + THERMAL_METRICS
            if name in names
        }
        rewards = np.array([m["total_reward"] for _, _, m in members])  # [seeds, scenarios]
        rows.append(
            {
                "label": label,
                "load_multiplier": load,
                "feeder": feeder,
                "chargers": chargers,
                "evaluation_seed": seed,
                "scenarios": count,
                "seeds": len(members),
                "files": [str(path) for path, _, _ in members],
                "per_seed": per_seed,
                "mean": {name: float(np.mean(v)) for name, v in per_seed.items()},
                "sd": {name: float(np.std(v, ddof=1)) if len(v) > 1 else 0.0 for name, v in per_seed.items()},
                "per_scenario_reward_mean_over_seeds": rewards.mean(axis=0).tolist(),
            }
        )
    return rows


def check_bound(rows: list[dict[str, Any]], path: Path, policy: str = "oracle") -> None:
    """Add to each row scored on the same scenarios as ``policy`` in ``path`` (a multi-policy evaluation JSON) on
    how many scenarios any of its seeds beats that policy (for the oracle: must be 0)."""
    data = json.loads(path.read_text())
    scenarios = data["policies"][policy]["scenarios"]
    case = (data["feeder"], data["seed"], data["chargers"], data["load_multiplier"], len(scenarios))
    bound = np.array([s["total_reward"] for s in scenarios])
    for row in rows:
        if (row["feeder"], row["evaluation_seed"], row["chargers"], row["load_multiplier"], row["scenarios"]) != case:
            continue
        above = np.zeros(bound.size, dtype=bool)
        for file in row["files"]:
            _, metrics = read(Path(file))
            above |= metrics["total_reward"] > bound + 1e-6
        row[f"{policy}_beaten_on_scenarios"] = int(above.sum())


def markdown(rows: list[dict[str, Any]]) -> str:
    """The rows as a Table-II-style Markdown table, mean ± sd over seeds (with the thermal columns when every row
    has them and some branch was loaded: an imported grid)."""
    thermal = all("worst_loading_pct" in row["mean"] for row in rows) and any(
        row["mean"]["worst_loading_pct"] > 0 for row in rows
    )
    metrics = METRICS + (THERMAL_METRICS if thermal else ())
    header = "| Algorithm | load | seeds | " + " | ".join(title for _, title, _ in metrics) + " |"
    lines = [header, "|---" * (len(metrics) + 3) + "|"]
    for row in rows:
        cells = [
            f"{fmt.format(row['mean'][name])} ± {fmt.format(row['sd'][name])}".replace("-", "−")
            for name, _, fmt in metrics
        ]
        lines.append(f"| {row['label']} | {row['load_multiplier']:g} | {row['seeds']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


@app.command()
def main(
    run: Annotated[
        list[str],
        typer.Option(help="LABEL=EVALUATION_JSON[#POLICY], one per seed (POLICY: its row of a file of several)"),
    ],
    json_path: Annotated[Path | None, typer.Option("--json", help="write rows (per-seed values included) here")] = None,
    bound: Annotated[
        Path | None, typer.Option(help="an evaluation JSON with an oracle row on the same scenarios, to check against")
    ] = None,
) -> None:
    """Print mean ± sd over seeds for each label (and load multiplier)."""
    runs = []
    for entry in run:
        label, _, file = entry.partition("=")
        if not file:
            raise typer.BadParameter(f"expected LABEL=FILE, got {entry!r}", param_hint="--run")
        runs.append((label, Path(file)))
    rows = aggregate(runs)
    print(markdown(rows))
    if bound is not None:
        check_bound(rows, bound)
        for row in rows:
            if "oracle_beaten_on_scenarios" in row:
                n = row["oracle_beaten_on_scenarios"]
                print(f"{row['label']}: a seed beats the oracle on {n} of {row['scenarios']} scenarios")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(
            json.dumps(
                {"command": "python -m cpo_agent.reports.seeds " + " ".join(f"--run {e}" for e in run), "rows": rows},
                indent=1,
            )
        )
        print(f"wrote {json_path}")


if __name__ == "__main__":
    app()
