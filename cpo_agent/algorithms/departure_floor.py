"""A departure floor after a policy (an experiment of issue 32, `evaluate --departure-floor`): each EV charges at
least what it must so that full power at every step it has left still brings it to its desired energy.

The paper's reward prices a driver's shortfall low (lambda_3 = -10 per unit of SoC in the last four steps), so its
oracle, and a policy taught by it, sells some departing EVs' energy in the evening peak and lets them leave a
little short; the satisfaction bar (>= 95 %) asks the opposite. The floor is the least-laxity rule: with ``s``
steps left (this one included) and ``full`` the energy of one step at full power, an EV that needs ``need`` must
charge now at least ``need - (s - 1 - margin_steps) * full`` of it (clipped to [0, full]); ``margin_steps`` starts
that earlier. ``feasible_only`` leaves an EV that cannot reach its target any more to the policy (otherwise it
charges at full power to the end, as charge-as-fast-as-possible would). The voltage shield, when on, still
corrects the result: the grid comes first.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from cpo_agent.algorithms.policies import Policy
from cpo_agent.algorithms.shield import violation_pu
from simulator.physics.dynamics import ChargingPhysics, Exogenous
from simulator.physics.fleet import EVParameters
from simulator.physics.layout import ObservationLayout

STEPS_PER_DAY = 96.0
"""The observation's steps-left unit (`ChargingPhysics.observe`: steps left / 96)."""


class Floor:
    """The least-laxity floor of one fleet (one battery size) and step length, on observations of ``layout``."""

    def __init__(
        self, layout: ObservationLayout, ev: EVParameters, *, step_minutes: int, margin_steps: float = 0.0,
        feasible_only: bool = False,
    ) -> None:  # fmt: skip
        if ev.max_charge_kw <= 0:
            raise ValueError("the departure floor needs chargers that charge (max_charge_kw > 0)")
        self.layout, self.ev, self.margin_steps, self.feasible_only = layout, ev, margin_steps, feasible_only
        self.full_step_kwh = ev.max_charge_kw * step_minutes / 60.0 * ev.efficiency
        """Energy one step at full charging power stores [kWh]."""
        self.full_drain_kwh = (
            ev.max_discharge_kw * step_minutes / 60.0 / ev.efficiency if ev.max_discharge_kw > 0 else float("inf")
        )
        """Energy one step at full discharging power drains [kWh]."""

    def floor(self, observation: torch.Tensor) -> torch.Tensor:
        """The least action [batch, n_chargers] in [-1, 1] of every port: positive where the EV must charge now,
        negative where it may give that much and still reach its target, -1 where no EV is (or, ``feasible_only``,
        where it cannot reach its target any more)."""
        soc = observation[:, self.layout.block("soc")]
        steps_left = (observation[:, self.layout.block("steps_left")] * STEPS_PER_DAY).round()
        need_kwh = (self.ev.desired_energy_kwh - soc * self.ev.capacity_kwh).clamp(min=0.0)
        later_kwh = (steps_left - 1.0 - self.margin_steps).clamp(min=0.0) * self.full_step_kwh
        short_kwh = need_kwh - later_kwh
        least = torch.where(
            short_kwh >= 0,
            (short_kwh / self.full_step_kwh).clamp(max=1.0),
            (short_kwh / self.full_drain_kwh).clamp(min=-1.0),  # what may be drained now and charged back later
        )
        applies = steps_left > 0
        if self.feasible_only:
            applies &= need_kwh <= steps_left * self.full_step_kwh + 1e-9
        return torch.where(applies, least, torch.full_like(least, -1.0))


class DepartureFloor:
    """``policy``'s actions raised to the departure floor (`Floor`); every other attribute (the forecast it reads,
    its name with ``+floor``) is the policy's."""

    def __init__(
        self, policy: Policy, layout: ObservationLayout, ev: EVParameters, *, step_minutes: int,
        margin_steps: float = 0.0, feasible_only: bool = False, in_band: bool = False,
    ) -> None:  # fmt: skip
        self.rule = Floor(layout, ev, step_minutes=step_minutes, margin_steps=margin_steps, feasible_only=feasible_only)
        self.policy, self.name, self.in_band = policy, f"{policy.name}+floor", in_band
        """``in_band``: the evaluation calls `act_in_band` (the floor only where this step's band holds)."""

    def __getattr__(self, name: str) -> Any:  # the wrapped policy's forecast horizon, take_forecasts, ...
        return getattr(self.__dict__["policy"], name)

    def floor(self, observation: torch.Tensor) -> torch.Tensor:
        """`Floor.floor`."""
        return self.rule.floor(observation)

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """The policy's actions, none below the floor."""
        action = self.policy.act(observation)
        return torch.maximum(action, self.floor(observation).to(action.dtype))

    def act_in_band(
        self, observation: torch.Tensor, physics: ChargingPhysics, energy: torch.Tensor, exo: Exogenous
    ) -> torch.Tensor:
        """The floored actions on the rows where their setpoints keep every bus of this step in the band by the
        exact power flow, the policy's own elsewhere: the floor only where the grid can take it now (a floor that
        adds load at a violating step makes the heavy days worse than the drivers' shortfall it removes)."""
        own = self.policy.act(observation)
        floored, _, inside, _ = raised_in_band(own, self.floor(observation), physics, energy, exo)
        return torch.where(torch.as_tensor(inside)[:, None], floored, own)


def act_on(
    policy: Policy, observation: torch.Tensor, physics: ChargingPhysics, energy: torch.Tensor, exo: Exogenous
) -> torch.Tensor:
    """``policy``'s actions; an in-band floor's (`DepartureFloor.act_in_band`) read the step's grid too."""
    if isinstance(policy, DepartureFloor) and policy.in_band:
        return policy.act_in_band(observation, physics, energy, exo)
    return policy.act(observation)


def raised_in_band(
    action: torch.Tensor, least: torch.Tensor, physics: ChargingPhysics, energy: torch.Tensor, exo: Exogenous
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray, np.ndarray]:
    """``action`` raised to the floor ``least``, its setpoints [kW], and per row whether they keep every bus of the
    step in the band by the exact power flow (the shield's own test, `violation_pu`) with their |V| [p.u.]
    [batch, n_buses]: the one test by which the agent and the evaluation keep the floor."""
    floored = torch.maximum(action, least.to(action.dtype))
    power, _ = physics.apply_action(energy, floored.clamp(-1.0, 1.0), exo)
    vm = physics.voltages(power.to(torch.float64), exo).vm_pu.numpy()
    band = physics.weights
    return floored, power, violation_pu(vm, band.v_min, band.v_max) == 0, vm


VALIDATED_MARGIN_STEPS = {"34bus": 6.0, "123bus": 2.0}
"""The in-band floor's margin chosen on each feeder's validation days for its shipped PI-TD3 (docs/results.md, "The
floor where the grid can take it"); the agent floors no other feeder's decisions unless told a margin."""
