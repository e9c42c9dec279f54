"""Checkpoints: networks with their config, feeder, fleet shape, training time and validation metrics."""

from __future__ import annotations

from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from cpo_agent.networks import ObservationLayout, build_networks
from cpo_agent.pi_td3 import PITD3Config
from cpo_agent.td3 import TD3Config

CONFIGS: dict[str, type[TD3Config]] = {"td3": TD3Config, "pi_td3": PITD3Config}
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the environment it is loaded into."""


def config_from_dict(algo: str, values: dict[str, Any]) -> TD3Config:
    cls = CONFIGS[algo]
    known = {f.name for f in fields(cls)}
    cleaned: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in known}
    cleaned.setdefault("architecture", "mlp")
    return cls(**cleaned)


def save(path: Path, payload: dict[str, Any]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp")
    torch.save({"format_version": FORMAT_VERSION, **payload}, temporary)
    temporary.replace(path)


def load(path: Path) -> dict[str, Any]:
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path} is not a checkpoint of this project (format {FORMAT_VERSION})")
    return payload


def check_shape(payload: dict[str, Any], *, feeder: str, n_chargers: int, obs_size: int, path: Path) -> None:
    expected = {"feeder": feeder, "n_chargers": n_chargers, "obs_size": obs_size}
    found = {key: payload.get(key) for key in expected}
    if found != expected:
        raise CheckpointError(
            f"checkpoint {path} was trained for feeder {found['feeder']!r} with {found['n_chargers']} chargers "
            f"(observation size {found['obs_size']}); this environment is {feeder!r} with {n_chargers} chargers "
            f"(observation size {obs_size})"
        )


class ActorPolicy:
    """A trained actor behind the `Policy` interface (deterministic, no exploration noise)."""

    def __init__(self, name: str, actor: torch.nn.Module, metadata: dict[str, Any]) -> None:
        self.name = name
        self.actor = actor.eval()
        self.metadata = metadata

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return self.actor(observation.to(torch.float32)).to(observation.dtype)


def load_actor_policy(path: Path, *, name: str, feeder: str, n_chargers: int, obs_size: int) -> ActorPolicy:
    payload = load(path)
    check_shape(payload, feeder=feeder, n_chargers=n_chargers, obs_size=obs_size, path=path)
    config = config_from_dict(payload["algo"], payload["config"])
    n_buses = (obs_size - 3 - 3 * n_chargers) // 2 + 1
    layout = ObservationLayout(n_buses, n_chargers)
    actor, _ = build_networks(config.architecture, layout, tuple(config.hidden), config.port_width)
    actor.load_state_dict(payload["actor"])
    metadata = {k: v for k, v in payload.items() if k not in ("actor", "agent_state")}
    metadata["config"] = asdict(config)
    return ActorPolicy(name, actor, metadata)
