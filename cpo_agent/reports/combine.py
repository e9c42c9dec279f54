"""One Table II from evaluations run apart (the slow planners on one core, the rest on another).

    python -m cpo_agent.reports.combine docs/results/scale_123bus/policies.json docs/results/scale_123bus/oracle.json \
        --scenarios 10 --json docs/results/table2_123bus.json

Every part is an evaluation JSON (``python -m cpo_agent.algorithms.evaluate --json``) of the same case: feeder, scenario
seed, chargers and load multiplier. ``--scenarios N`` keeps the first N scenarios of each part, which are the same
scenarios whatever count a part was run with (scenario k of seed s is always seed s * 100_003 + k). The combined
JSON has the shape of an evaluation JSON, plus ``parts``; ``--bound`` names the policy that must be at or above
every other on every scenario (the oracle) and lists where it is not. A part ``NAME=FILE#POLICY`` takes one row of
a file under another name (``"pi_td3 (taught)=scale_123bus/pi_td3_taught.json#pi_td3"``), so files that name their
rows alike combine.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from cpo_agent.algorithms.evaluation import Evaluation, markdown_table

__all__ = ["combine", "scenarios_beating"]

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
CASE_KEYS = ("feeder", "seed", "chargers", "load_multiplier", "scenario_file")


def read_part(spec: str | Path) -> tuple[str, dict[str, Any]]:
    """A part ``[NAME=]FILE[#POLICY]``: the file's evaluation JSON, with only POLICY's row (named NAME, else POLICY)
    when one is named, and a file of one policy renamed NAME (two parts may then hold rows of the same name: a
    shipped file's ``pi_td3`` beside an older file's). NAME ends at the first "=", unless the whole part is a file."""
    text, name = str(spec), ""
    if "=" in text and not Path(text.partition("#")[0]).exists():  # a file may have "=" in its path
        name, _, text = text.partition("=")
    file, _, policy = text.partition("#")
    payload = json.loads(Path(file).read_text())
    policies = payload["policies"]
    if policy:
        if policy not in policies:
            raise ValueError(f"{file} has no policy {policy!r} (it has {', '.join(policies)})")
        policies = {policy: policies[policy]}
    if name:
        if len(policies) != 1:
            raise ValueError(f"{spec}: a NAME= part must be one policy: name it, {file}#POLICY")
        policies = {name: next(iter(policies.values()))}
    return file, {**payload, "policies": policies}


def combine(parts: Sequence[str | Path], *, scenarios: int | None = None) -> dict[str, Any]:
    """The parts' policies (``[NAME=]FILE[#POLICY]``, `read_part`) on their first ``scenarios`` scenarios (all of
    the shortest part's by default)."""
    files, payloads = zip(*(read_part(part) for part in parts), strict=True)
    cases = {tuple(payload[key] for key in CASE_KEYS) for payload in payloads}
    if len(cases) != 1:
        raise ValueError(f"the parts evaluate different cases ({', '.join(CASE_KEYS)}): {sorted(map(str, cases))}")
    counts = [len(block["scenarios"]) for payload in payloads for block in payload["policies"].values()]
    count = min(counts) if scenarios is None else scenarios
    if count < 1 or count > min(counts):
        raise ValueError(f"--scenarios must be between 1 and {min(counts)} (the shortest part), got {count}")
    combined: dict[str, Any] = {key: payloads[0][key] for key in CASE_KEYS}
    combined["parts"] = [str(part) for part in parts]
    combined["policies"] = {}
    for path, payload in zip(files, payloads, strict=True):
        for policy, block in payload["policies"].items():
            if policy in combined["policies"]:
                raise ValueError(f"policy {policy!r} appears in more than one part (again in {path})")
            combined["policies"][policy] = {"scenarios": block["scenarios"][:count]}
    return combined


def scenarios_beating(combined: dict[str, Any], bound: str) -> dict[str, list[int]]:
    """For each other policy, the scenarios on which its total reward is above ``bound``'s."""
    if bound not in combined["policies"]:
        raise ValueError(f"no {bound!r} among the parts' policies")
    limit = np.array([row["total_reward"] for row in combined["policies"][bound]["scenarios"]])
    beating = {}
    for policy, block in combined["policies"].items():
        if policy != bound:
            reward = np.array([row["total_reward"] for row in block["scenarios"]])
            beating[policy] = [int(k) for k in np.flatnonzero(reward > limit + 1e-6)]
    return beating


@app.command()
def main(
    parts: Annotated[
        list[str], typer.Argument(help="evaluation JSON files of the same case, each [NAME=]FILE[#POLICY]")
    ],
    scenarios: Annotated[int | None, typer.Option(help="first N scenarios of every part (default: all shared)")] = None,
    bound: Annotated[str | None, typer.Option(help="policy that must be >= every other on every scenario")] = None,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the combined evaluation JSON here")] = None,
) -> None:
    """Print the combined Table II (and where the bound is beaten)."""
    try:
        combined = combine(parts, scenarios=scenarios)
        beating = scenarios_beating(combined, bound) if bound else None
    except (OSError, KeyError, ValueError) as exc:
        raise typer.BadParameter(str(exc)) from exc
    count = len(next(iter(combined["policies"].values()))["scenarios"])
    print(
        f"{combined['feeder']}, {combined['chargers']} chargers, {count} scenarios (seed {combined['seed']}),"
        f" load x{combined['load_multiplier']:g}\n"
    )
    evaluations = [Evaluation(policy, block["scenarios"], None) for policy, block in combined["policies"].items()]
    print(markdown_table(evaluations))
    if beating is not None:
        combined["bound"] = {"policy": bound, "beaten_on_scenarios": beating}
        worst = {policy: ks for policy, ks in beating.items() if ks}
        print(f"\n{bound} >= every policy on all {count} scenarios" if not worst else f"\n{bound} beaten: {worst}")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(combined, indent=1) + "\n")
        print(f"\nwrote {json_path}")


if __name__ == "__main__":
    app()
