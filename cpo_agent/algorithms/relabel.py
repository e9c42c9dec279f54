"""The student's own states, labelled by a teacher that can be asked anywhere (DAgger, Ross et al. 2011).

An actor fitted to the oracle's days sees, once it acts itself, states the oracle never visited (an EV a little
emptier, a bus a little lower), and its errors compound: alone, the fitted actor left 3.6× the oracle's violation
on the evaluation days of docs/results.md ("The brain taught by the planner") although its error on the oracle's
own states moves the voltages by about a millivolt. The oracle plans a
whole day from its start and cannot be asked what to do in a state of the student's; the perfect-forecast MPC
(`cpo_agent.algorithms.mpc.PerfectMPCPolicy`: the day's true loads, prices and arrivals over 16 steps, re-solved
from the observation at every step) can. So: run the student (through the voltage shield, as the agent runs it)
over a training day, ask the MPC at every state what it would do, and keep (state, the MPC's action) as more
demonstrations. The student steers; the MPC only labels.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from cpo_agent.algorithms.checkpoints import ForecastActorPolicy
from cpo_agent.algorithms.forecast_input import DEFAULT_READING
from cpo_agent.algorithms.mpc import PerfectMPCPolicy
from cpo_agent.algorithms.policies import ForecastPolicy
from cpo_agent.algorithms.registry import load_policy
from cpo_agent.algorithms.shield import VoltageShield
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.forecast import dso_forecast
from simulator.physics.layout import ObservationLayout
from simulator.physics.runtime import set_threads

__all__ = ["relabelled_day"]


def relabelled_day(feeder_name: str, day: scenario.Scenario, student: Path) -> tuple[np.ndarray, np.ndarray, float]:
    """(the student's observations [T, obs size + its forecast inputs], the MPC's normalised actions there
    [T, n_chargers], the student's shielded reward on the day)."""
    set_threads(1)
    grid = feeders.load(feeder_name)
    policy = load_policy("pi_td3", feeder=grid, n_chargers=day.n_chargers, checkpoint=student)
    teacher = PerfectMPCPolicy(grid, day.n_chargers)
    teacher.plan([day])
    layout = ObservationLayout(grid.n_buses, day.n_chargers)
    reads_forecast = isinstance(policy, ForecastPolicy)
    reading = policy.reading if isinstance(policy, ForecastActorPolicy) else DEFAULT_READING
    env = ChargingEnv(grid, n_chargers=day.n_chargers)
    observation = env.reset([day])
    assert env.physics is not None
    shield = VoltageShield(env.physics)
    states, labels, total = [], [], 0.0
    for t in range(day.n_steps):
        made = dso_forecast(day, t, horizon=reading.horizon, seed=day.seed or 0)
        extra = reading.features(observation, [made], layout, grid.s_base_kva) if reads_forecast else None
        states.append((observation if extra is None else torch.cat([observation, extra], dim=1))[0].numpy())
        labels.append(teacher.act(observation)[0].numpy())
        if isinstance(policy, ForecastPolicy):
            policy.take_forecasts([made])
        action = policy.act(observation)
        power, _ = env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)
        ahead = [made] if reads_forecast else None  # the product's shield: looking ahead on what the policy read
        result = env.step_setpoints(shield.project(env.energy, power, env.exo_now, forecasts=ahead))
        observation, total = result.observation, total + float(result.reward[0])
    return np.stack(states).astype(np.float32), np.stack(labels).astype(np.float32), total
