"""The batched charging environment: one step advances every scenario of the batch by one interval, running one
batched power flow. Transition and reward are `simulator.physics.dynamics.ChargingPhysics`'s pure functions."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from simulator.physics import feeders
from simulator.physics.dynamics import PER_EV, ChargingPhysics, Exogenous, RewardWeights, exogenous_values
from simulator.physics.feeders import Feeder
from simulator.physics.layout import ObservationLayout
from simulator.physics.scenario import Scenario

__all__ = ["ChargingEnv", "EpisodeMetrics", "ExogenousSeries", "StepResult"]

SATISFIED_WITHIN_KWH = 1e-3


@dataclass(frozen=True)
class ExogenousSeries(Exogenous):
    """The exogenous inputs of a batch of scenarios for every step: the fields of `Exogenous` (declared there
    once), each with a step axis after the batch, [batch, T, ...]; the per-EV fields are None unless a scenario of
    the batch has a mixed fleet."""

    @classmethod
    def from_scenarios(cls, scenarios: Sequence[Scenario], dtype: torch.dtype = torch.float64) -> ExogenousSeries:
        """The exogenous inputs of a batch of scenarios, for every step."""
        mixed = not all(s.homogeneous for s in scenarios)
        rows = []
        for scenario in scenarios:
            stamps = scenario.timestamps
            dense = scenario.dense_sessions()
            steps = np.arange(scenario.n_steps)[:, None]
            rows.append(exogenous_values(
                hours=(stamps.hour + stamps.minute / 60.0).to_numpy(),
                price_charge_eur_mwh=scenario.price_charge_eur_mwh,
                price_discharge_eur_mwh=scenario.price_discharge_eur_mwh,
                net_load_kw=scenario.load_kw - scenario.pv_kw,
                load_kvar=scenario.load_kvar,
                present=dense["present"],
                steps_left=np.where(dense["present"], dense["departure"] - steps, 0),
                arriving=dense["arriving"],
                arrival_energy=dense["arrival_energy"],
                **({name: dense[name] for name in PER_EV} if mixed else {}),
            ))  # fmt: skip
        return cls(**{name: torch.as_tensor(np.stack([row[name] for row in rows]), dtype=dtype) for name in rows[0]})

    def at(self, t: int) -> Exogenous:
        """The inputs of step ``t``."""
        step: dict[str, Any] = {}
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            step[name] = None if value is None else value[:, t]
        return Exogenous(**step)


@dataclass
class StepResult:
    """What `ChargingEnv.step` returns."""

    observation: torch.Tensor
    reward: torch.Tensor
    done: bool
    info: dict[str, Any]


@dataclass
class EpisodeMetrics:
    """Running per-scenario totals of the metrics of Table II."""

    batch: int
    costs_eur: np.ndarray = field(init=False)
    total_reward: np.ndarray = field(init=False)
    energy_charged_kwh: np.ndarray = field(init=False)
    energy_discharged_kwh: np.ndarray = field(init=False)
    violating_bus_steps: np.ndarray = field(init=False)
    violating_steps: np.ndarray = field(init=False)
    violation_pu: np.ndarray = field(init=False)
    power_flow_failures: np.ndarray = field(init=False)
    departures: np.ndarray = field(init=False)
    """EVs that left, per scenario."""
    satisfaction_sum: np.ndarray = field(init=False)
    """Sum over departed EVs of min(1, E_dep / E*) (1 within 0.001 kWh of E*)."""
    overloaded_branch_steps: np.ndarray = field(init=False)
    """Branch-steps above 100 % loading (0 on the paper's unrated feeders)."""
    worst_loading_pct: np.ndarray = field(init=False)
    """The highest branch loading of the episode [%]."""

    def __post_init__(self) -> None:
        for name in (
            "costs_eur",
            "total_reward",
            "energy_charged_kwh",
            "energy_discharged_kwh",
            "violating_bus_steps",
            "violating_steps",
            "violation_pu",
            "power_flow_failures",
            "departures",
            "satisfaction_sum",
            "overloaded_branch_steps",
            "worst_loading_pct",
        ):
            setattr(self, name, np.zeros(self.batch))

    def user_satisfaction_pct(self) -> np.ndarray:
        """Mean satisfaction of the EVs that left, in %; 100 for a scenario where none did."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(self.departures > 0, 100.0 * self.satisfaction_sum / self.departures, 100.0)

    def per_scenario(self) -> list[dict[str, float]]:
        """Table II metrics of each scenario of the batch."""
        satisfaction = self.user_satisfaction_pct()
        return [
            {
                "costs_eur": float(self.costs_eur[k]),
                "user_satisfaction_pct": float(satisfaction[k]),
                "voltage_violations_per_bus": int(self.violating_bus_steps[k]),
                "voltage_violation_steps": int(self.violating_steps[k]),
                "voltage_violation_pu": float(-self.violation_pu[k]),
                "energy_charged_mwh": float(self.energy_charged_kwh[k] / 1000),
                "energy_discharged_mwh": float(self.energy_discharged_kwh[k] / 1000),
                "total_reward": float(self.total_reward[k]),
                "ev_departures": int(self.departures[k]),
                "power_flow_failures": int(self.power_flow_failures[k]),
                "overloaded_branch_steps": int(self.overloaded_branch_steps[k]),
                "worst_loading_pct": float(self.worst_loading_pct[k]),
            }
            for k in range(self.batch)
        ]


class ChargingEnv:
    """Batched environment over scenarios of one feeder and fleet shape.

    ``reset(scenarios)`` returns observations [batch, obs_size]; ``step(actions)`` takes actions
    [batch, n_chargers] in [-1, 1] and returns a `StepResult` (``info`` carries voltages, port powers, every
    reward term and the power flow's convergence flags).
    """

    def __init__(
        self,
        feeder: Feeder | str,
        *,
        n_chargers: int,
        weights: RewardWeights | None = None,
        dtype: torch.dtype = torch.float64,
        record_voltages: bool = False,
    ) -> None:
        self.feeder = feeders.load(feeder) if isinstance(feeder, str) else feeder
        if n_chargers < 1:
            raise ValueError(f"n_chargers must be >= 1, got {n_chargers}")
        self.n_chargers = n_chargers
        self.weights = weights or RewardWeights()
        self.dtype = dtype
        self.record_voltages = record_voltages
        self.physics: ChargingPhysics | None = None
        self.exogenous: ExogenousSeries | None = None
        self.t = 0
        self.voltage_history: list[np.ndarray] = []

    @property
    def layout(self) -> ObservationLayout:
        """Where each block of the observation sits."""
        return ObservationLayout(self.feeder.n_buses, self.n_chargers)

    @property
    def observation_size(self) -> int:
        """Length of one observation."""
        return self.layout.size

    def reset(self, scenarios: Sequence[Scenario]) -> torch.Tensor:
        """Start an episode on ``scenarios`` (one per batch row); returns the first observations."""
        if not scenarios:
            raise ValueError("reset needs at least one scenario")
        first = scenarios[0]
        for k, scenario in enumerate(scenarios):
            if scenario.feeder != self.feeder.name or scenario.load_kw.shape[1] != self.feeder.n_buses:
                raise ValueError(f"scenario {k} is for feeder {scenario.feeder!r}, this env is {self.feeder.name!r}")
            if scenario.n_chargers != self.n_chargers:
                raise ValueError(f"scenario {k} has {scenario.n_chargers} chargers, this env has {self.n_chargers}")
            if (scenario.n_steps, scenario.step_minutes, scenario.ev) != (first.n_steps, first.step_minutes, first.ev):
                raise ValueError(f"scenario {k} differs from scenario 0 in length, step or EV parameters")
            if not np.array_equal(scenario.charger_bus, first.charger_bus):
                raise ValueError(f"scenario {k} places chargers on other buses than scenario 0")
        self.scenarios = list(scenarios)
        self.physics = ChargingPhysics(
            self.feeder,
            first.charger_bus,
            ev=first.ev,
            step_minutes=first.step_minutes,
            weights=self.weights,
            dtype=self.dtype,
        )
        self.exogenous = ExogenousSeries.from_scenarios(scenarios, self.dtype)
        self.n_steps = first.n_steps
        self.t = 0
        exo = self.exogenous.at(0)
        self.energy = exo.arrival_energy * exo.arriving
        self.metrics = EpisodeMetrics(len(scenarios))
        self.voltage_history = []
        self.last_voltage: torch.Tensor | None = None
        return self.physics.observe(self.energy, exo)

    @property
    def exo_now(self) -> Exogenous:
        """The exogenous inputs of the current step."""
        assert self.exogenous is not None
        return self.exogenous.at(self.t)

    def step(self, actions: torch.Tensor | np.ndarray) -> StepResult:
        """Apply normalised actions for one step: clip, charge, solve the power flow, score."""
        self._check_running("step()")
        action = torch.as_tensor(actions, dtype=self.dtype)
        batch = len(self.scenarios)
        if action.shape != (batch, self.n_chargers):
            raise ValueError(f"actions must have shape [{batch}, {self.n_chargers}], got {list(action.shape)}")
        if not bool(action.abs().amax() <= 1 + 1e-9):  # one reduction: NaN fails the comparison too
            if not bool(torch.isfinite(action).all()):
                raise ValueError("actions contain NaN or inf")
            raise ValueError(f"actions must lie in [-1, 1]; got values in [{action.min():.3g}, {action.max():.3g}]")
        assert self.physics is not None
        return self._advance(*self.physics.apply_action(self.energy, action, self.exo_now))

    def step_setpoints(self, power_kw: torch.Tensor | np.ndarray) -> StepResult:
        """`step` with power commands in kW per port instead of normalised actions; commands beyond a charger's
        or battery's limits are clipped to them, exactly as actions are."""
        self._check_running("step_setpoints()")
        power = torch.as_tensor(power_kw, dtype=self.dtype)
        batch = len(self.scenarios)
        if power.shape != (batch, self.n_chargers):
            raise ValueError(f"setpoints must have shape [{batch}, {self.n_chargers}], got {list(power.shape)}")
        if not bool(torch.isfinite(power).all()):
            raise ValueError("setpoints contain NaN or inf")
        assert self.physics is not None
        return self._advance(*self.physics.apply_setpoints(self.energy, power, self.exo_now))

    def _check_running(self, call: str) -> None:
        if self.physics is None or self.exogenous is None:
            raise RuntimeError(f"call reset(scenarios) before {call}")
        if self.t >= self.n_steps:
            raise RuntimeError("episode is over; call reset(scenarios)")

    def _advance(self, power: torch.Tensor, energy_after: torch.Tensor) -> StepResult:
        assert self.physics is not None
        physics, exo = self.physics, self.exo_now
        # Warm start from the previous step's voltages: same fixed point, about half the updates.
        flow = physics.voltages(power, exo, initial_v_pu=self.last_voltage)
        self.last_voltage = flow.v_pu
        terms = physics.reward(power, energy_after, flow.vm_pu, exo, flow.v_pu)
        self._record(power, energy_after, flow.vm_pu, terms.total, terms.profit_eur, flow.converged, exo)
        if terms.loading_percent is not None:  # a rated feeder: the reward's own loadings
            loading = terms.loading_percent.numpy()
            self.metrics.overloaded_branch_steps += (loading > 100.0 + 1e-9).sum(axis=1)
            self.metrics.worst_loading_pct = np.maximum(self.metrics.worst_loading_pct, loading.max(axis=1))
        self.t += 1
        done = self.t >= self.n_steps
        if done:
            self.energy = energy_after
            observation = physics.observe(energy_after, exo)
        else:
            exo_next = self.exo_now
            self.energy = physics.next_energy(energy_after, exo_next)
            observation = physics.observe(self.energy, exo_next)
        info = {
            "t": self.t - 1,
            "vm_pu": flow.vm_pu,
            "power_kw": power,
            "energy_after_kwh": energy_after,
            "converged": flow.converged,
            "reward_voltage": terms.voltage,
            "reward_profit": terms.profit,
            "reward_user": terms.user,
            "profit_eur": terms.profit_eur,
            "violation_pu": terms.violation_pu,
            "reward_thermal": terms.thermal,
        }
        return StepResult(observation=observation, reward=terms.total, done=done, info=info)

    def _record(
        self,
        power: torch.Tensor,
        energy_after: torch.Tensor,
        vm: torch.Tensor,
        reward: torch.Tensor,
        profit: torch.Tensor,
        converged: torch.Tensor,
        exo: Exogenous,
    ) -> None:
        assert self.physics is not None
        m, dt = self.metrics, self.physics.dt_h
        w = self.weights
        vm_np = vm.numpy()
        outside = (vm_np < w.v_min - 1e-12) | (vm_np > w.v_max + 1e-12)
        center, band = (w.v_max + w.v_min) / 2, (w.v_max - w.v_min) / 2
        m.violating_bus_steps += outside.sum(axis=1)
        m.violating_steps += outside.any(axis=1)
        m.violation_pu += np.maximum(np.abs(vm_np - center) - band, 0).sum(axis=1)
        power_np = power.numpy()
        m.energy_charged_kwh += np.clip(power_np, 0, None).sum(axis=1) * dt
        m.energy_discharged_kwh += np.clip(-power_np, 0, None).sum(axis=1) * dt
        m.costs_eur += profit.numpy()
        m.total_reward += reward.numpy()
        m.power_flow_failures += ~converged.numpy()
        leaving = exo.steps_left == 1
        if self.t == self.n_steps - 1:
            leaving = exo.present.bool()  # sessions cut off by the episode's end are scored where they stand
        rows, ports = np.nonzero(leaving.numpy())
        if rows.size:
            ev = self.scenarios[0].ev
            desired: Any = ev.desired_energy_kwh
            if exo.capacity_kwh is not None:  # a mixed fleet: the same share of each EV's own battery
                desired = ev.desired_energy_kwh / ev.capacity_kwh * exo.capacity_kwh.numpy()[rows, ports]
            final = energy_after.numpy()[rows, ports]
            ratio = np.where(final >= desired - SATISFIED_WITHIN_KWH, 1.0, np.minimum(1.0, final / desired))
            np.add.at(m.departures, rows, 1)
            np.add.at(m.satisfaction_sum, rows, ratio)
        if self.record_voltages:
            self.voltage_history.append(vm_np.copy())
