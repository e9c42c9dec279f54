"""The differentiable transition and reward of the charging MDP (paper eq. 10-17), as pure torch functions.

The environment calls exactly these functions on every step, and PI-TD3 back-propagates through them in its
K-step rollouts: one implementation. Time convention for decision step t:

- the observation s_t holds the exogenous inputs u_t (hour, price, bus loads, which EV is at which port and
  when it leaves) and the battery energy e_t of the EVs connected during interval t;
- the action a_t sets each port's power for interval t; `apply_action` clips it to the charger limits and the
  battery bounds [e_min, capacity] (no power at an empty port, one signed power so never charge and discharge
  at once) and gives the energy at the end of the interval;
- `reward` scores interval t from u_t, that power and that energy (voltages from the power flow of interval t);
- `next_energy` forms e_{t+1} from the end-of-interval energy and u_{t+1}: EVs whose departure step is t + 1
  leave, EVs arriving at t + 1 plug in with their arrival energy.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch

from simulator.physics import branches, power_flow
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters
from simulator.physics.layout import ObservationLayout
from simulator.physics.power_flow import PowerFlowResult

__all__ = ["PER_EV", "ChargingPhysics", "Exogenous", "RewardTerms", "RewardWeights"]


@dataclass(frozen=True)
class RewardWeights:
    """Weights of eq. (15); lambda_1 and lambda_3 are negative weights on non-negative penalties."""

    voltage: float = -5e4
    """lambda_1, per p.u. of voltage outside the band, summed over buses."""
    profit: float = 1.0
    """lambda_2, per EUR of profit (discharge revenue minus charging cost)."""
    user: float = -10.0
    """lambda_3, per unit of SoC shortfall psi, summed over EVs."""
    soc_target: float | None = None
    """SoC* of psi; None uses each EV's desired energy / capacity."""
    departure_window_steps: int = 4
    """epsilon: psi applies while the steps left to departure are below this."""
    v_min: float = 0.95
    v_max: float = 1.05
    thermal: float = -5e3
    """lambda_4, per unit of branch overload (loading / 100 % - 1 where above its rating), summed over branches.
    Only rated branches can overload (imported grids, `simulator.physics.branches`); the paper's feeders have no
    ratings, so there the term is 0 and their results do not move. -5e3 makes a 10 % transformer overload cost
    as much as a bus 0.01 p.u. outside the band."""


@dataclass(frozen=True)
class Exogenous:
    """Action-independent inputs of one step for a batch, tensors with leading dim [batch]."""

    hour_sin: torch.Tensor
    hour_cos: torch.Tensor
    price_charge: torch.Tensor
    """EUR/kWh [batch]."""
    price_discharge: torch.Tensor
    """EUR/kWh [batch]."""
    net_load_kw: torch.Tensor
    """Load minus PV per bus [batch, n_buses]."""
    load_kvar: torch.Tensor
    """Reactive load per bus [batch, n_buses]."""
    present: torch.Tensor
    """1.0 where an EV is connected during this step [batch, n_chargers]."""
    steps_left: torch.Tensor
    """Departure step minus this step for connected EVs, 0 elsewhere [batch, n_chargers]."""
    arriving: torch.Tensor
    """1.0 where an EV plugs in at this step [batch, n_chargers]."""
    arrival_energy: torch.Tensor
    """Its energy at arrival in kWh, 0 elsewhere [batch, n_chargers]."""
    capacity_kwh: torch.Tensor | None = None
    """The connected EV's battery per port [batch, n_chargers]; None: every EV is the fleet's `EVParameters`."""
    max_charge_kw: torch.Tensor | None = None
    """The connected EV's charging limit per port (its own and the charger's lower one); None: the charger's."""
    max_discharge_kw: torch.Tensor | None = None
    """The connected EV's discharging limit per port; None: the charger's."""

    def row(self, k: int) -> Exogenous:
        """Scenario ``k`` of the batch, as a batch of one."""
        rows: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            rows[f.name] = None if value is None else value[k : k + 1]
        return Exogenous(**rows)


PER_EV = ("capacity_kwh", "max_charge_kw", "max_discharge_kw")
"""The `Exogenous` fields of a mixed fleet (None for the paper's homogeneous one)."""


def exogenous_values(
    *,
    hours: np.ndarray,
    price_charge_eur_mwh: np.ndarray,
    price_discharge_eur_mwh: np.ndarray,
    net_load_kw: np.ndarray,
    load_kvar: np.ndarray,
    present: np.ndarray,
    steps_left: np.ndarray,
    arriving: np.ndarray,
    arrival_energy: np.ndarray,
    **per_ev: np.ndarray,
) -> dict[str, np.ndarray]:
    """The `Exogenous` fields from what a site knows of a step (or of every step: any leading shape): the time of
    day as its sine and cosine, prices in EUR/kWh, the rest as given. The one definition of these inputs of eq.
    (14), used by the environment (`simulator.physics.env.ExogenousSeries`) and the online agent alike."""
    unknown = sorted(set(per_ev) - set(PER_EV))
    if unknown:
        raise TypeError(f"not an Exogenous per-EV field: {', '.join(unknown)}")
    return {
        "hour_sin": np.sin(2 * np.pi * hours / 24),
        "hour_cos": np.cos(2 * np.pi * hours / 24),
        "price_charge": np.asarray(price_charge_eur_mwh) / 1000.0,
        "price_discharge": np.asarray(price_discharge_eur_mwh) / 1000.0,
        "net_load_kw": net_load_kw,
        "load_kvar": load_kvar,
        "present": present,
        "steps_left": steps_left,
        "arriving": arriving,
        "arrival_energy": arrival_energy,
        **per_ev,
    }


@dataclass(frozen=True)
class RewardTerms:
    """The reward of eq. (15)-(16) and its three weighted terms."""

    total: torch.Tensor
    voltage: torch.Tensor
    """lambda_1 * voltage violation [batch]."""
    profit: torch.Tensor
    """lambda_2 * profit [batch]."""
    user: torch.Tensor
    """lambda_3 * sum psi [batch]."""
    profit_eur: torch.Tensor
    """Unweighted profit of the step [batch]."""
    violation_pu: torch.Tensor
    """Sum over buses of max(0, |1 - V| - band) [batch]."""
    thermal: torch.Tensor
    """lambda_4 * overload [batch] (0 on unrated feeders)."""
    overload: torch.Tensor
    """Sum over branches of max(0, loading / 100 % - 1) [batch]."""
    loading_percent: torch.Tensor | None = None
    """Each branch's loading [batch, n_branches] on a rated feeder (what the environment's metrics read, so that
    the loadings are computed once a step); None on an unrated one."""


class ChargingPhysics:
    """Constants of one feeder and fleet, and the pure step functions over them."""

    def __init__(
        self,
        feeder: Feeder,
        charger_bus: np.ndarray,
        *,
        ev: EVParameters,
        step_minutes: int,
        weights: RewardWeights | None = None,
        dtype: torch.dtype = torch.float64,
    ) -> None:
        self.feeder = feeder
        self.solver = power_flow.solver(feeder)
        self.ev = ev
        self.weights = weights or RewardWeights()
        self.dtype = dtype
        self.dt_h = step_minutes / 60.0
        self.n_chargers = len(charger_bus)
        self.charger_bus = torch.as_tensor(np.asarray(charger_bus), dtype=torch.int64)
        incidence = torch.zeros(self.n_chargers, feeder.n_buses, dtype=dtype)
        incidence[torch.arange(self.n_chargers), self.charger_bus] = 1.0
        self.incidence = incidence
        self.bus_feature = self.charger_bus.to(dtype) / feeder.n_buses

    @property
    def layout(self) -> ObservationLayout:
        """Where each block of the observation sits."""
        return ObservationLayout(self.feeder.n_buses, self.n_chargers)

    @property
    def observation_size(self) -> int:
        """Length of one observation."""
        return self.layout.size

    def per_ev(self, exo: Exogenous) -> tuple[torch.Tensor | float, torch.Tensor | float, torch.Tensor | float]:
        """(capacity, charge limit, discharge limit) per port, or the fleet's scalars."""
        ev = self.ev
        return (
            ev.capacity_kwh if exo.capacity_kwh is None else exo.capacity_kwh,
            ev.max_charge_kw if exo.max_charge_kw is None else exo.max_charge_kw,
            ev.max_discharge_kw if exo.max_discharge_kw is None else exo.max_discharge_kw,
        )

    def observe(self, energy: torch.Tensor, exo: Exogenous) -> torch.Tensor:
        """State of eq. (14): [sin h, cos h, price, net injection p and q per non-slack bus (p.u.), SoC,
        steps left (in days of 96 steps), bus of each port (index / n_buses)]. SoC is of each EV's own battery."""
        s_base = self.feeder.s_base_kva
        soc = energy / self.per_ev(exo)[0]
        batch = energy.shape[0]
        return torch.cat(
            [
                exo.hour_sin[:, None],
                exo.hour_cos[:, None],
                exo.price_charge[:, None] * 10.0,
                -exo.net_load_kw[:, 1:] / s_base,
                -exo.load_kvar[:, 1:] / s_base,
                soc,
                exo.steps_left / 96.0,
                self.bus_feature.expand(batch, -1),
            ],
            dim=1,
        )

    def command_kw(self, action: torch.Tensor, exo: Exogenous | None = None) -> torch.Tensor:
        """Normalised actions in [-1, 1] as power commands in kW: -1 full discharge, +1 full charge (of each
        port's EV, in a mixed fleet)."""
        ev = self.ev
        if exo is not None and exo.max_charge_kw is not None and exo.max_discharge_kw is not None:
            return torch.where(action >= 0, action * exo.max_charge_kw, action * exo.max_discharge_kw)
        command = action * ev.max_discharge_kw
        if ev.max_charge_kw != ev.max_discharge_kw:  # torch.where on large batches costs ~10 multiplies
            command = command + action.clamp(min=0.0) * (ev.max_charge_kw - ev.max_discharge_kw)
        return command

    def apply_setpoints(
        self, energy: torch.Tensor, power_kw: torch.Tensor, exo: Exogenous
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Clip power commands in kW to charger and battery limits: (power at the port in kW, energy at the end of
        the interval in kWh), both [batch, n_chargers]. Empty ports draw nothing."""
        ev, dt = self.ev, self.dt_h
        if exo.capacity_kwh is None or exo.max_charge_kw is None or exo.max_discharge_kw is None:
            headroom = ((ev.capacity_kwh - energy) / (dt * ev.efficiency)).clamp(min=0.0, max=ev.max_charge_kw)
            reserve = ((energy - ev.min_energy_kwh) * ev.efficiency / dt).clamp(min=0.0, max=ev.max_discharge_kw)
        else:  # a mixed fleet: each port's EV its own battery and limits
            headroom = torch.minimum(((exo.capacity_kwh - energy) / (dt * ev.efficiency)).clamp(min=0.0),
                                     exo.max_charge_kw)  # fmt: skip
            reserve = torch.minimum(((energy - ev.min_energy_kwh) * ev.efficiency / dt).clamp(min=0.0),
                                    exo.max_discharge_kw)  # fmt: skip
        power = torch.clamp(power_kw, min=-reserve, max=headroom) * exo.present
        charged = power.clamp(min=0.0)
        discharged = (-power).clamp(min=0.0)
        energy_after = energy + (charged * ev.efficiency - discharged / ev.efficiency) * dt
        return power, energy_after

    def apply_action(
        self, energy: torch.Tensor, action: torch.Tensor, exo: Exogenous
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`apply_setpoints` of the normalised actions' power commands."""
        return self.apply_setpoints(energy, self.command_kw(action, exo), exo)

    def bus_injections(self, power_kw: torch.Tensor, exo: Exogenous) -> tuple[torch.Tensor, torch.Tensor]:
        """Net active and reactive load per bus [batch, n_buses], EV power included (EVs draw no reactive power)."""
        return exo.net_load_kw + power_kw @ self.incidence, exo.load_kvar

    def voltages(
        self,
        power_kw: torch.Tensor,
        exo: Exogenous,
        *,
        pf_iterations: int | None = None,
        initial_v_pu: torch.Tensor | None = None,
    ) -> PowerFlowResult:
        """Power flow of a step with the EVs' powers added to the bus loads."""
        p, q = self.bus_injections(power_kw, exo)
        return self.solver.solve(p, q, iterations=pf_iterations, initial_v_pu=initial_v_pu)

    def reward(
        self,
        power_kw: torch.Tensor,
        energy_after: torch.Tensor,
        vm_pu: torch.Tensor,
        exo: Exogenous,
        v_pu: torch.Tensor | None = None,
    ) -> RewardTerms:
        """Eq. (15)-(16) for one interval, plus the thermal term on a rated feeder (its complex voltages ``v_pu``
        give the branch loadings; required there)."""
        w, ev = self.weights, self.ev
        band = (w.v_max - w.v_min) / 2
        center = (w.v_max + w.v_min) / 2
        violation = torch.relu((vm_pu - center).abs() - band).sum(dim=1)
        charged = power_kw.clamp(min=0.0).sum(dim=1)
        discharged = (-power_kw).clamp(min=0.0).sum(dim=1)
        profit = self.dt_h * (exo.price_discharge * discharged - exo.price_charge * charged)
        # SoC* is the fleet's desired share of a battery (full by default), of each EV's own battery.
        target = (ev.desired_energy_kwh / ev.capacity_kwh) if w.soc_target is None else w.soc_target
        near_departure = exo.present * (exo.steps_left < w.departure_window_steps).to(power_kw.dtype)
        shortfall = torch.relu(target - energy_after / self.per_ev(exo)[0]) * near_departure
        terms = (w.voltage * violation, w.profit * profit, w.user * shortfall.sum(dim=1))
        total = terms[0] + terms[1] + terms[2]
        thermal = overload = torch.zeros_like(total)
        loading = None
        if self.feeder.rated and v_pu is not None:
            loading = branches.branch_flows(self.feeder, v_pu).loading_percent
            overload = torch.relu(loading / 100.0 - 1.0).sum(dim=1)
            thermal = w.thermal * overload
            total = total + thermal
        elif self.feeder.rated and w.thermal != 0.0:
            raise ValueError(f"feeder {self.feeder.name!r} has rated branches: reward() needs v_pu")
        return RewardTerms(
            total=total,
            voltage=terms[0],
            profit=terms[1],
            user=terms[2],
            profit_eur=profit,
            violation_pu=violation,
            thermal=thermal,
            overload=overload,
            loading_percent=loading,
        )

    def next_energy(self, energy_after: torch.Tensor, exo_next: Exogenous) -> torch.Tensor:
        """e_{t+1}: departed EVs leave (empty port = 0 kWh), arriving EVs bring their arrival energy."""
        staying = exo_next.present * (1.0 - exo_next.arriving)
        return energy_after * staying + exo_next.arrival_energy * exo_next.arriving
