"""Replay of whole episodes: battery energy, actions, rewards and the exogenous inputs of every step.

Observations are not stored: they are rebuilt by `ChargingPhysics.observe` from the stored energy and exogenous
inputs, so a sampled window of exogenous inputs and its logged states come from the same time index by
construction. TD3 samples single transitions; PI-TD3 samples length-K windows.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from simulator.physics.dynamics import Exogenous
from simulator.physics.env import ExogenousSeries


@dataclass
class Window:
    """A batch of windows of length K starting at steps t: energy e_t..e_{t+K}, actions and rewards of
    t..t+K-1 and the exogenous inputs of t..t+K (the last one for the bootstrap state)."""

    energy: torch.Tensor
    """[batch, K + 1, n_chargers]."""
    action: torch.Tensor
    """[batch, K, n_chargers]."""
    reward: torch.Tensor
    """[batch, K]."""
    exogenous: list[Exogenous]
    """K + 1 steps, each with leading dim [batch]."""


class EpisodeReplay:
    """A ring buffer of whole episodes (energies, actions, rewards and exogenous inputs); observations are rebuilt from
    them."""

    def __init__(self, capacity_episodes: int, n_steps: int, n_chargers: int, n_buses: int) -> None:
        self.capacity = capacity_episodes
        self.n_steps = n_steps
        f32 = torch.float32
        self.energy = torch.zeros(capacity_episodes, n_steps, n_chargers, dtype=f32)
        self.action = torch.zeros(capacity_episodes, n_steps, n_chargers, dtype=f32)
        self.reward = torch.zeros(capacity_episodes, n_steps, dtype=f32)
        self.exo: dict[str, torch.Tensor] = {}
        self._sizes = {"net_load_kw": n_buses, "load_kvar": n_buses}
        self.n_chargers = n_chargers
        self.stored = 0
        self.next_slot = 0

    def add_episodes(
        self, exogenous: ExogenousSeries, energy: torch.Tensor, action: torch.Tensor, reward: torch.Tensor
    ) -> None:
        """Store finished episodes: energy/action [B, T, n_chargers], reward [B, T]."""
        for k in range(energy.shape[0]):
            slot = self.next_slot
            self.energy[slot] = energy[k]
            self.action[slot] = action[k]
            self.reward[slot] = reward[k]
            for field in fields(ExogenousSeries):
                series = getattr(exogenous, field.name)
                if series is None:  # a per-EV field of a homogeneous fleet: the physics uses the fleet's scalars
                    continue
                value = series[k].to(torch.float32)
                if field.name not in self.exo:
                    self.exo[field.name] = torch.zeros((self.capacity, *value.shape), dtype=torch.float32)
                self.exo[field.name][slot] = value
            self.next_slot = (slot + 1) % self.capacity
            self.stored = min(self.stored + 1, self.capacity)

    @property
    def transitions(self) -> int:
        """Transitions stored (episodes times steps)."""
        return self.stored * self.n_steps

    def sample(self, batch: int, horizon: int, generator: torch.Generator) -> Window:
        """Windows of ``horizon`` steps starting uniformly in [0, T - horizon - 1]."""
        if horizon >= self.n_steps:
            raise ValueError(f"horizon {horizon} must be shorter than the episode ({self.n_steps} steps)")
        episode = torch.randint(0, self.stored, (batch,), generator=generator)
        start = torch.randint(0, self.n_steps - horizon, (batch,), generator=generator)
        steps = start[:, None] + torch.arange(horizon + 1)
        rows = episode[:, None]
        exogenous = [
            Exogenous(**{name: values[episode, start + j] for name, values in self.exo.items()})
            for j in range(horizon + 1)
        ]
        return Window(
            energy=self.energy[rows, steps],
            action=self.action[rows, steps[:, :-1]],
            reward=self.reward[rows, steps[:, :-1]],
            exogenous=exogenous,
        )
