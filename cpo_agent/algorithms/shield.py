"""A voltage shield at inference: the policy's setpoints projected onto the 0.95–1.05 p.u. band (and, on a grid with
rated branches, every branch's loading onto <= 100 %), linearised at the step's operating point.

Each step, for each scenario of the batch: the exact power flow of the proposed setpoints; if a bus is out of the
band, the smallest weighted change of the setpoints that removes the predicted violation (or as much of it as the
chargers can) within every charger, battery and EV limit, one LP in HiGHS on the implicit voltage sensitivities
(`simulator.physics.power_flow.voltage_sensitivities`, p.u. per kW of load at each bus); then the exact power flow of
the projected setpoints, and while some violation is left another LP from the voltages there (the sensitivities
of the first point kept: a chord step; at most ``iterations`` LPs). The result
is kept only where the exact violation went down: the shield never makes a step worse than the policy's own.

The LP: minimise ``violation_weight`` × (slack below 0.95 + above 1.05, summed over buses) + Σ |Δp_i| / rating_i,
subject to |V| + S Δp within the band up to the slacks and p_i + Δp_i within [−reserve_i, headroom_i] (the
clipping of `ChargingPhysics.apply_setpoints`). Only ports with an EV move.

Given the DSO's forecast (``forecasts``, per row), each kW the LP moves at a bus also costs ``lookahead`` × the
violation that energy would remove at the coming step where it helps most, times how scarce the EVs' energy is
(`cpo_agent.algorithms.lookahead`): a correction does not drain the batteries early in a long trough that they
would support better at its deepest. Without a forecast the step is corrected alone.

On a rated grid (`simulator.physics.branches`) the LP also has a row per branch end loaded within ``watch_pct``
of 100 %: L + S_L Δp - over <= 100 % (S_L the loading sensitivities,
`simulator.physics.branches.loading_sensitivities`), the overload slack priced in proportion to the reward's
lambda_4 / lambda_1; what the shield reduces, and checks by the exact power flow, is then the voltage violation
plus lambda_4 / lambda_1 times the overload (the reward's two grid terms in one unit).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import highspy
import numpy as np
import torch
from scipy import sparse

from simulator.physics.branches import branch_flows, grid_sensitivities
from simulator.physics.dynamics import ChargingPhysics, Exogenous
from simulator.physics.forecast import Forecast

from .lookahead import DEFAULT_LOOKAHEAD, MAX_LOOKAHEAD, energy_at_buses, later_value_pu_per_kw, net_load_changes_kw
from .oracle_lp import quiet_highs
from .site_limit import SiteLimit, cap_site_kw

__all__ = ["DEFAULT_LOOKAHEAD", "ShieldStats", "VoltageShield", "violation_pu"]


def _with_site_row(
    a: sparse.csc_matrix, row_lower: np.ndarray, row_upper: np.ndarray, site: SiteLimit, total_kw: float, n: int,
    m: int,
) -> tuple[sparse.csc_matrix, np.ndarray, np.ndarray]:  # fmt: skip
    """The LP with the DSO's limit as one more row: -export <= Σ power + Σ (up − down) <= import."""
    ones = sparse.csc_matrix(np.concatenate([np.ones(n), -np.ones(n), np.zeros(m)])[None, :])
    low = -np.inf if site.export_kw is None else -site.export_kw - total_kw
    high = np.inf if site.import_kw is None else site.import_kw - total_kw
    return sparse.vstack([a, ones], format="csc"), np.append(row_lower, low), np.append(row_upper, high)


def violation_pu(vm_pu: np.ndarray, low: float = 0.95, high: float = 1.05) -> np.ndarray:
    """Sum over buses of the voltage outside the band [p.u.], per row (the reward's violation term)."""
    return (np.maximum(low - vm_pu, 0.0) + np.maximum(vm_pu - high, 0.0)).sum(axis=-1)


@dataclass
class ShieldStats:
    """What the shield did so far (what /metrics and the evaluation report)."""

    steps: int = 0
    """Scenario-steps seen."""
    activations: int = 0
    """Scenario-steps whose setpoints it changed."""
    removed_violation_pu: float = 0.0
    """Exact violation of the policy's setpoints minus that of the shielded ones, summed [p.u.]."""
    moved_kw: float = 0.0
    """Sum of |setpoint change| [kW]."""
    lp_solves: int = 0
    last: dict[str, float] = field(default_factory=dict)


class VoltageShield:
    """Projects setpoints onto the voltage band; `project` is the whole interface."""

    def __init__(
        self,
        physics: ChargingPhysics,
        *,
        iterations: int = 3,
        violation_weight: float = 1e4,
        margin_pu: float = 1e-4,
        watch_pu: float = 0.01,
        watch_pct: float = 5.0,
        margin_pct: float = 0.01,
        lookahead: float = DEFAULT_LOOKAHEAD,
        stats: ShieldStats | None = None,
    ) -> None:
        """``stats``: counts to add to (several environments' shields can share one). ``lookahead``: the weight
        of what the moved energy is worth later by the forecast (0: each step alone; `DEFAULT_LOOKAHEAD`)."""
        if not 0.0 <= lookahead <= MAX_LOOKAHEAD:  # NaN fails too; an infinite weight made the LP's cost NaN
            raise ValueError(f"the shield's look-ahead weight must be within [0, {MAX_LOOKAHEAD:g}], got {lookahead}")
        self.physics, self.iterations, self.lookahead = physics, iterations, lookahead
        self.violation_weight, self.margin_pu, self.watch_pu = violation_weight, margin_pu, watch_pu
        self.watch_pct, self.margin_pct = watch_pct, margin_pct
        weights = physics.weights
        self.low, self.high = float(weights.v_min), float(weights.v_max)
        self.thermal = physics.feeder.rated and weights.thermal != 0.0
        self.overload_ratio = weights.thermal / weights.voltage if self.thermal else 0.0
        """p.u. of voltage violation per unit of overload: the reward's lambda_4 / lambda_1."""
        self.stats = stats if stats is not None else ShieldStats()
        self.last_vm_pu: np.ndarray | None = None
        """|V| [batch, n_buses] by the exact power flow of the setpoints `project` returned last (what a caller
        records as the decision's predicted voltages without solving again)."""
        self._solver: highspy.Highs | None = None

    def _limits(self, energy: torch.Tensor, exo: Exogenous) -> tuple[np.ndarray, np.ndarray]:
        """[-reserve, headroom] per port [kW] (0 where no EV), the environment's own clipping."""
        big = torch.full_like(energy, 1e9)
        high, _ = self.physics.apply_setpoints(energy, big, exo)
        low, _ = self.physics.apply_setpoints(energy, -big, exo)
        return low.numpy(), high.numpy()

    def _exact(self, power_kw: np.ndarray, exo: Exogenous) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """|V| [batch, n_buses], the loading of each branch end [batch, 2 n_branches] (empty on an unrated feeder)
        and the badness the shield reduces: the voltage violation plus the weighted overload [batch]."""
        flow = self.physics.voltages(torch.as_tensor(power_kw, dtype=torch.float64), exo)
        vm = flow.vm_pu.numpy()
        badness = violation_pu(vm, self.low, self.high)
        if not self.thermal:
            return vm, np.zeros((len(vm), 0)), badness
        flows = branch_flows(self.physics.feeder, flow.v_pu)
        overload = np.maximum(flows.loading_percent.numpy() / 100.0 - 1.0, 0.0).sum(axis=1)
        return vm, flows.loading_ends_percent.numpy(), badness + self.overload_ratio * overload

    def checked(self, vm_pu: np.ndarray) -> np.ndarray:
        """Count steps whose setpoints' exact |V| [batch, n_buses] the shield has seen (`project`'s first power flow,
        or a caller's that found them in the band: `cpo_agent.service.decision.floored_in_band`); its copy, which
        `last_vm_pu` holds."""
        self.stats.steps += len(vm_pu)
        self.last_vm_pu = vm_pu.copy()
        return self.last_vm_pu

    def project(
        self, energy: torch.Tensor, power_kw: torch.Tensor, exo: Exogenous,
        site_limits: Sequence[SiteLimit | None] | None = None,
        forecasts: Sequence[Forecast | None] | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """The shielded setpoints [batch, n_chargers] for setpoints already within the limits (as
        `ChargingPhysics.apply_setpoints` returns them). ``site_limits`` (per row): a DSO's limit on the site's net
        import at its grid connection; the setpoints are first cut to it (`cpo_agent.algorithms.site_limit`), and the
        LP then moves power between buses within it (a row Σ p <= import, >= -export) to remove what violation is
        left: the site's total stays within the limit and the band is kept as well as the limit lets it.
        ``forecasts`` (per row): the DSO's forecast the policy was handed this step, for the look-ahead."""
        limits = list(site_limits) if site_limits is not None else [None] * power_kw.shape[0]
        proposed = power_kw.detach().numpy().astype(float)
        if any(limit is not None for limit in limits):
            proposed = np.stack([cap_site_kw(row, limit) for row, limit in zip(proposed, limits, strict=True)])
        capped = not np.array_equal(proposed, power_kw.detach().numpy())
        vm, _, before = self._exact(proposed, exo)
        last_vm_pu = self.checked(vm)
        out = proposed.copy()
        rows = np.flatnonzero(before > 0)
        if rows.size == 0:
            return torch.as_tensor(out, dtype=power_kw.dtype) if capped else power_kw
        low, high = self._limits(energy, exo)
        p_bus, q_bus = (x.detach().numpy() for x in self.physics.bus_injections(torch.as_tensor(proposed), exo))
        buses = np.asarray(self.physics.charger_bus)
        changes = net_load_changes_kw(forecasts) if forecasts is not None and self.lookahead > 0 else None
        for k in (int(r) for r in rows):
            current, current_violation = proposed[k].copy(), before[k]
            feeder = self.physics.feeder
            vm_k, jacobian, thermal = grid_sensitivities(feeder, p_bus[k : k + 1], q_bus[k : k + 1])
            vm_now = vm_k[0]
            thermal = thermal if self.thermal else None
            loading_now = None if thermal is None else thermal.loading_percent[0]
            later = None
            if changes is not None and (change := changes[k]) is not None:
                held = energy_at_buses(self.physics, energy, exo, k)
                more, less = later_value_pu_per_kw(vm_now, jacobian[0], change, held, low=self.low, high=self.high)
                later = (self.lookahead * more, self.lookahead * less)
            for _ in range(self.iterations):
                # The sensitivities of the policy's operating point, the voltages of the current one: a chord
                # step (the sensitivities change little over a step's EV power; the exact check guards it).
                solved = self._solve(
                    vm_now,
                    jacobian[0],
                    current,
                    low[k],
                    high[k],
                    buses,
                    loading=None if thermal is None or loading_now is None else (loading_now, thermal.d_loading_d_p[0]),
                    site=limits[k],
                    later=later,
                )
                if solved is None:
                    break
                step, planned = solved
                candidate = cap_site_kw(np.clip(current + step, low[k], high[k]), limits[k])
                exo_k = exo.row(k)
                candidate_vm, candidate_loading, candidate_badness = self._exact(candidate[None, :], exo_k)
                candidate_violation = float(candidate_badness[0])
                if candidate_violation >= current_violation - 1e-12:
                    break
                current, current_violation, vm_now = candidate, candidate_violation, candidate_vm[0]
                loading_now = candidate_loading[0] if self.thermal else None
                if current_violation <= 0 or (later is not None and current_violation <= planned + 1e-9):
                    break  # looking ahead, the LP leaves violation on purpose: stop once the step is what it planned
            if current_violation < before[k]:
                out[k], last_vm_pu[k] = current, vm_now
                self.stats.activations += 1
                self.stats.removed_violation_pu += float(before[k] - current_violation)
                self.stats.moved_kw += float(np.abs(current - proposed[k]).sum())
        return torch.as_tensor(out, dtype=power_kw.dtype)

    def _run(
        self, cost: np.ndarray, lower: np.ndarray, upper: np.ndarray, a: sparse.csc_matrix, row_lower: np.ndarray,
        row_upper: np.ndarray,
    ) -> np.ndarray | None:  # fmt: skip
        """The LP's optimal columns in HiGHS (one solver kept across steps), or None when it finds none."""
        lp = highspy.HighsLp()
        lp.num_col_, lp.num_row_ = cost.size, a.shape[0]
        lp.col_cost_, lp.col_lower_, lp.col_upper_ = cost, lower, upper
        lp.row_lower_ = np.where(np.isfinite(row_lower), row_lower, -highspy.kHighsInf)
        lp.row_upper_ = np.where(np.isfinite(row_upper), row_upper, highspy.kHighsInf)
        lp.a_matrix_.format_ = highspy.MatrixFormat.kColwise
        lp.a_matrix_.start_, lp.a_matrix_.index_, lp.a_matrix_.value_ = a.indptr, a.indices, a.data
        if self._solver is None:
            self._solver = quiet_highs()
            # A few hundred columns: HiGHS's presolve costs more than it saves (`benchmarks.shield --no-mpc` reruns:
            # p99 at 150 chargers 4.3-6.8 → 2.6-3.3 ms, the same setpoints).
            self._solver.setOptionValue("presolve", "off")
        solver = self._solver
        solver.clearModel()
        solver.passModel(lp)
        solver.run()
        self.stats.lp_solves += 1
        if solver.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            return None
        return np.asarray(solver.getSolution().col_value)

    def _solve(
        self,
        vm: np.ndarray,
        jacobian: np.ndarray,
        power: np.ndarray,
        low: np.ndarray,
        high: np.ndarray,
        buses: np.ndarray,
        loading: tuple[np.ndarray, np.ndarray] | None = None,
        site: SiteLimit | None = None,
        later: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, float] | None:
        """The LP's setpoint change for one scenario and the badness (violation and weighted overload [p.u.]) it
        leaves in its linearisation, or None when HiGHS finds none. Ports at one bus share their
        sensitivities, so the LP moves each bus's EV power (within the sum of its ports' ranges, at the cost of
        their mean rating) and the change is dealt out to the ports in proportion to the room each has left in
        that direction: the same optimum, with the feeder's bus count of columns instead of the fleet's. ``later``:
        per bus, what a kW more and a kW less costs later [p.u./kW] (the look-ahead), added to each move's cost."""
        movable = high - low > 1e-9
        if not movable.any():
            return None
        n_buses = jacobian.shape[0]
        up_room = np.bincount(buses, weights=np.where(movable, high - power, 0.0), minlength=n_buses)
        down_room = np.bincount(buses, weights=np.where(movable, power - low, 0.0), minlength=n_buses)
        ports = np.bincount(buses, weights=movable.astype(float), minlength=n_buses)
        rating = np.bincount(buses, weights=np.where(movable, np.maximum(high, -low), 0.0), minlength=n_buses)
        at = np.flatnonzero(ports > 0)
        rating = np.maximum(rating[at] / ports[at], 1e-3)
        # Rows: the buses below the band or within ``watch_pu`` of its floor get a lower row, those above or near
        # its ceiling an upper one (a bus near one edge is 0.08 p.u. from the other, beyond what a step's EV power
        # moves; if one does leave, the exact check sees it and the next LP has its row).
        lows = np.flatnonzero(vm < self.low + self.watch_pu)
        highs = np.flatnonzero(vm > self.high - self.watch_pu)
        # Branch ends loaded within watch_pct of their rating, in per unit of it: upper rows like the buses'.
        ends = np.zeros(0, dtype=np.int64) if loading is None else np.flatnonzero(loading[0] >= 100.0 - self.watch_pct)
        n, n_low, n_high = at.size, lows.size, highs.size
        level = np.concatenate([vm[lows], vm[highs]])
        sensitivity = np.vstack([jacobian[np.ix_(lows, at)], jacobian[np.ix_(highs, at)]])
        ceiling = np.full(n_high, self.high - self.margin_pu)
        if ends.size:
            assert loading is not None
            level = np.concatenate([level, loading[0][ends] / 100.0])
            sensitivity = np.vstack([sensitivity, loading[1][np.ix_(ends, at)] / 100.0])
            ceiling = np.concatenate([ceiling, np.full(ends.size, 1.0 - self.margin_pct / 100.0)])
        m = level.size
        # Columns: up_b, down_b (n each: the EV power at bus b moves by up − down), one slack per row (m): below
        # the floor for the first n_low rows, above the ceiling for the others; sensitivity [m rows, n buses with
        # EVs]: d|V_k| / dP_b (d loading / dP_b on a branch end's row).
        row_weight = np.concatenate([np.ones(n_low + n_high), np.full(ends.size, max(self.overload_ratio, 1e-6))])
        cost = np.concatenate([1.0 / rating, 1.0 / rating, self.violation_weight * row_weight])
        if later is not None:  # priced in the slacks' unit: the violation the moved energy would remove later
            cost[:n] += self.violation_weight * later[0][at]
            cost[n : 2 * n] += self.violation_weight * later[1][at]
        lower = np.zeros(2 * n + m)
        upper = np.concatenate([np.maximum(up_room[at], 0.0), np.maximum(down_room[at], 0.0),
                                np.full(m, highspy.kHighsInf)])  # fmt: skip
        # level + S(up − down) + below >= floor (lower rows);  level + S(up − down) − above <= ceiling (upper rows).
        # Filled dense and made sparse once: a few hundred columns, where stacking sparse blocks cost as much as
        # HiGHS's solve.
        dense = np.zeros((m, 2 * n + m))
        dense[:, :n], dense[:, n : 2 * n] = sensitivity, -sensitivity
        dense[np.arange(m), 2 * n + np.arange(m)] = np.concatenate([np.ones(n_low), -np.ones(m - n_low)])
        a = sparse.csc_matrix(dense)
        row_lower = np.concatenate([self.low + self.margin_pu - level[:n_low], np.full(m - n_low, -highspy.kHighsInf)])
        row_upper = np.concatenate([np.full(n_low, highspy.kHighsInf), ceiling - level[n_low:]])
        if site is not None:
            a, row_lower, row_upper = _with_site_row(a, row_lower, row_upper, site, float(power.sum()), n, m)
        values = self._run(cost, lower, upper, a, row_lower, row_upper)
        if values is None:
            return None
        planned = float(row_weight @ values[2 * n :])  # the badness the LP leaves, linearised
        bus_change = np.zeros(n_buses)
        bus_change[at] = values[:n] - values[n : 2 * n]
        share_up = np.where(movable, high - power, 0.0) / np.maximum(up_room[buses], 1e-12)
        share_down = np.where(movable, power - low, 0.0) / np.maximum(down_room[buses], 1e-12)
        change = bus_change[buses]
        return np.where(change > 0, change * share_up, change * share_down), planned
