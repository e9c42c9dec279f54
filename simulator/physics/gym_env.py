"""A `gymnasium.Env` over one scenario at a time, for off-the-shelf libraries (stable-baselines3)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch

from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario import Scenario


class ChargingGymEnv(gym.Env[np.ndarray, np.ndarray]):
    """Single-scenario view of `ChargingEnv`. Each reset draws a new scenario from the seeded stream (or cycles
    through ``scenarios`` when given). Observations are float32; actions are clipped to [-1, 1]."""

    metadata = {"render_modes": []}  # noqa: RUF012 (gymnasium declares it as an instance attribute)

    def __init__(
        self,
        feeder: str = "34bus",
        *,
        n_chargers: int = 150,
        load_multiplier: float | None = None,
        n_steps: int = scenario.DEFAULT_STEPS,
        scenarios: list[Scenario] | None = None,
        profiles: str = "generated",
        days: str | None = None,
    ) -> None:
        """``profiles`` and ``days`` as `simulator.physics.scenario.generate` takes them (a SimBench grid's year:
        ``profiles="simbench"``, its training split by default)."""
        super().__init__()
        self.profiles, self.days = profiles, days
        self.grid = feeders.load(feeder)
        self.env = ChargingEnv(self.grid, n_chargers=n_chargers)
        self.n_chargers = n_chargers
        self.load_multiplier = scenario.default_load_multiplier(feeder) if load_multiplier is None else load_multiplier
        self.n_steps = n_steps
        self.fixed_scenarios = scenarios
        self.episode = 0
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(self.env.observation_size,), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(n_chargers,), dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        """The next scenario (a fixed one in turn, or a new one of the seed stream) as a float32 observation."""
        super().reset(seed=seed)
        if self.fixed_scenarios:
            current = self.fixed_scenarios[self.episode % len(self.fixed_scenarios)]
        else:
            draw = int(self.np_random.integers(0, 2**31 - 1))
            current = scenario.generate(
                self.grid,
                n_chargers=self.n_chargers,
                seed=draw,
                n_steps=self.n_steps,
                load_multiplier=self.load_multiplier,
                profiles=self.profiles,
                days=self.days,
            )
        self.episode += 1
        observation = self.env.reset([current])
        return observation[0].numpy().astype(np.float32), {"scenario_seed": current.seed}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One step of the single-scenario environment."""
        clipped = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
        result = self.env.step(torch.as_tensor(clipped)[None])
        info = {
            key: float(result.info[key][0])
            for key in ("reward_voltage", "reward_profit", "reward_user", "reward_thermal")
        }
        return (
            result.observation[0].numpy().astype(np.float32),
            float(result.reward[0]),
            result.done,
            False,
            info,
        )
