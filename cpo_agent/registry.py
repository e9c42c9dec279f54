"""Resolve a policy name (and optional checkpoint) to a `Policy` for a feeder and fleet size."""

from __future__ import annotations

from pathlib import Path

from cpo_agent.policies import HEURISTICS, Policy, heuristic
from simulator.feeders import Feeder

POLICY_NAMES: tuple[str, ...] = tuple(HEURISTICS)


class PolicyError(ValueError):
    """An unknown policy or a checkpoint that does not fit."""


def load_policy(name: str, *, feeder: Feeder, n_chargers: int, checkpoint: Path | None = None) -> Policy:
    if name in HEURISTICS:
        if checkpoint is not None:
            raise PolicyError(f"policy {name!r} is a heuristic and takes no checkpoint")
        return heuristic(name, n_chargers)
    raise PolicyError(f"unknown policy {name!r}; choose one of {', '.join(POLICY_NAMES)}")
