"""Actor and twin critics shared by TD3 and PI-TD3 (Linear -> LayerNorm -> SiLU blocks, tanh actor)."""

from __future__ import annotations

import torch
from torch import nn


def mlp(inputs: int, outputs: int, hidden: tuple[int, ...]) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = inputs
    for size in hidden:
        layers += [nn.Linear(width, size), nn.LayerNorm(size), nn.SiLU()]
        width = size
    layers.append(nn.Linear(width, outputs))
    return nn.Sequential(*layers)


class Actor(nn.Module):
    def __init__(self, obs_size: int, n_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.body = mlp(obs_size, n_actions, hidden)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(observation))


class TwinCritic(nn.Module):
    def __init__(self, obs_size: int, n_actions: int, hidden: tuple[int, ...]) -> None:
        super().__init__()
        self.q1 = mlp(obs_size + n_actions, 1, hidden)
        self.q2 = mlp(obs_size + n_actions, 1, hidden)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([observation, action], dim=1)
        return self.q1(x).squeeze(1), self.q2(x).squeeze(1)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.lerp_(s, tau)


class ObservationLayout:
    """Where each block of the state of eq. (14) sits: 3 global values, p and q per non-slack bus, then SoC,
    steps left and bus per charger (see `simulator.dynamics.ChargingPhysics.observe`)."""

    def __init__(self, n_buses: int, n_chargers: int) -> None:
        self.n_buses, self.n_chargers = n_buses, n_chargers
        self.global_size = 3 + 2 * (n_buses - 1)
        self.size = self.global_size + 3 * n_chargers

    def split(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(global block [B, global_size], per-charger features [B, n_chargers, 5]): SoC, steps left, bus
        position, and the net p and q at the charger's own bus."""
        g, i, n = self.global_size, self.n_chargers, self.n_buses - 1
        soc = observation[:, g : g + i]
        steps_left = observation[:, g + i : g + 2 * i]
        bus_position = observation[:, g + 2 * i : g + 3 * i]
        # Clamped so that a malformed observation gives a wrong answer for that port, not an index error.
        bus = ((bus_position * self.n_buses).round().long() - 1).clamp(0, n - 1)
        p_bus = observation[:, 3 : 3 + n].gather(1, bus)
        q_bus = observation[:, 3 + n : 3 + 2 * n].gather(1, bus)
        return observation[:, :g], torch.stack([soc, steps_left, bus_position, p_bus, q_bus], dim=2)


class PerChargerActor(nn.Module):
    """One small network shared by all chargers: each port's action from its own features and an embedding of
    the grid state. Learns from every port's experience at once, and fits any number of chargers."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int) -> None:
        super().__init__()
        self.layout = layout
        self.context = mlp(layout.global_size, port_width, hidden)
        self.port = nn.Linear(5, port_width)
        self.head = nn.Sequential(nn.LayerNorm(port_width), nn.SiLU(), mlp(port_width, 1, (port_width,)))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        context, ports = self.layout.split(observation)
        features = self.context(context)[:, None, :] + self.port(ports)
        return torch.tanh(self.head(features).squeeze(2))


class PerChargerTwinCritic(nn.Module):
    """Q(s, a) from the grid-state embedding and the mean and sum of per-port embeddings of (features, action)."""

    def __init__(self, layout: ObservationLayout, hidden: tuple[int, ...], port_width: int) -> None:
        super().__init__()
        self.layout = layout
        self.contexts = nn.ModuleList([mlp(layout.global_size, hidden[0], hidden[:1]) for _ in range(2)])
        self.ports = nn.ModuleList([mlp(6, port_width, (port_width,)) for _ in range(2)])
        self.heads = nn.ModuleList([mlp(hidden[0] + 2 * port_width, 1, hidden) for _ in range(2)])

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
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
) -> tuple[nn.Module, nn.Module]:
    """(actor, twin critic) of the named architecture: "mlp" (the paper's) or "per_charger"."""
    if architecture == "mlp":
        return Actor(layout.size, layout.n_chargers, hidden), TwinCritic(layout.size, layout.n_chargers, hidden)
    if architecture == "per_charger":
        return PerChargerActor(layout, hidden, port_width), PerChargerTwinCritic(layout, hidden, port_width)
    raise ValueError(f"unknown architecture {architecture!r}; choose mlp or per_charger")
