"""PI-TD3 (paper Section III, Algorithm 1): TD3's critics, and an actor trained on eq. (19) by back-propagating
K-step model rollouts through the environment's own differentiable transition and reward.

Actor update, top to bottom: sample length-K windows of exogenous inputs u_t..u_{t+K} and the logged battery
energy e_t from the replay; hold u fixed; for j = 0..K-1 build s_{t+j} = observe(e_{t+j}, u_{t+j}), act
a = pi(s), clip to limits, solve the power flow of step t+j (fixed iterations, differentiable), score
R(s_{t+j}, a) and move to e_{t+j+1} with u_{t+j+1}'s arrivals and departures; add gamma^K Q(s_{t+K}, pi(s_{t+K}))
and ascend the sum. Every quantity of rollout step j comes from time index t+j.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cpo_agent.algorithms.replay import EpisodeReplay
from cpo_agent.algorithms.td3 import TD3, TD3Config
from simulator.physics.dynamics import ChargingPhysics


@dataclass(frozen=True)
class PITD3Config(TD3Config):
    """TD3's config plus the rollout horizon and the optimiser settings of PI-TD3."""

    horizon: int = 10
    """K, rollout length of the actor objective (>= 1)."""
    actor_lr: float = 2e-3
    """AdamW learning rate of the actor."""
    critic_lr: float = 5e-4
    """AdamW learning rate of the critics."""
    betas: tuple[float, float] = (0.7, 0.95)
    """AdamW betas of both optimizers."""
    actor_batch_size: int = 32
    """Windows per actor update."""
    policy_delay: int = 2
    """Critic updates per actor update."""
    power_flow_iterations: int = 8
    """Fixed power-flow updates in rollouts (7 give 6e-9 p.u., 10 give 5e-12 at nominal load; docs/benchmarks.md)."""


class PITD3(TD3):
    """TD3 with the physics-informed actor objective of eq. (19)."""

    algo = "pi_td3"
    config: PITD3Config

    def __init__(self, physics: ChargingPhysics, config: PITD3Config, generator: torch.Generator) -> None:
        if config.horizon < 1:
            raise ValueError(f"horizon K must be >= 1, got {config.horizon}")
        super().__init__(physics, config, generator)
        self.actor_optimizer = torch.optim.AdamW(self.actor.parameters(), lr=config.actor_lr, betas=config.betas)
        self.critic_optimizer = torch.optim.AdamW(self.critic.parameters(), lr=config.critic_lr, betas=config.betas)

    def actor_loss(self, replay: EpisodeReplay) -> torch.Tensor:
        """Minus the K-step model return of eq. (19) plus the discounted critic value at step K, plus the saturation
        penalty averaged over the K + 1 actor calls."""
        cfg, physics = self.config, self.physics
        window = replay.sample(cfg.actor_batch_size, cfg.horizon, self.generator)
        energy = window.energy[:, 0]
        objective = torch.zeros(energy.shape[0])
        penalty = torch.zeros(())
        for j in range(cfg.horizon):
            exo = window.exogenous[j]
            observation = physics.observe(energy, exo)
            action, step_penalty = self.act_for_loss(observation)
            penalty = penalty + step_penalty
            power, energy_after = physics.apply_action(energy, action, exo)
            flow = physics.voltages(power, exo, pf_iterations=cfg.power_flow_iterations)
            reward = physics.reward(power, energy_after, flow.vm_pu, exo, flow.v_pu).total
            objective = objective + cfg.gamma**j * cfg.reward_scale * reward
            energy = physics.next_energy(energy_after, window.exogenous[j + 1])
        final = physics.observe(energy, window.exogenous[cfg.horizon])
        action, step_penalty = self.act_for_loss(final)
        q1, _ = self.critic(final, action)
        objective = objective + cfg.gamma**cfg.horizon * q1
        return -objective.mean() + (penalty + step_penalty) / (cfg.horizon + 1)
