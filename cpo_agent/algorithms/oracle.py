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

import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import highspy
import numpy as np
import scipy.sparse as sp
import torch

from cpo_agent.algorithms.progress import progress
from simulator.physics.branches import LoadingSensitivities, grid_sensitivities
from simulator.physics.dynamics import RewardWeights
from simulator.physics.env import ChargingEnv
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters
from simulator.physics.scenario import Scenario


@dataclass(frozen=True)
class OracleConfig:
    """Weights and limits of the perfect-foresight LP."""

    objective: Literal["reward", "targets"] = "reward"
    """"reward": the scored reward; "targets": departure targets priced at ``shortfall_weight`` (module doc)."""
    weights: RewardWeights = field(default_factory=RewardWeights)
    """The reward the "reward" objective maximises (the evaluation's by default)."""
    voltage_weight: float = 5e4
    """"targets" only: EUR-equivalent per p.u. of voltage outside [0.95, 1.05] per bus and step (lambda_1)."""
    shortfall_weight: float = 1000.0
    """"targets" only: EUR-equivalent per kWh missing at departure."""
    voltage_margin_pu: float = 0.0
    """The LP's band is [0.95 + margin, 1.05 - margin], against the linearisation error."""
    loading_margin_pct: float = 1.0
    """A rated grid's branches are planned to 100 % - margin of their ratings, against the linearisation error:
    without it the optimum sits on the rating and the replay overloads by a hair at many steps (each costing
    lambda_4). Unused on the paper's unrated feeders."""
    passes: int = 6
    """Linearise-solve-replay passes (at most: the "reward" line search stops when nothing improves)."""
    step_sizes: tuple[float, ...] = (1.0, 0.5, 0.25)
    """"reward" only: line search from the best schedule towards each pass's solution; the first that improves
    the replayed reward is kept."""
    time_limit_s: float = 120.0
    """HiGHS time limit per solve."""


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
        solution, lp_reward = _solve_lp(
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


def _solve_lp(
    feeder: Feeder,
    scenario: Scenario,
    config: OracleConfig,
    pairs: np.ndarray,
    k_of: np.ndarray,
    steps_left: np.ndarray,
    v0: np.ndarray,
    jac: np.ndarray,
    x0: np.ndarray,
    ev: EVParameters,
    dt: float,
    loading: LoadingSensitivities | None = None,
) -> tuple[np.ndarray, float]:
    """Port powers [T, n_chargers] of the LP's optimum and the LP's reward (minus its objective). ``loading``
    (a rated grid's branch loadings and sensitivities at the same operating points) adds the thermal term: an
    overload slack o >= (L0 + S (x - x0)) / 100 - (1 - margin) per branch end and step, priced at -lambda_4
    (the margin: ``config.loading_margin_pct``)."""
    steps, n_buses = v0.shape
    n_pairs = len(pairs)
    buses = np.arange(1, n_buses)
    # Column blocks: charge c, discharge d, energy e (per pair); bus power x, slack u (per bus, step); shortfall s.
    c0, d0, e0 = 0, n_pairs, 2 * n_pairs
    x_block = 3 * n_pairs
    u_block = x_block + steps * len(buses)
    s_block = u_block + steps * len(buses)
    sessions = scenario.sessions()
    t_of, port_of = pairs[:, 0], pairs[:, 1]
    w = config.weights
    if config.objective == "reward":  # one shortfall slack per pair within epsilon of departure (the reward's psi)
        near = np.flatnonzero(steps_left[t_of, port_of] < w.departure_window_steps)
        n_short = near.size
    else:  # one per session, at its last connected step
        n_short = len(sessions)
    o_block = s_block + n_short
    thermal_rows = _thermal_candidates(loading, scenario, w) if loading is not None and w.thermal != 0 else None
    n_cols = o_block + (0 if thermal_rows is None else len(thermal_rows[0]))

    def x_col(t: np.ndarray | int, b: np.ndarray | int) -> np.ndarray | int:
        return x_block + np.asarray(t) * len(buses) + (np.asarray(b) - 1)

    def u_col(t: np.ndarray | int, b: np.ndarray | int) -> np.ndarray | int:
        return u_block + np.asarray(t) * len(buses) + (np.asarray(b) - 1)

    arrival_energy = np.zeros(n_pairs)
    lower_energy = np.zeros(n_pairs)
    previous = -np.ones(n_pairs, dtype=np.int64)
    # Each pair's EV: its battery and limits (all the fleet's in a homogeneous scenario).
    capacity = np.full(n_pairs, ev.capacity_kwh)
    max_charge, max_discharge = np.full(n_pairs, ev.max_charge_kw), np.full(n_pairs, ev.max_discharge_kw)
    for s in sessions:
        ks = k_of[s.arrival_step : s.departure_step, s.charger]
        previous[ks[1:]] = ks[:-1]
        arrival_energy[ks[0]] = s.arrival_energy_kwh
        lower_energy[ks] = min(ev.min_energy_kwh, s.arrival_energy_kwh)
        capacity[ks] = s.capacity_kwh if s.capacity_kwh is not None else ev.capacity_kwh
        max_charge[ks] = s.max_charge_kw if s.max_charge_kw is not None else ev.max_charge_kw
        max_discharge[ks] = s.max_discharge_kw if s.max_discharge_kw is not None else ev.max_discharge_kw

    price_ch = scenario.price_charge_eur_mwh / 1000
    price_dis = scenario.price_discharge_eur_mwh / 1000
    cost = np.zeros(n_cols)
    cost[c0 : c0 + n_pairs] = dt * price_ch[t_of]
    cost[d0 : d0 + n_pairs] = -dt * price_dis[t_of]
    if config.objective == "reward":
        cost[u_block:s_block] = -w.voltage
        cost[s_block:o_block] = -w.user
        cost[o_block:] = -w.thermal
        cost[:u_block] *= w.profit
    else:
        cost[u_block:s_block] = config.voltage_weight
        cost[s_block:] = config.shortfall_weight
    lower = np.zeros(n_cols)
    upper = np.full(n_cols, highspy.kHighsInf)
    upper[c0 : c0 + n_pairs] = max_charge
    upper[d0 : d0 + n_pairs] = max_discharge
    lower[e0 : e0 + n_pairs] = lower_energy
    upper[e0 : e0 + n_pairs] = capacity
    lower[x_block:u_block] = -highspy.kHighsInf

    rows, cols, vals, row_lo, row_hi = [], [], [], [], []
    row = 0
    # Energy recursion: e_k - e_prev - dt (eta c_k - d_k / eta) = e_arrival (first step) or 0.
    k = np.arange(n_pairs)
    has_prev = previous >= 0
    rows += [k, k[has_prev], k, k]
    cols += [e0 + k, e0 + previous[has_prev], c0 + k, d0 + k]
    vals += [
        np.ones(n_pairs),
        -np.ones(has_prev.sum()),
        np.full(n_pairs, -dt * ev.efficiency),
        np.full(n_pairs, dt / ev.efficiency),
    ]
    row_lo.append(arrival_energy)
    row_hi.append(arrival_energy)
    row += n_pairs
    # Bus power: x_{t,b} - sum_{ports at b} (c - d) = 0.
    grid_rows = row + (t_of * len(buses) + scenario.charger_bus[port_of] - 1)
    all_t, all_b = np.meshgrid(np.arange(steps), buses, indexing="ij")
    bus_rows = row + np.arange(steps * len(buses))
    rows += [bus_rows, grid_rows, grid_rows]
    cols += [np.asarray(x_col(all_t.ravel(), all_b.ravel())), c0 + k, d0 + k]
    vals += [np.ones(bus_rows.size), -np.ones(n_pairs), np.ones(n_pairs)]
    row_lo.append(np.zeros(bus_rows.size))
    row_hi.append(np.zeros(bus_rows.size))
    row += bus_rows.size
    # Voltages: u + J x >= 0.95 - (V0 - J x0) and u - J x >= (V0 - J x0) - 1.05, per non-slack bus and step.
    sens = jac[:, 1:, 1:]  # [T, n, b]
    affine = v0[:, 1:] - np.einsum("tnb,tb->tn", sens, x0[:, 1:])
    tt, nn, bb = np.meshgrid(np.arange(steps), buses, buses, indexing="ij")
    v_low, v_high = w.v_min + config.voltage_margin_pu, w.v_max - config.voltage_margin_pu
    for sign, bound in ((1.0, lambda a: v_low - a), (-1.0, lambda a: a - v_high)):
        v_rows = row + (tt * len(buses) + nn - 1)
        rows += [row + np.arange(steps * len(buses)), v_rows.ravel()]
        cols += [np.asarray(u_col(all_t.ravel(), all_b.ravel())), np.asarray(x_col(tt.ravel(), bb.ravel()))]
        vals += [np.ones(steps * len(buses)), sign * sens.ravel()]
        row_lo.append(bound(affine).ravel())
        row_hi.append(np.full(steps * len(buses), highspy.kHighsInf))
        row += steps * len(buses)
    if config.objective == "reward":
        # SoC shortfall of each pair near departure: s_k + e_k / capacity >= SoC*.
        target = ev.desired_energy_kwh / ev.capacity_kwh if w.soc_target is None else w.soc_target
        j = np.arange(n_short)
        rows += [row + j, row + j]
        cols += [s_block + j, e0 + near]
        vals += [np.ones(n_short), 1.0 / capacity[near]]
        row_lo.append(np.full(n_short, target))
    else:
        # Departure shortfall: s_j + e_last >= E*.
        last = np.array([k_of[s.departure_step - 1, s.charger] for s in sessions], dtype=np.int64)
        j = np.arange(n_short)
        rows += [row + j, row + j]
        cols += [s_block + j, e0 + last]
        vals += [np.ones(n_short), np.ones(n_short)]
        row_lo.append(ev.desired_energy_kwh / ev.capacity_kwh * capacity[last])  # the same share of each battery
    row_hi.append(np.full(n_short, highspy.kHighsInf))
    row += n_short
    if thermal_rows is not None and loading is not None:
        # Overload: o_j - S_j x / 100 >= (L0_j - S_j x0) / 100 - 1 for each kept (step, branch end) j.
        t_rows, ends = thermal_rows
        ev_buses = np.unique(scenario.charger_bus)
        sens = loading.d_loading_d_p[t_rows, ends][:, ev_buses]  # [J, EV buses]
        affine = loading.loading_percent[t_rows, ends] - np.einsum("jb,jb->j", sens, x0[t_rows][:, ev_buses])
        j = np.arange(len(t_rows))
        jj, bb = np.meshgrid(j, ev_buses, indexing="ij")
        rows += [row + j, row + jj.ravel()]
        cols += [o_block + j, np.asarray(x_col(t_rows[jj.ravel()], bb.ravel()))]
        vals += [np.ones(j.size), -sens.ravel() / 100.0]
        row_lo.append(affine / 100.0 - (1.0 - config.loading_margin_pct / 100.0))
        row_hi.append(np.full(j.size, highspy.kHighsInf))
        row += j.size

    matrix = sp.csc_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(row, n_cols))
    lp = highspy.HighsLp()
    lp.num_col_, lp.num_row_ = n_cols, row
    lp.col_cost_, lp.col_lower_, lp.col_upper_ = cost, lower, upper
    lp.row_lower_, lp.row_upper_ = np.concatenate(row_lo), np.concatenate(row_hi)
    lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = matrix.indptr, matrix.indices, matrix.data
    solver = quiet_highs()
    solver.setOptionValue("time_limit", config.time_limit_s)
    solver.passModel(lp)
    solver.run()
    status = solver.getModelStatus()
    if status not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kTimeLimit):
        raise RuntimeError(f"HiGHS could not solve the oracle LP: {solver.modelStatusToString(status)}")
    values = np.asarray(solver.getSolution().col_value)
    power = np.zeros((steps, scenario.n_chargers))
    power[t_of, port_of] = values[c0 : c0 + n_pairs] - values[d0 : d0 + n_pairs]
    return power, -float(solver.getInfo().objective_function_value)


def _thermal_candidates(
    loading: LoadingSensitivities, scenario: Scenario, weights: RewardWeights
) -> tuple[np.ndarray, np.ndarray] | None:
    """The (step, branch end) pairs that could overload: those whose linearised loading, with every bus's EV
    power moved by the most its chargers can move it (full discharge to full charge), reaches 100 %; the others
    need no row. None when there is none."""
    if not np.any(loading.loading_percent > 0):
        return None
    ev_buses, per_bus = np.unique(scenario.charger_bus, return_counts=True)
    swing_kw = per_bus * (scenario.ev.max_charge_kw + scenario.ev.max_discharge_kw)
    reach = loading.loading_percent + np.abs(loading.d_loading_d_p[:, :, ev_buses]) @ swing_kw
    t_rows, ends = np.nonzero(reach >= 90.0)  # 90: room for any planning margin below the rating
    return (t_rows, ends) if t_rows.size else None


_banner_shown = False


def quiet_highs() -> highspy.Highs:
    """A HiGHS solver with its log off. HiGHS prints its banner from C++ to the process's stdout when the first
    solver of a process is built, before any option can be set: that one construction runs with file
    descriptor 1 pointed at /dev/null, so an oracle or MPC run prints only its own output."""
    global _banner_shown
    if _banner_shown:
        solver = highspy.Highs()
    else:
        sys.stdout.flush()
        saved = os.dup(1)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
                solver = highspy.Highs()
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        _banner_shown = True
    solver.setOptionValue("output_flag", False)
    return solver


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
