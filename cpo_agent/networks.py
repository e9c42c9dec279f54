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
