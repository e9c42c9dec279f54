"""The shield's look-ahead (`cpo_agent.algorithms.shield.VoltageShield`, ``lookahead``): what the energy a
correction moves now is worth at the coming steps of the DSO's forecast.

A correction of an undervoltage takes energy from the EVs (they charge less or discharge more). Exact at its
step, it is greedy over the day: early in a long evening trough it drains the batteries for the one bus below the
band, and an hour later, when the trough is deepest and ten buses are below it, the same kWh would have removed
ten times the violation but are gone (measured: on the 34-bus days at load 1.1 whose trough lasts six hours the
shielded day had 10 % more violation than the policy alone). So each kW moved at a bus is charged, in the shield's
LP, the violation it would remove at the forecast step where it helps most, times how scarce the EVs' energy is
over the trough (none when the EVs hold what it needs of them: at each step the share of full power that, at every
bus's EVs at once, brings each bus back to the band; before, full power at every step out of the band, which on
light days, whose troughs are shallow, held back corrections that cost nothing later). The LP then moves power now
only where that removes more violation now than it would later; the exact check of every step stays as it was.

The coming voltages are linear: |V| now moved by the forecast change of each bus's net load through the
sensitivities of now, the EVs' power held as proposed.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from simulator.physics.dynamics import ChargingPhysics, Exogenous
from simulator.physics.forecast import Forecast

__all__ = [
    "DEFAULT_LOOKAHEAD",
    "MAX_LOOKAHEAD",
    "EnergyAtBuses",
    "energy_at_buses",
    "later_value_pu_per_kw",
    "needed_kwh",
    "net_load_changes_kw",
]

DEFAULT_LOOKAHEAD = 1.25
"""The weight of what moved energy is worth later, chosen on the validation days (`docs/results.md`, "The
look-ahead asks what the trough needs"): the shield's, the agent's (CPO_AGENT_SHIELD_LOOKAHEAD) and evaluate's."""
MAX_LOOKAHEAD = 1e3
"""The largest weight taken: far above any the validation days choose, and still finite in the LP."""


def net_load_changes_kw(forecasts: Sequence[Forecast | None]) -> list[np.ndarray | None]:
    """Per row: the forecast's net load (load − PV) per bus at the steps after now, as changes from now
    [steps, n_buses] (row 0 of a forecast is the step itself); None where a row has no forecast."""
    changes: list[np.ndarray | None] = []
    for forecast in forecasts:
        if forecast is None:
            changes.append(None)
            continue
        net = np.asarray(forecast.load_kw, dtype=float) - np.asarray(forecast.pv_kw, dtype=float)
        changes.append(net[1:] - net[:1])
    return changes


@dataclass(frozen=True)
class EnergyAtBuses:
    """The connected EVs' energy per bus [kWh]: what they can still give and take, and what one step at full
    discharge and full charge moves (a step of ``step_h`` hours)."""

    give_kwh: np.ndarray
    take_kwh: np.ndarray
    give_per_step_kwh: np.ndarray
    take_per_step_kwh: np.ndarray
    step_h: float


def energy_at_buses(physics: ChargingPhysics, energy: torch.Tensor, exo: Exogenous, row: int) -> EnergyAtBuses:
    """`EnergyAtBuses` of one row of the batch (each port's own battery in a mixed fleet)."""
    ev, dt, n_buses = physics.ev, physics.dt_h, len(physics.feeder.bus_ids)
    here = exo.present[row].numpy().astype(float)
    stored = energy[row].numpy().astype(float)

    def of_row(value: torch.Tensor | float) -> np.ndarray:  # a mixed fleet's per-port value, or the fleet's
        return value[row].numpy().astype(float) if isinstance(value, torch.Tensor) else np.full_like(stored, value)

    capacity, charge_kw, discharge_kw = (of_row(value) for value in physics.per_ev(exo))
    buses = np.asarray(physics.charger_bus)

    def at_buses(values: np.ndarray) -> np.ndarray:
        return np.bincount(buses, weights=here * values, minlength=n_buses)

    return EnergyAtBuses(
        give_kwh=at_buses(np.maximum(stored - ev.min_energy_kwh, 0.0) * ev.efficiency),
        take_kwh=at_buses(np.maximum(capacity - stored, 0.0) / ev.efficiency),
        give_per_step_kwh=at_buses(discharge_kw * dt),
        take_per_step_kwh=at_buses(charge_kw * dt),
        step_h=float(dt),
    )


def needed_kwh(depth_pu: np.ndarray, pull_pu_per_kw: np.ndarray, per_step_kwh: np.ndarray, step_h: float) -> np.ndarray:
    """Per bus b: the energy its EVs would move over the coming steps for every bus to come back to the band with
    all buses' EVs sharing the work [kWh]: at each step, the share of full power that, at every bus's EVs at once,
    lifts (or pulls down) each bus by its distance to the band, ``depth_pu`` [steps, n_buses], through
    ``pull_pu_per_kw`` [k, b] (|d|V_k| / dP_b|); the deepest bus sets the share, at most all of it."""
    if depth_pu.shape[0] == 0 or not (depth_pu > 0).any():
        return np.zeros(pull_pu_per_kw.shape[1])
    full_kw = per_step_kwh / step_h
    reach_pu = pull_pu_per_kw @ full_kw  # [k]: |V_k| moved with every bus's EVs at full power
    share = np.divide(depth_pu, reach_pu[None, :], out=np.zeros_like(depth_pu), where=reach_pu[None, :] > 0)
    share[(depth_pu > 0) & (reach_pu[None, :] <= 0)] = 1.0  # out of every EV's reach: all they have
    return np.minimum(share.max(axis=1), 1.0).sum() * per_step_kwh


def later_value_pu_per_kw(
    vm_pu: np.ndarray, jacobian: np.ndarray, net_load_change_kw: np.ndarray, energy: EnergyAtBuses, *,
    low: float, high: float,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """What one kW more and one kW less of EV load at each bus now costs later [p.u. of violation per kW]:
    the violation it would remove at the coming step where it helps most (less load now: the energy is missing in
    a trough; more load now: the battery room is missing at a peak of PV), times the share of the energy the EVs
    there would move to bring the coming steps back to the band that they do not hold (0: plenty; the need is
    `needed_kwh`, every bus's EVs sharing the work: a shallow trough needs little, and a correction now then costs
    nothing later).
    ``jacobian`` [n_buses, n_buses]: d|V_k| / dP_b [p.u./kW] at now's operating point (negative: load lowers |V|)."""
    n_buses = jacobian.shape[1]
    if net_load_change_kw.size == 0:
        return np.zeros(n_buses), np.zeros(n_buses)
    later_vm = vm_pu[None, :] + net_load_change_kw @ jacobian.T  # [steps, n_buses]
    helps_less = (later_vm < low).astype(float) @ -jacobian  # [steps, n_buses]: less load at b lifts the low buses
    helps_more = (later_vm > high).astype(float) @ jacobian  # more load at b pulls the high buses down
    pull = np.maximum(-jacobian, 0.0)  # [k, b]: |V_k| moved per kW of load at b
    need_give = needed_kwh(np.maximum(low - later_vm, 0.0), pull, energy.give_per_step_kwh, energy.step_h)
    need_take = needed_kwh(np.maximum(later_vm - high, 0.0), pull, energy.take_per_step_kwh, energy.step_h)
    scarce_give = np.clip(1.0 - energy.give_kwh / np.maximum(need_give, 1e-9), 0.0, 1.0)
    scarce_take = np.clip(1.0 - energy.take_kwh / np.maximum(need_take, 1e-9), 0.0, 1.0)
    more = np.maximum(helps_more.max(axis=0), 0.0) * scarce_take
    less = np.maximum(helps_less.max(axis=0), 0.0) * scarce_give
    return more, less
