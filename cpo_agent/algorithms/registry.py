"""Resolve a policy name (and optional checkpoint) to a `Policy` for a feeder and fleet size."""

from __future__ import annotations

import re
from pathlib import Path

from cpo_agent.algorithms import checkpoints
from cpo_agent.algorithms.policies import HEURISTICS, Policy, heuristic
from simulator.physics.feeders import Feeder

SHIPPED = Path(__file__).resolve().parent.parent / "shipped"
AGENTS = ("pi_td3", "td3")
SB3_AGENTS = ("sac", "ppo")
POLICY_NAMES: tuple[str, ...] = (
    *HEURISTICS, *AGENTS, *SB3_AGENTS, "oracle", "oracle_targets", "mpc", "limits_only",
)  # fmt: skip


def shipped_checkpoint(algo: str, feeder: str, n_chargers: int) -> Path:
    """Where the project-trained policy for this case lives in the repository (a grid's name as a file name:
    ``simbench:1-LV-semiurb4--0-sw`` as ``simbench-1-LV-semiurb4--0-sw``)."""
    return SHIPPED / f"{algo}_{file_name(feeder)}_{n_chargers}.pt"


def file_name(feeder: str) -> str:
    """A feeder's name as it appears in file names: the colon of a grid name a dash, any other odd character _."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", feeder.replace(":", "-", 1))


class PolicyError(ValueError):
    """An unknown policy or a checkpoint that does not fit."""


def load_policy(
    name: str,
    *,
    feeder: Feeder,
    n_chargers: int,
    checkpoint: Path | None = None,
    forecast: str = "persistence",
    horizon: int = 16,
) -> Policy:
    """The policy ``name`` for a feeder and fleet size: a heuristic, a shipped or given checkpoint, an SB3 model folder,
    or the oracle."""
    if name in HEURISTICS:
        if checkpoint is not None:
            raise PolicyError(f"policy {name!r} is a heuristic and takes no checkpoint")
        return heuristic(name, n_chargers)
    if name in AGENTS:
        path = checkpoint or shipped_checkpoint(name, feeder.name, n_chargers)
        if not path.exists():
            raise PolicyError(
                f"no checkpoint for {name!r} on {feeder.name} with {n_chargers} chargers at {path}; train one with "
                f"python -m cpo_agent.algorithms.train --algo {name} --feeder {feeder.name} --chargers {n_chargers} "
                f"--budget-minutes 25 --out runs/{name}_{feeder.name}_{n_chargers} and pass --checkpoint "
                f"runs/{name}_{feeder.name}_{n_chargers}/best.pt"
            )
        try:
            return checkpoints.load_actor_policy(path, name=name, feeder=feeder, n_chargers=n_chargers)
        except checkpoints.CheckpointError as exc:
            raise PolicyError(str(exc)) from exc
    if name in SB3_AGENTS:
        folder = checkpoint or SHIPPED / f"{name}_{file_name(feeder.name)}_{n_chargers}"
        if not (folder / "model.zip").exists():
            shipped = ", ".join(sorted(p.name for p in SHIPPED.glob(f"{name}_*") if (p / "model.zip").exists()))
            run = f"runs/{name}_{feeder.name}_{n_chargers}"
            raise PolicyError(
                f"no {name} model for {feeder.name} with {n_chargers} chargers in {folder} (shipped: "
                f"{shipped or 'none'}); train one with python -m cpo_agent.algorithms.sb3_baselines --algo {name} "
                f"--feeder {feeder.name} --chargers {n_chargers} --budget-minutes 6 --out {run} "
                f"and pass --checkpoint {run}"
            )
        from cpo_agent.algorithms.sb3_baselines import load_sb3_policy

        try:
            return load_sb3_policy(folder, name=name, feeder=feeder.name, n_chargers=n_chargers)
        except ValueError as exc:
            raise PolicyError(str(exc)) from exc
    if name == "mpc":
        from cpo_agent.algorithms.mpc import ForecastMPCPolicy, MPCConfig, MPCPolicy, PerfectMPCPolicy

        if forecast not in ("persistence", "perfect", "dso") or horizon < 1:
            raise PolicyError(
                f"mpc needs --forecast persistence|perfect|dso and a horizon >= 1, got {forecast!r}, {horizon}"
            )
        config = MPCConfig(horizon=horizon)
        kinds = {"persistence": MPCPolicy, "perfect": PerfectMPCPolicy, "dso": ForecastMPCPolicy}
        return kinds[forecast](feeder, n_chargers, config)
    if name == "limits_only":  # the DSO's limits alone, no network (what --dso-interface openadr3 runs)
        from cpo_agent.algorithms.limits_only import LimitsOnlyPolicy

        return LimitsOnlyPolicy(feeder, n_chargers)
    if name == "oracle":
        from cpo_agent.algorithms.mpc import perfect_schedule
        from cpo_agent.algorithms.oracle import OracleConfig, OraclePolicy

        return OraclePolicy(feeder, OracleConfig(objective="reward"), warm_start=perfect_schedule)
    if name == "oracle_targets":
        from cpo_agent.algorithms.oracle import OracleConfig, OraclePolicy

        return OraclePolicy(feeder, OracleConfig(objective="targets"))
    raise PolicyError(f"unknown policy {name!r}; choose one of {', '.join(POLICY_NAMES)}")
