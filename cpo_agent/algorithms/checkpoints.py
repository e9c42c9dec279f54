"""Checkpoints: networks with their config, feeder, fleet shape, training time and validation metrics.

Format 2 stores the case as the feeder's name, its bus count and the charger count (the observation layout of
eq. (14) follows from them, `simulator.physics.layout.ObservationLayout`), the algorithm config whole (``asdict``) and
the run options whole. Format 1 files (an ``obs_size`` instead of the bus count) are migrated when read.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, fields
from pathlib import Path
from typing import Any

import torch

from cpo_agent.algorithms.forecast_input import DEFAULT_READING, Reading
from cpo_agent.algorithms.networks import ForecastPerChargerActor, StackedActors, build_networks
from cpo_agent.algorithms.pi_td3 import PITD3Config
from cpo_agent.algorithms.td3 import TD3Config
from simulator.physics import feeders
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR, Forecast
from simulator.physics.layout import ObservationLayout

CONFIGS: dict[str, type[TD3Config]] = {"td3": TD3Config, "pi_td3": PITD3Config}
FORMAT_VERSION = 2


class CheckpointError(ValueError):
    """A checkpoint that cannot be read or does not fit the environment it is loaded into."""


def config_from_dict(algo: str, values: dict[str, Any]) -> TD3Config:
    """The algorithm config stored in a checkpoint (lists back to tuples; fields of later versions ignored)."""
    cls = CONFIGS[algo]
    known = {f.name for f in fields(cls)}
    cleaned: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items() if k in known}
    cleaned.setdefault("architecture", "mlp")
    cleaned.setdefault("saturation_penalty", 0.0)  # trained before the penalty existed
    return cls(**cleaned)


def save(path: Path, payload: dict[str, Any]) -> None:
    """Write atomically (a reader never sees half a file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_suffix(".tmp")
    torch.save({**payload, "format_version": FORMAT_VERSION}, temporary)
    temporary.replace(path)


def load(path: Path) -> dict[str, Any]:
    """A checkpoint's payload in the current format."""
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format_version") not in (1, FORMAT_VERSION):
        raise CheckpointError(f"{path} is not a checkpoint of this project (format {FORMAT_VERSION})")
    if payload["format_version"] == 1:
        payload = migrate_v1(payload, path)
    return payload


def migrate_v1(payload: dict[str, Any], path: Path) -> dict[str, Any]:
    """Format 1 stored the observation size; format 2 the bus count of the named feeder, checked against it."""
    try:
        n_buses = feeders.load(payload["feeder"]).n_buses
    except (KeyError, feeders.FeederError) as exc:
        raise CheckpointError(f"{path}: format 1 checkpoint of an unknown feeder ({exc})") from exc
    expected = ObservationLayout(n_buses, payload["n_chargers"]).size
    if payload.get("obs_size") != expected:
        raise CheckpointError(
            f"{path}: format 1 checkpoint with observation size {payload.get('obs_size')}, but {payload['feeder']} "
            f"with {payload['n_chargers']} chargers has {expected}"
        )
    migrated = {key: value for key, value in payload.items() if key != "obs_size"}
    migrated.update(format_version=FORMAT_VERSION, n_buses=n_buses)
    return migrated


def check_shape(payload: dict[str, Any], *, feeder: feeders.Feeder, n_chargers: int, path: Path) -> None:
    """Refuse a checkpoint trained for another feeder or fleet size than the environment's."""
    expected = {"feeder": feeder.name, "n_buses": feeder.n_buses, "n_chargers": n_chargers}
    found = {key: payload.get(key) for key in expected}
    if found != expected:
        raise CheckpointError(
            f"checkpoint {path} was trained for feeder {found['feeder']!r} ({found['n_buses']} buses) with "
            f"{found['n_chargers']} chargers; this environment is {feeder.name!r} ({feeder.n_buses} buses) with "
            f"{n_chargers} chargers"
        )


class MeanActor(torch.nn.Module):
    """Several forecast-reading actors of one layout as one: the mean of their actions
    (`cpo_agent.algorithms.ensemble`)."""

    def __init__(self, members: Sequence[ForecastPerChargerActor]) -> None:
        super().__init__()
        self.members = torch.nn.ModuleList(members)
        self.layout: ObservationLayout = members[0].layout
        self.extra: int = members[0].extra

        self._stacked: tuple[tuple[tuple[int, int], ...], StackedActors] | None = None
        self._weights: list[torch.nn.Parameter] | None = None

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """The members' mean action [batch, n_chargers] (each in [-1, 1], so the mean is too). Without gradients
        (deciding) the members run stacked, `networks.StackedActors`; with them each member's own pass."""
        if torch.is_grad_enabled():
            return torch.stack([member(observation) for member in self.members]).mean(dim=0)
        return self._stacked_members()(observation).mean(dim=0)

    def _apply(self, fn: Any, recurse: bool = True) -> MeanActor:
        """What `.to`, `.float` and the like run: the weights may be new tensors, so they are listed again."""
        self._weights = None
        return super()._apply(fn, recurse)

    def _stacked_members(self) -> StackedActors:
        """The stacked members of the current weights: made again when one was written to (load_state_dict, an
        in-place edit: its version counter moves) or replaced by `_apply`."""
        if self._weights is None:  # listing them walks every module: ten times the check below
            self._weights = list(self.parameters())
        weights = tuple((id(p), p._version) for p in self._weights)
        if self._stacked is None or self._stacked[0] != weights:
            self._stacked = (weights, StackedActors(list(self.members)))  # type: ignore[arg-type]
        return self._stacked[1]


class ActorPolicy:
    """A trained actor behind the `Policy` interface (deterministic, no exploration noise)."""

    def __init__(self, name: str, actor: torch.nn.Module, metadata: dict[str, Any]) -> None:
        self.name = name
        self.actor = actor.eval()
        self.metadata = metadata

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Actions [batch, n_chargers] in [-1, 1] for observations [batch, layout size]."""
        with torch.no_grad():
            return self.actor(observation.to(torch.float32)).to(observation.dtype)


class ForecastActorPolicy(ActorPolicy):
    """An actor that reads the DSO's forecast (a `ForecastPolicy`): handed each row's forecast before `act`."""

    forecast_horizon: int
    forecast_error = DEFAULT_FORECAST_ERROR
    keeps_row_state = False
    """Each call is handed its rows' forecasts: one object can decide several sites' rows together."""

    def __init__(
        self, name: str, actor: ForecastPerChargerActor | MeanActor, metadata: dict[str, Any], s_base_kva: float,
        reading: Reading = DEFAULT_READING,
    ) -> None:  # fmt: skip
        """``s_base_kva``: the feeder's base, which scales the forecast's bus powers as the observation's;
        ``reading``: what of the forecast the actor reads (`forecast_input.Reading`), which sets its horizon."""
        super().__init__(name, actor, metadata)
        self.layout, self.s_base_kva, self.reading = actor.layout, s_base_kva, reading
        self.forecast_horizon = reading.horizon
        self._forecasts: list[Forecast | None] = []

    def take_forecasts(self, forecasts: Sequence[Forecast | None]) -> None:
        """The forecast made at the coming step, per row (None: that row decides on persistence)."""
        self._forecasts = list(forecasts)

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Actions [batch, n_chargers] in [-1, 1]; rows without a forecast read it as persistence."""
        extra = self.reading.features(observation, self._forecasts, self.layout, self.s_base_kva)
        return super().act(torch.cat([observation, extra], dim=1))


def load_actor_policy(path: Path, *, name: str, feeder: feeders.Feeder, n_chargers: int) -> ActorPolicy:
    """The actor of a checkpoint, for an environment of ``feeder`` with ``n_chargers`` ports."""
    payload = load(path)
    check_shape(payload, feeder=feeder, n_chargers=n_chargers, path=path)
    config = config_from_dict(payload["algo"], payload["config"])
    layout = ObservationLayout(payload["n_buses"], payload["n_chargers"])
    extra = int(payload.get("forecast_features", 0))
    metadata = {k: v for k, v in payload.items() if k not in ("actor", "agent_state")}
    metadata["config"] = asdict(config)
    count = members_of(payload, path)
    if extra:  # an actor that reads the DSO's forecast after the observation (cpo_agent.algorithms.imitate)
        reading = Reading.of_payload(payload)
        if extra != reading.count(layout):
            raise CheckpointError(f"{path}: {extra} forecast inputs, but its {len(reading.windows)} windows make "
                                  f"{reading.count(layout)}")  # fmt: skip
        members = [ForecastPerChargerActor(layout, tuple(config.hidden), config.port_width, extra)
                   for _ in range(max(1, count))]  # fmt: skip
        forecast_actor = MeanActor(members) if count else members[0]
        load_state(forecast_actor, payload, path)
        return ForecastActorPolicy(name, forecast_actor, metadata, feeder.s_base_kva, reading)
    if count:
        raise CheckpointError(f"{path}: an ensemble of actors that read no forecast (only taught actors average)")
    actor, _ = build_networks(config.architecture, layout, tuple(config.hidden), config.port_width)
    load_state(actor, payload, path)
    return ActorPolicy(name, actor, metadata)


def load_state(actor: torch.nn.Module, payload: dict[str, Any], path: Path) -> None:
    """The file's weights into ``actor``; weights of another shape or name, or not finite (a diverged run's file:
    its actions would be NaN setpoints), are the file's error, said as such."""
    try:
        actor.load_state_dict(payload["actor"])
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: its actor's weights do not fit its config: {exc}") from exc
    broken = [name for name, tensor in actor.state_dict().items() if not bool(torch.isfinite(tensor).all())]
    if broken:
        raise CheckpointError(f"{path}: its actor has weights that are not finite (NaN or infinite) in {broken}")


def members_of(payload: dict[str, Any], source: object = "the checkpoint") -> int:
    """How many actors a file's actor averages (0: one actor, the usual file). The count must be the members its
    weights hold, so a wrong or huge count is refused before any network is built."""
    declared = payload.get("ensemble_members", 0)
    held = {key.split(".")[1] for key in payload.get("actor", {}) if key.startswith("members.")}
    if declared == 0 and not held:
        return 0
    # the count first: the set of names is built only for a count the weights already hold
    if type(declared) is not int or declared < 2 or len(held) != declared or held != {str(k) for k in range(declared)}:
        raise CheckpointError(f"{source}: ensemble_members {declared!r}, but its weights hold {len(held)} members")
    return declared
