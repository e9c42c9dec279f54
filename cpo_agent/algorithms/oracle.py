"""The perfect-foresight oracle (the paper's "MPC (Oracle)"): one linear programme per scenario over the whole
horizon, solved with HiGHS, then replayed through the real simulator.

Two objectives (`OracleConfig.objective`):

- ``"reward"`` (``--policy oracle``): the scored reward itself, eq. (15)-(16) with the evaluation's weights. All
  three terms are convex piecewise-linear in the powers, energies and (linearised) voltages: lambda_1 times a
  slack per (bus, step) outside the band, the profit, and -lambda_3 times a slack per (EV, step within epsilon of
  departure) for the SoC shortfall of that step. Successive linearisation with a line search: each pass
  re-linearises around the best replayed schedule, solves, and keeps a step towards the new solution only if the
  simulator's replayed reward improves (so no pass lowers it). ``--policy oracle`` starts from the
  perfect-forecast MPC's schedule (`cpo_agent.algorithms.mpc.perfect_schedule`), which re-linearises at every step: the
  oracle is then never below that MPC, and the whole-day passes improve on it where they can.
- ``"targets"`` (``--policy oracle_targets``, the earlier oracle): a missed departure target priced at
  ``shortfall_weight`` per kWh, once per session; the voltage and profit terms as above.

Model (eq. 1-13 with the power flow linearised): per connected (port, step) a charging and a discharging power
within the charger limits; battery energy by recursion with the efficiency, within [min(e_min, e_arrival),
capacity]; per (bus, step) the EV net power x; voltages V = V0 + J (x - x0), with V0 and the sensitivities
J = d|V|/dp of this project's power flow at the operating point (`power_flow.voltage_sensitivities`; x0 = EV
powers of the previous pass); slack u >= 0.95 - V and u >= V - 1.05 per bus and step; a shortfall
s >= E* - e_departure per session. Minimise lambda_1 * sum u - profit + shortfall_weight * sum s. Each pass
re-linearises around the schedule the simulator actually produced; the schedule with the best simulated reward
is kept.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from cpo_agent.algorithms.progress import progress
from simulator.physics.branches import grid_sensitivities
from simulator.physics.env import ChargingEnv
from simulator.physics.feeders import Feeder
from simulator.physics.scenario import Scenario

from .oracle_lp import OracleConfig, quiet_highs, solve_lp


@dataclass
class OracleSchedule:
    """The best schedule the oracle found for one scenario."""

    power_kw: np.ndarray
    """Port powers [T, n_chargers] (positive charging) of the best pass."""
    solve_time_s: float
    """Wall time of the whole oracle for this scenario: sensitivities, LP solves and replays of every pass."""
    passes: int
    simulated_reward: float
    lp_reward: float = float("nan")
    """The LP's own value of the kept schedule's pass (the reward on the linearised power flow)."""


def _replay(feeder: Feeder, scenario: Scenario, power_kw: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Simulated total reward, the port powers the simulator applied and the voltages it saw."""
    env = ChargingEnv(feeder, n_chargers=scenario.n_chargers)
    env.reset([scenario])
    dense = scenario.dense_sessions()  # each EV's own limits (the fleet's for a homogeneous one)
    limits = np.where(power_kw >= 0, dense["max_charge_kw"], dense["max_discharge_kw"])
    actions = np.clip(np.divide(power_kw, limits, out=np.zeros_like(power_kw), where=limits > 0), -1, 1)
    applied, voltages, total = [], [], 0.0
    for t in range(scenario.n_steps):
        result = env.step(torch.as_tensor(actions[t][None]))
        applied.append(result.info["power_kw"][0].numpy())
        voltages.append(result.info["vm_pu"][0].numpy())
        total += float(result.reward[0])
    return total, np.stack(applied), np.stack(voltages)


def solve_scenario(
    feeder: Feeder, scenario: Scenario, config: OracleConfig | None = None, *, initial_kw: np.ndarray | None = None
) -> OracleSchedule:
    """Perfect-foresight schedule of one scenario: linearise the power flow, solve the LP, replay it in the
    simulator; repeat ``config.passes`` times and keep the best replayed reward. ``initial_kw`` (port powers
    [T, n_chargers], e.g. the perfect-forecast MPC's) is replayed first and is where the passes start, so the
    result is never worse than it."""
    config = config or OracleConfig()
    ev, dt = scenario.ev, scenario.step_minutes / 60
    dense = scenario.dense_sessions()
    present = dense["present"]
    pairs = np.argwhere(present)  # (t, port), row-major in t
    k_of = -np.ones(present.shape, dtype=np.int64)
    k_of[pairs[:, 0], pairs[:, 1]] = np.arange(len(pairs))
    steps_left = np.where(present, dense["departure"] - np.arange(scenario.n_steps)[:, None], 0)
    base_p = scenario.load_kw - scenario.pv_kw
    incidence = np.zeros((scenario.n_chargers, feeder.n_buses))
    incidence[np.arange(scenario.n_chargers), scenario.charger_bus] = 1
    best: OracleSchedule | None = None
    power = np.zeros(present.shape)
    started = time.perf_counter()
    if initial_kw is not None and config.objective == "reward":
        reward, applied, _ = _replay(feeder, scenario, initial_kw)
        best, power = OracleSchedule(applied, 0.0, 0, reward), applied
    for pass_index in range(config.passes):
        x0 = power @ incidence
        v0, jac, loading = grid_sensitivities(feeder, base_p + x0, scenario.load_kvar)
        solution, lp_reward = solve_lp(
            feeder, scenario, config, pairs, k_of, steps_left, v0, jac, x0, ev, dt, loading=loading
        )
        if config.objective == "targets" or best is None:
            candidates = [(1.0, solution)]
        else:
            candidates = [(a, best.power_kw + a * (solution - best.power_kw)) for a in config.step_sizes]
        improved = False
        for _, candidate in candidates:
            reward, applied, _ = _replay(feeder, scenario, candidate)
            if best is None or reward > best.simulated_reward:
                best = OracleSchedule(applied, 0.0, pass_index + 1, reward, lp_reward)
                improved = True
                break
        if config.objective == "reward" and not improved:
            assert best is not None
            best.lp_reward = lp_reward  # the LP's value linearised around the kept schedule
            break  # the line search found no better schedule: a (linearised) local optimum
        assert best is not None
        power = best.power_kw if config.objective == "reward" else applied
    assert best is not None
    best.solve_time_s = time.perf_counter() - started
    return best


class OraclePolicy:
    """Replays per-scenario oracle schedules; `plan` solves them when the evaluation starts a batch."""

    def __init__(
        self,
        feeder: Feeder,
        config: OracleConfig | None = None,
        *,
        warm_start: Callable[[Feeder, Scenario], np.ndarray] | None = None,
    ) -> None:
        self.feeder, self.config, self.warm_start = feeder, config or OracleConfig(), warm_start
        self.name = "oracle" if self.config.objective == "reward" else "oracle_targets"
        self.schedules: list[OracleSchedule] = []
        self.solve_times_s: list[float] = []
        self.lp_rewards: list[float] = []
        self.t = 0

    def plan(self, scenarios: Sequence[Scenario]) -> None:
        """Solve every scenario of the coming batch (the evaluation calls this before its first step)."""
        items = progress(scenarios, desc="oracle LP", unit="scenarios")
        self.schedules, self.solve_times_s = [], []
        for day in items:
            started = time.perf_counter()  # the warm start's MPC run counts as solve time
            initial = self.warm_start(self.feeder, day) if self.warm_start else None
            self.schedules.append(solve_scenario(self.feeder, day, self.config, initial_kw=initial))
            self.solve_times_s.append(time.perf_counter() - started)
        self.lp_rewards = [s.lp_reward for s in self.schedules]
        dense = [day.dense_sessions() for day in scenarios]  # each EV's own limits, per step and port
        self.max_charge_kw = np.stack([d["max_charge_kw"] for d in dense])
        self.max_discharge_kw = np.stack([d["max_discharge_kw"] for d in dense])
        self.t = 0

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """The planned powers of the current step as normalised actions."""
        powers = np.stack([s.power_kw[self.t] for s in self.schedules])
        limits = np.where(powers >= 0, self.max_charge_kw[:, self.t], self.max_discharge_kw[:, self.t])
        self.t += 1
        return torch.as_tensor(np.clip(powers / limits, -1, 1), dtype=observation.dtype)


__all__ = ["OracleConfig", "OraclePolicy", "OracleSchedule", "quiet_highs", "solve_scenario"]
