"""Actor and twin critics shared by TD3 and PI-TD3 (Linear -> LayerNorm -> SiLU blocks, tanh actor)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import cast

import torch
import torch.nn.functional as F
from torch import nn

from simulator.physics.layout import PORT_FEATURES, ObservationLayout


def mlp(inputs: int, outputs: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """Linear -> LayerNorm -> SiLU blocks of the given widths, then a linear output layer."""
    layers: list[nn.Module] = []
    width = inputs
    for size in hidden:
        layers += [nn.Linear(width, size), nn.LayerNorm(size), nn.SiLU()]
        width = size
    layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)


class TanhActor(nn.Module):
    """An actor whose actions are the tanh of its pre-activations (both architectures)."""

    def preactivation(self, observation: torch.Tensor) -> torch.Tensor:
        """The actions before the tanh, [batch, n_chargers]."""
        raise NotImplementedError

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1], [batch, n_chargers]."""
        return torch.tanh(self.preactivation(observation))


class Actor(TanhActor):
    """The paper's flat actor: observation -> tanh actions, one per charger."""

    def __init__(self, obs_size: int, n_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.body = mlp(obs_size, n_actions, hidden)

    def preactivation(self, observation: torch.Tensor) -> torch.Tensor:
        """The actions before the tanh, [batch, n_chargers]."""
        return self.body(observation)


class TwinCritic(nn.Module):
    """The paper's flat twin critics Q1, Q2 over (observation, action)."""

    def __init__(self, obs_size: int, n_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.q1 = mlp(obs_size + n_actions, 1, hidden)
        self.q2 = mlp(obs_size + n_actions, 1, hidden)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q1, Q2), each [batch]."""
        x = torch.cat([observation, action], dim=1)
        return self.q1(x).squeeze(1), self.q2(x).squeeze(1)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """Polyak averaging: target <- (1 - tau) target + tau source."""
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.lerp_(s, tau)


class PerChargerActor(TanhActor):
    """One small network shared by all chargers: each port's action from its own features and an embedding of
    the grid state. Learns from every port's experience at once, and fits any number of chargers."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int) -> None:
        super().__init__()
        self.layout = layout
        self.context = mlp(layout.global_size, port_width, hidden)
        self.port = nn.Linear(PORT_FEATURES, port_width)
        self.head = nn.Sequential(nn.LayerNorm(port_width), nn.SiLU(), mlp(port_width, 1, (port_width,)))

    def context_inputs(self, observation: torch.Tensor) -> torch.Tensor:
        """What the grid-state embedding reads, [batch, its inputs]: the global part of eq. (14)."""
        return observation[:, : self.layout.global_size]

    def preactivation(self, observation: torch.Tensor) -> torch.Tensor:
        """The actions before the tanh, [batch, n_chargers]."""
        _, ports = self.layout.split(observation)
        features = self.context(self.context_inputs(observation))[:, None, :] + self.port(ports)
        return self.head(features).squeeze(2)


class PerChargerTwinCritic(nn.Module):
    """Q(s, a) from the grid-state embedding and the mean and sum of per-port embeddings of (features, action)."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int) -> None:
        super().__init__()
        self.layout = layout
        self.contexts = nn.ModuleList([mlp(layout.global_size, hidden[0], hidden[:1]) for _ in range(2)])
        self.ports = nn.ModuleList([mlp(PORT_FEATURES + 1, port_width, (port_width,)) for _ in range(2)])
        self.heads = nn.ModuleList([mlp(hidden[0] + 2 * port_width, 1, hidden) for _ in range(2)])

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q1, Q2), each [batch]."""
        context, ports = self.layout.split(observation)
        per_port = torch.cat([ports, action[:, :, None]], dim=2)
        values = []
        for head, encode_context, encode_port in zip(self.heads, self.contexts, self.ports, strict=True):
            embedded = encode_port(per_port)
            pooled = torch.cat([encode_context(context), embedded.mean(dim=1), embedded.sum(dim=1) / 10.0], dim=1)
            values.append(head(pooled).squeeze(1))
        return values[0], values[1]


def build_networks(
    architecture: str, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int = 32
) -> tuple[TanhActor, nn.Module]:
    """(actor, twin critic) of the named architecture: "mlp" (the paper's) or "per_charger"."""
    if architecture == "mlp":
        return Actor(layout.size, layout.n_chargers, hidden), TwinCritic(layout.size, layout.n_chargers, hidden)
    if architecture == "per_charger":
        return PerChargerActor(layout, hidden, port_width), PerChargerTwinCritic(layout, hidden, port_width)
    raise ValueError(f"unknown architecture {architecture!r}; choose mlp or per_charger")


class ForecastPerChargerActor(PerChargerActor):
    """`PerChargerActor` whose grid-state embedding also reads ``extra`` inputs appended after the observation of
    eq. (14) (the DSO's forecast, `cpo_agent.algorithms.forecast_input`): what is coming at every bus, not only now."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int, extra: int) -> None:
        super().__init__(layout, hidden, port_width)
        self.extra = extra
        self.context = mlp(layout.global_size + extra, port_width, hidden)

    def context_inputs(self, observation: torch.Tensor) -> torch.Tensor:
        """The global part of eq. (14), then the ``extra`` inputs after the observation ([observation, extra] rows)."""
        size = self.layout.size
        return torch.cat([observation[:, : self.layout.global_size], observation[:, size : size + self.extra]], dim=1)


def _leaves(module: nn.Module) -> list[nn.Module]:
    """A Sequential's layers in the order they run, nested Sequentials flattened."""
    if isinstance(module, nn.Sequential):
        return [leaf for child in module for leaf in _leaves(child)]
    return [module]


def _stack(layers: Sequence[nn.Module], name: str) -> torch.Tensor:
    """One parameter of every member's layer, stacked on a new first axis [members, ...]."""
    return torch.stack([cast(torch.Tensor, getattr(layer, name)) for layer in layers])


def _stacked_layer(layers: Sequence[nn.Module]) -> Callable[[torch.Tensor], torch.Tensor]:
    """The same layer of every member as one operation on [members, rows, width] (their weights stacked)."""
    first = layers[0]
    if isinstance(first, nn.Linear):
        weight, bias = _stack(layers, "weight").transpose(1, 2), _stack(layers, "bias")[:, None, :]
        return lambda x: torch.baddbmm(bias, x, weight)
    if isinstance(first, nn.LayerNorm):
        scale, shift = _stack(layers, "weight")[:, None, :], _stack(layers, "bias")[:, None, :]
        shape, eps = first.normalized_shape, first.eps
        return lambda x: torch.addcmul(shift, F.layer_norm(x, shape, eps=eps), scale)
    if isinstance(first, nn.SiLU):
        return F.silu
    raise TypeError(f"no stacked form of {type(first).__name__}")


class StackedActors:
    """Several `ForecastPerChargerActor` of one shape evaluated together, each layer of all members one batched
    operation: at a batch of one the per-operation overhead of torch is most of a forward pass, so three members
    take about the time of one instead of three (`benchmarks.shield`). The weights are copied when it is made:
    make another after they change (`checkpoints.MeanActor` does). Its float32 sums run in another order than one
    member's own pass, within the rounding tolerance of `tests/algorithms/rounding.py`."""

    def __init__(self, members: Sequence[ForecastPerChargerActor]) -> None:
        first = members[0]
        self.count, self.layout, self.context_inputs = len(members), first.layout, first.context_inputs
        with torch.no_grad():
            self.context = [_stacked_layer(same) for same in zip(*(_leaves(m.context) for m in members), strict=True)]
            self.port = _stacked_layer([m.port for m in members])
            self.head = [_stacked_layer(same) for same in zip(*(_leaves(m.head) for m in members), strict=True)]

    def __call__(self, observation: torch.Tensor) -> torch.Tensor:
        """Every member's actions [members, batch, n_chargers] in [-1, 1]."""
        batch, count = observation.shape[0], self.count
        _, ports = self.layout.split(observation)
        context = self.context_inputs(observation).expand(count, -1, -1)  # [members, batch, inputs]
        for layer in self.context:
            context = layer(context)
        n_ports = ports.shape[1]
        per_port = self.port(ports.reshape(1, batch * n_ports, -1).expand(count, -1, -1))
        x = (context[:, :, None, :] + per_port.view(count, batch, n_ports, -1)).view(count, batch * n_ports, -1)
        for layer in self.head:
            x = layer(x)
        return torch.tanh(x.view(count, batch, n_ports))
