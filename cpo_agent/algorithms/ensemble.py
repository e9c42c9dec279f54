r"""Several taught actors as one policy: the mean of their actions.

Actors fitted to the same teacher from other network seeds (or other demonstrated days) err in other directions, so
the mean of their actions is nearer the teacher than each one; on the 34-bus validation days the mean of three
192-day fits through the shield beat the best single one of them (docs/results.md, "An ensemble of taught actors").
The file written is an ordinary PI-TD3 checkpoint whose actor holds the members (``ensemble_members`` says how many;
`checkpoints.MeanActor` averages them), so every command that takes ``--policy pi_td3 --checkpoint`` runs it; the
shipped 34-bus brain is one (the mean of three 192-day fits).

    python -m cpo_agent.algorithms.ensemble --members runs/imitate/34bus-pool-s9/best.pt \
        runs/imitate/34bus-pool-s10/best.pt runs/imitate/34bus-pool-s11/best.pt --out runs/ensemble/34bus-pool.pt
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import tyro

from cpo_agent.algorithms import checkpoints
from cpo_agent.algorithms.forecast_input import Reading

__all__ = ["EnsembleArgs", "combine", "mismatches"]

MUST_AGREE = ("algo", "feeder", "n_buses", "n_chargers", "config", "forecast_features")
"""What every member must share: the case and the network's shape; and what of the forecast it reads, compared as
`Reading` (a file that names no windows reads the default, as one that names them)."""


@dataclass(frozen=True)
class EnsembleArgs:
    """The command line of `python -m cpo_agent.algorithms.ensemble`."""

    members: tuple[Path, ...]
    """Two or more checkpoints of forecast-reading actors of one case (e.g. `imitate`'s best.pt of several seeds)."""
    out: Path
    """The checkpoint to write."""


def mismatches(payloads: list[dict[str, Any]], names: list[str]) -> list[str]:
    """Every way the members cannot be averaged (empty: they can)."""
    errors = []
    for name, payload in zip(names, payloads, strict=True):
        if not payload.get("forecast_features"):
            errors.append(f"{name}: reads no forecast (only forecast-reading actors average)")
        if checkpoints.members_of(payload, name):
            errors.append(f"{name}: is itself an ensemble")
    for key in MUST_AGREE:
        first = payloads[0].get(key)
        for name, payload in zip(names[1:], payloads[1:], strict=True):
            if payload.get(key) != first:
                errors.append(f"{name}: {key} {payload.get(key)!r} differs from {names[0]}'s {first!r}")
    first_reading, *readings = (Reading.of_payload(payload) for payload in payloads)
    for name, reading in zip(names[1:], readings, strict=True):
        if reading != first_reading:
            errors.append(f"{name}: reads the forecast as {reading}, {names[0]} as {first_reading}")
    return errors


def combine(args: EnsembleArgs) -> dict[str, Any]:
    """The ensemble's payload: the first member's case and config, every member's actor and validation."""
    if len(args.members) < 2:
        raise checkpoints.CheckpointError("an ensemble needs two or more --members")
    payloads = [checkpoints.load(path) for path in args.members]
    names = [str(path) for path in args.members]
    errors = mismatches(payloads, names)
    if errors:
        raise checkpoints.CheckpointError("cannot average these actors:\n  " + "\n  ".join(errors))
    state: dict[str, torch.Tensor] = {}
    for k, payload in enumerate(payloads):
        state.update({f"members.{k}.{key}": value for key, value in payload["actor"].items()})
    kept = {key: value for key, value in payloads[0].items() if key in MUST_AGREE or key == "trained_by"}
    return {
        **kept,
        **Reading.of_payload(payloads[0]).to_payload(),
        "ensemble_members": len(payloads),
        "members": [member_record(name, payload) for name, payload in zip(names, payloads, strict=True)],
        "command": "python -m cpo_agent.algorithms.ensemble --members "
        + " ".join(shlex.quote(name) for name in names)
        + f" --out {shlex.quote(str(args.out))}",
        "actor": state,
    }


def member_record(name: str, payload: dict[str, Any]) -> dict[str, Any]:
    """What the ensemble file keeps of a member: where it came from, how it was made and how it validated."""
    return {"file": name, "seed": payload.get("seed"), "validation": payload.get("validation"),
            "command": payload.get("command")}  # fmt: skip


def main(argv: list[str] | None = None) -> None:
    """The command line: `EnsembleArgs` (``--help`` lists them)."""
    args = tyro.cli(EnsembleArgs, args=argv, prog="python -m cpo_agent.algorithms.ensemble")
    try:
        payload = combine(args)
    except checkpoints.CheckpointError as exc:
        raise SystemExit(f"error: {exc}") from exc
    checkpoints.save(args.out, payload)
    print(f"wrote {args.out}: the mean of {payload['ensemble_members']} actors")


if __name__ == "__main__":
    main()
