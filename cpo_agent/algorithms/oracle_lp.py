"""The perfect-foresight planner's linear programme (the model of `cpo_agent.algorithms.oracle`'s module doc):
its configuration, its column and row blocks, and HiGHS. The oracle iterates it over whole scenarios, the MPC
over its rolling window (`cpo_agent.algorithms.mpc`)."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import highspy
import numpy as np
import scipy.sparse as sp

from simulator.physics.branches import LoadingSensitivities
from simulator.physics.dynamics import RewardWeights
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters, Session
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


def solve_lp(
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
    site_kw: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, float]:
    """Port powers [T, n_chargers] of the LP's optimum and the LP's reward (minus its objective). ``loading``
    (a rated grid's branch loadings and sensitivities at the same operating points) adds the thermal term: an
    overload slack o >= (L0 + S (x - x0)) / 100 - (1 - margin) per branch end and step, priced at -lambda_4
    (the margin: ``config.loading_margin_pct``). ``site_kw`` (a DSO's import and export limit per step [T], inf:
    none) adds a row per step on the site's total, -export <= Σ_b x_t,b <= import. The rows, in order: energy
    recursion, bus powers, voltages (low, high), SoC or departure shortfall, overloads, the site's limits."""
    steps, n_buses = v0.shape
    sessions = scenario.sessions()
    t_of, port_of = pairs[:, 0], pairs[:, 1]
    w = config.weights
    near = None
    if config.objective == "reward":  # one shortfall slack per pair within epsilon of departure (the reward's psi)
        near = np.flatnonzero(steps_left[t_of, port_of] < w.departure_window_steps)
    n_short = near.size if near is not None else len(sessions)  # else one per session, at its last step
    thermal_rows = _thermal_candidates(loading, scenario, w) if loading is not None and w.thermal != 0 else None
    n_thermal = 0 if thermal_rows is None else len(thermal_rows[0])
    columns = _Columns(n_pairs=len(pairs), steps=steps, n_buses=n_buses, n_short=n_short, n_thermal=n_thermal)
    evs = _PairEvs.of(sessions, k_of, len(pairs), ev)
    cost, lower, upper = _objective_and_bounds(columns, scenario, config, t_of, evs, dt)
    lp = _Rows()
    _energy_rows(lp, columns, evs, ev, dt)
    _bus_rows(lp, columns, scenario, t_of, port_of)
    _voltage_rows(lp, columns, v0, jac, x0, config)
    if near is not None:
        # SoC shortfall of each pair near departure: s_k + e_k / capacity >= SoC*.
        target = ev.desired_energy_kwh / ev.capacity_kwh if w.soc_target is None else w.soc_target
        j = np.arange(n_short)
        lp.add(n_short, [j, j], [columns.s_block + j, columns.e0 + near], [np.ones(n_short), 1.0 / evs.capacity[near]],
               np.full(n_short, target))  # fmt: skip
    else:
        # Departure shortfall: s_j + e_last >= E*, the same share of each battery.
        last = np.array([k_of[s.departure_step - 1, s.charger] for s in sessions], dtype=np.int64)
        j = np.arange(n_short)
        lp.add(n_short, [j, j], [columns.s_block + j, columns.e0 + last], [np.ones(n_short), np.ones(n_short)],
               ev.desired_energy_kwh / ev.capacity_kwh * evs.capacity[last])  # fmt: skip
    if thermal_rows is not None and loading is not None:
        _thermal_rows(lp, columns, loading, thermal_rows, scenario, x0, config)
    if site_kw is not None:
        _site_rows(lp, columns, *site_kw)
    values, objective = _highs(lp, columns, cost, lower, upper, config)
    power = np.zeros((steps, scenario.n_chargers))
    power[t_of, port_of] = values[columns.c0 : columns.c0 + columns.n_pairs] - values[columns.d0 : columns.e0]
    return power, -objective


@dataclass(frozen=True)
class _Columns:
    """The LP's column blocks: charge c, discharge d, energy e (per pair); bus power x, voltage slack u (per
    non-slack bus and step); shortfall s; overload o."""

    n_pairs: int
    steps: int
    n_buses: int
    n_short: int
    n_thermal: int

    @property
    def per_step(self) -> int:
        return self.n_buses - 1

    c0 = 0

    @property
    def d0(self) -> int:
        return self.n_pairs

    @property
    def e0(self) -> int:
        return 2 * self.n_pairs

    @property
    def x_block(self) -> int:
        return 3 * self.n_pairs

    @property
    def u_block(self) -> int:
        return self.x_block + self.steps * self.per_step

    @property
    def s_block(self) -> int:
        return self.u_block + self.steps * self.per_step

    @property
    def o_block(self) -> int:
        return self.s_block + self.n_short

    @property
    def n_cols(self) -> int:
        return self.o_block + self.n_thermal

    def x(self, t: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self.x_block + np.asarray(t) * self.per_step + (np.asarray(b) - 1)

    def u(self, t: np.ndarray, b: np.ndarray) -> np.ndarray:
        return self.u_block + np.asarray(t) * self.per_step + (np.asarray(b) - 1)


@dataclass(frozen=True)
class _PairEvs:
    """Per (step, port) pair: the EV's arrival energy (at its first pair), lowest allowed energy, previous pair
    (-1 at arrival), battery and limits (the fleet's in a homogeneous scenario)."""

    arrival_energy: np.ndarray
    lower_energy: np.ndarray
    previous: np.ndarray
    capacity: np.ndarray
    max_charge: np.ndarray
    max_discharge: np.ndarray

    @classmethod
    def of(cls, sessions: Sequence[Session], k_of: np.ndarray, n_pairs: int, ev: EVParameters) -> _PairEvs:
        arrival_energy, lower_energy = np.zeros(n_pairs), np.zeros(n_pairs)
        previous = -np.ones(n_pairs, dtype=np.int64)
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
        return cls(arrival_energy, lower_energy, previous, capacity, max_charge, max_discharge)


class _Rows:
    """The constraint matrix in triplets, one block of rows at a time."""

    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []
        self.cols: list[np.ndarray] = []
        self.vals: list[np.ndarray] = []
        self.lower: list[np.ndarray] = []
        self.upper: list[np.ndarray] = []
        self.count = 0

    def add(
        self, size: int, rows: list[np.ndarray], cols: list[np.ndarray], vals: list[np.ndarray], lower: np.ndarray,
        upper: np.ndarray | None = None,
    ) -> None:  # fmt: skip
        """``size`` rows; ``rows`` counted from the block's first; ``upper`` None: unbounded above."""
        self.rows += [self.count + np.asarray(r) for r in rows]
        self.cols += [np.asarray(c) for c in cols]
        self.vals += vals
        self.lower.append(np.asarray(lower, dtype=float))
        self.upper.append(np.full(size, highspy.kHighsInf) if upper is None else upper)
        self.count += size


def _objective_and_bounds(
    columns: _Columns, scenario: Scenario, config: OracleConfig, t_of: np.ndarray, evs: _PairEvs, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The LP's cost (the paper's reward terms, or the planner's weights) and column bounds."""
    w, n_pairs = config.weights, columns.n_pairs
    c0, d0, e0 = columns.c0, columns.d0, columns.e0
    cost = np.zeros(columns.n_cols)
    price_ch = scenario.price_charge_eur_mwh / 1000
    price_dis = scenario.price_discharge_eur_mwh / 1000
    cost[c0 : c0 + n_pairs] = dt * price_ch[t_of]
    cost[d0 : d0 + n_pairs] = -dt * price_dis[t_of]
    if config.objective == "reward":
        cost[columns.u_block : columns.s_block] = -w.voltage
        cost[columns.s_block : columns.o_block] = -w.user
        cost[columns.o_block :] = -w.thermal
        cost[: columns.u_block] *= w.profit
    else:
        cost[columns.u_block : columns.s_block] = config.voltage_weight
        cost[columns.s_block :] = config.shortfall_weight
    lower = np.zeros(columns.n_cols)
    upper = np.full(columns.n_cols, highspy.kHighsInf)
    upper[c0 : c0 + n_pairs] = evs.max_charge
    upper[d0 : d0 + n_pairs] = evs.max_discharge
    lower[e0 : e0 + n_pairs] = evs.lower_energy
    upper[e0 : e0 + n_pairs] = evs.capacity
    lower[columns.x_block : columns.u_block] = -highspy.kHighsInf
    return cost, lower, upper


def _energy_rows(lp: _Rows, columns: _Columns, evs: _PairEvs, ev: EVParameters, dt: float) -> None:
    """Energy recursion: e_k - e_prev - dt (eta c_k - d_k / eta) = e_arrival (first step) or 0."""
    n, k = columns.n_pairs, np.arange(columns.n_pairs)
    has_prev = evs.previous >= 0
    cols = [columns.e0 + k, columns.e0 + evs.previous[has_prev], columns.c0 + k, columns.d0 + k]
    vals = [np.ones(n), -np.ones(has_prev.sum()), np.full(n, -dt * ev.efficiency), np.full(n, dt / ev.efficiency)]
    lp.add(n, [k, k[has_prev], k, k], cols, vals, evs.arrival_energy, evs.arrival_energy)


def _bus_rows(lp: _Rows, columns: _Columns, scenario: Scenario, t_of: np.ndarray, port_of: np.ndarray) -> None:
    """Bus power: x_{t,b} - sum_{ports at b} (c - d) = 0."""
    n, k, buses = columns.n_pairs, np.arange(columns.n_pairs), np.arange(1, columns.n_buses)
    size = columns.steps * columns.per_step
    grid_rows = t_of * columns.per_step + scenario.charger_bus[port_of] - 1
    all_t, all_b = np.meshgrid(np.arange(columns.steps), buses, indexing="ij")
    lp.add(size, [np.arange(size), grid_rows, grid_rows], [columns.x(all_t.ravel(), all_b.ravel()), columns.c0 + k,
           columns.d0 + k], [np.ones(size), -np.ones(n), np.ones(n)], np.zeros(size), np.zeros(size))  # fmt: skip


def _voltage_rows(
    lp: _Rows, columns: _Columns, v0: np.ndarray, jac: np.ndarray, x0: np.ndarray, config: OracleConfig
) -> None:
    """Voltages: u + J x >= 0.95 - (V0 - J x0) and u - J x >= (V0 - J x0) - 1.05, per non-slack bus and step."""
    steps, buses, w = columns.steps, np.arange(1, columns.n_buses), config.weights
    size = steps * columns.per_step
    sens = jac[:, 1:, 1:]  # [T, n, b]
    affine = v0[:, 1:] - np.einsum("tnb,tb->tn", sens, x0[:, 1:])
    tt, nn, bb = np.meshgrid(np.arange(steps), buses, buses, indexing="ij")
    all_t, all_b = np.meshgrid(np.arange(steps), buses, indexing="ij")
    v_low, v_high = w.v_min + config.voltage_margin_pu, w.v_max - config.voltage_margin_pu
    for sign, bound in ((1.0, v_low - affine), (-1.0, affine - v_high)):
        v_rows = (tt * columns.per_step + nn - 1).ravel()
        lp.add(size, [np.arange(size), v_rows], [columns.u(all_t.ravel(), all_b.ravel()), columns.x(tt.ravel(),
               bb.ravel())], [np.ones(size), sign * sens.ravel()], bound.ravel())  # fmt: skip


def _thermal_rows(
    lp: _Rows, columns: _Columns, loading: LoadingSensitivities, thermal_rows: tuple[np.ndarray, np.ndarray],
    scenario: Scenario, x0: np.ndarray, config: OracleConfig,
) -> None:  # fmt: skip
    """Overload: o_j - S_j x / 100 >= (L0_j - S_j x0) / 100 - 1 for each kept (step, branch end) j."""
    t_rows, ends = thermal_rows
    ev_buses = np.unique(scenario.charger_bus)
    sens = loading.d_loading_d_p[t_rows, ends][:, ev_buses]  # [J, EV buses]
    affine = loading.loading_percent[t_rows, ends] - np.einsum("jb,jb->j", sens, x0[t_rows][:, ev_buses])
    j = np.arange(len(t_rows))
    jj, bb = np.meshgrid(j, ev_buses, indexing="ij")
    floor = affine / 100.0 - (1.0 - config.loading_margin_pct / 100.0)
    cols = [columns.o_block + j, columns.x(t_rows[jj.ravel()], bb.ravel())]
    lp.add(j.size, [j, jj.ravel()], cols, [np.ones(j.size), -sens.ravel() / 100.0], floor)


def _site_rows(lp: _Rows, columns: _Columns, import_kw: np.ndarray, export_kw: np.ndarray) -> None:
    """A DSO's limit on the site's net import: -export_t <= Σ_b x_{t,b} <= import_t per step (inf: no limit)."""
    buses = np.arange(1, columns.n_buses)
    tt, bb = np.meshgrid(np.arange(columns.steps), buses, indexing="ij")
    lower = np.where(np.isfinite(export_kw), -export_kw, -highspy.kHighsInf)
    upper = np.where(np.isfinite(import_kw), import_kw, highspy.kHighsInf)
    lp.add(columns.steps, [tt.ravel()], [columns.x(tt.ravel(), bb.ravel())], [np.ones(tt.size)], lower, upper)


def _highs(
    lp: _Rows, columns: _Columns, cost: np.ndarray, lower: np.ndarray, upper: np.ndarray, config: OracleConfig
) -> tuple[np.ndarray, float]:
    """HiGHS on the LP: the optimal (or time-limited) columns and objective."""
    shape = (lp.count, columns.n_cols)
    matrix = sp.csc_matrix((np.concatenate(lp.vals), (np.concatenate(lp.rows), np.concatenate(lp.cols))), shape=shape)
    model = highspy.HighsLp()
    model.num_col_, model.num_row_ = columns.n_cols, lp.count
    model.col_cost_, model.col_lower_, model.col_upper_ = cost, lower, upper
    model.row_lower_, model.row_upper_ = np.concatenate(lp.lower), np.concatenate(lp.upper)
    model.a_matrix_.format_ = highspy.MatrixFormat.kColwise
    model.a_matrix_.start_, model.a_matrix_.index_, model.a_matrix_.value_ = matrix.indptr, matrix.indices, matrix.data
    solver = quiet_highs()
    solver.setOptionValue("time_limit", config.time_limit_s)
    solver.passModel(model)
    solver.run()
    status = solver.getModelStatus()
    if status not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kTimeLimit):
        raise RuntimeError(f"HiGHS could not solve the oracle LP: {solver.modelStatusToString(status)}")
    return np.asarray(solver.getSolution().col_value), float(solver.getInfo().objective_function_value)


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
    """A HiGHS solver with its log off, on one thread. HiGHS prints its banner from C++ to the process's stdout
    when the first solver of a process is built, before any option can be set: that one construction runs with
    file descriptor 1 pointed at /dev/null, so an oracle or MPC run prints only its own output."""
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
    # One thread: HiGHS's worker threads wait spinning after a solve and took the deciding thread's cores (on two
    # cores the shield's p99 per decision was 4.6-5.5 ms with them, 3.1-3.7 ms without; the oracle's day the same,
    # the MPC's step 26 -> 28-30 ms at p50: the "one thread" its decision time is compared at). HiGHS reads it
    # when a process's first solver runs, so every solver here asks for the same.
    solver.setOptionValue("threads", 1)
    return solver


__all__ = ["OracleConfig", "quiet_highs", "solve_lp"]
