"""TD3 (Fujimoto et al., 2018): twin critics, target networks, delayed policy updates, target policy smoothing
and Gaussian exploration, on the charging environment's state, reward and network sizes."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F

from cpo_agent.algorithms.networks import build_networks, soft_update
from cpo_agent.algorithms.replay import EpisodeReplay
from simulator.physics.dynamics import ChargingPhysics
from simulator.physics.layout import ObservationLayout


@dataclass(frozen=True)
class TD3Config:
    """Hyperparameters shared by TD3 and PI-TD3."""

    hidden: tuple[int, ...] = (128, 128)
    """Hidden layer widths of actor and critics."""
    architecture: Literal["per_charger", "mlp"] = "per_charger"
    """"per_charger" (one network shared by all ports) or "mlp" (the paper's flat network)."""
    port_width: int = 32
    """Width of the per-port layers of the per_charger architecture."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Soft target-update rate."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    batch_size: int = 64
    """Transitions per update."""
    policy_delay: int = 2
    """Critic updates per actor (and target) update."""
    exploration_noise: float = 0.1
    """Std of the Gaussian noise added to actions while collecting."""
    target_noise: float = 0.2
    """Std of the target policy smoothing noise."""
    target_noise_clip: float = 0.5
    """Clip of the target policy smoothing noise."""
    reward_scale: float = 1e-3
    """Rewards are multiplied by this before learning (the voltage term reaches 1e4 per step)."""
    saturation_penalty: float = 1e-3
    """β of the actor's pre-activation penalty, β · (batch mean of Σ over chargers of u²), u the actions before
    the tanh: it pulls a saturated actor back, where the policy gradient through the tanh vanishes; the same for
    both agents (0: none; checkpoints from before it read as 0). With 1e-3 no TD3 seed collapsed to the
    CAFAP-like corner (docs/results.md, "A TD3 that does not collapse")."""


class TD3:
    """TD3 on the charging environment's state, reward and networks."""

    algo = "td3"

    def __init__(self, physics: ChargingPhysics, config: TD3Config, generator: torch.Generator) -> None:
        self.physics, self.config, self.generator = physics, config, generator
        layout = ObservationLayout(physics.feeder.n_buses, physics.n_chargers)
        self.actor, self.critic = build_networks(config.architecture, layout, tuple(config.hidden), config.port_width)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr)
        self.updates = 0

    def explore(self, observation: torch.Tensor) -> torch.Tensor:
        """Deterministic actions plus Gaussian exploration noise, clipped to [-1, 1]."""
        with torch.no_grad():
            action = self.actor(observation)
        noise = torch.randn(action.shape, generator=self.generator) * self.config.exploration_noise
        return (action + noise).clamp(-1.0, 1.0)

    def critic_update(self, replay: EpisodeReplay) -> dict[str, float]:
        """One TD3 critic step (and, every ``policy_delay`` steps, an actor and target step); returns the losses."""
        cfg = self.config
        window = replay.sample(cfg.batch_size, 1, self.generator)
        observation = self.physics.observe(window.energy[:, 0], window.exogenous[0])
        next_observation = self.physics.observe(window.energy[:, 1], window.exogenous[1])
        with torch.no_grad():
            noise = (torch.randn(window.action[:, 0].shape, generator=self.generator) * cfg.target_noise).clamp(
                -cfg.target_noise_clip, cfg.target_noise_clip
            )
            next_action = (self.actor_target(next_observation) + noise).clamp(-1.0, 1.0)
            target_q = torch.min(*self.critic_target(next_observation, next_action))
            target = window.reward[:, 0] * cfg.reward_scale + cfg.gamma * target_q
        q1, q2 = self.critic(observation, window.action[:, 0])
        loss = F.mse_loss(q1, target) + F.mse_loss(q2, target)
        self.critic_optimizer.zero_grad()
        loss.backward()
        self.critic_optimizer.step()
        return {"critic_loss": loss.item()}

    def act_for_loss(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The actor's actions and their pre-activation penalty (`TD3Config.saturation_penalty`), for a loss."""
        beta = self.config.saturation_penalty
        if beta == 0.0:
            return self.actor(observation), torch.zeros(())
        before = self.actor.preactivation(observation)
        return torch.tanh(before), beta * before.square().sum(dim=1).mean()

    def actor_loss(self, replay: EpisodeReplay) -> torch.Tensor:
        """Minus Q1 of the actor's actions on replayed observations, plus the saturation penalty."""
        window = replay.sample(self.config.batch_size, 1, self.generator)
        observation = self.physics.observe(window.energy[:, 0], window.exogenous[0])
        action, penalty = self.act_for_loss(observation)
        q1, _ = self.critic(observation, action)
        return -q1.mean() + penalty

    def update(self, replay: EpisodeReplay) -> dict[str, float]:
        """One critic update; every ``policy_delay``-th call also an actor update and soft target updates."""
        stats = self.critic_update(replay)
        self.updates += 1
        if self.updates % self.config.policy_delay == 0:
            loss = self.actor_loss(replay)
            self.actor_optimizer.zero_grad()
            loss.backward()
            self.actor_optimizer.step()
            soft_update(self.critic_target, self.critic, self.config.tau)
            soft_update(self.actor_target, self.actor, self.config.tau)
            stats["actor_loss"] = loss.item()
        return stats

    def state(self) -> dict[str, object]:
        """Networks, targets, optimisers and the update count, for last.pt."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "updates": self.updates,
        }

    def load_state(self, state: dict) -> None:
        """Restore what `state` returned."""
        for name in ("actor", "critic", "actor_target", "critic_target", "actor_optimizer", "critic_optimizer"):
            getattr(self, name).load_state_dict(state[name])
        self.updates = int(state["updates"])
