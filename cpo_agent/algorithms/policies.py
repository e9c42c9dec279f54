"""The policy interface shared by heuristics and trained agents, and the heuristics of the paper."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol, runtime_checkable

import torch

from simulator.physics.forecast import Forecast
from simulator.physics.scenario import Scenario

__all__ = [
    "ChargeAsFastAsPossible",
    "DischargeAsFastAsPossible",
    "ForecastPolicy",
    "NoCharging",
    "PlanningPolicy",
    "Policy",
    "heuristic",
    "is_planner",
    "takes_forecasts",
]


@runtime_checkable
class Policy(Protocol):
    """Maps observations [batch, layout size] to normalised actions [batch, n_chargers] in [-1, 1]."""

    name: str

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Actions [batch, n_chargers] in [-1, 1] for observations [batch, layout size]."""


@runtime_checkable
class PlanningPolicy(Policy, Protocol):
    """A policy that sees the whole batch of scenarios before the first step (the oracle, the perfect-forecast
    MPC): it cannot run online, and the shield does not apply to it."""

    def plan(self, scenarios: Sequence[Scenario]) -> None:
        """Take the batch's scenarios before their first step."""


def is_planner(policy: Policy) -> bool:
    """Whether a policy plans whole scenarios (`PlanningPolicy`)."""
    return isinstance(policy, PlanningPolicy)


@runtime_checkable
class ForecastPolicy(Policy, Protocol):
    """A step-by-step policy that also reads the DSO's rolling forecast (the MPC on it): before each `act` it
    is handed the forecast made at that step, online from ``dso/<feeder>/forecast``, offline made by the
    evaluation with the same error model (`simulator.physics.forecast.dso_forecast`)."""

    forecast_horizon: int
    """Steps of the forecast it asks for."""
    forecast_error: float
    """The error model's relative error four hours ahead (what the evaluation draws with)."""

    def take_forecasts(self, forecasts: Sequence[Forecast | None]) -> None:
        """The forecast made at the coming step, per row of the batch (None: none came; it decides without)."""


def takes_forecasts(policy: Policy) -> bool:
    """Whether a policy reads the DSO's forecast (`ForecastPolicy`)."""
    return isinstance(policy, ForecastPolicy)


def keeps_row_state(policy: Policy) -> bool:
    """Whether a policy keeps state per batch row from one step to the next (the MPC: each row's previous plan),
    so that one object cannot decide a batch whose rows change from step to step (several sites). A
    `ForecastPolicy` does unless it says otherwise (``keeps_row_state = False``: the forecast-reading actor, which is
    handed each row's forecast with each call)."""
    return isinstance(policy, ForecastPolicy) and bool(getattr(policy, "keeps_row_state", True))


class ChargeAsFastAsPossible:
    """CAFAP: every connected EV charges at the charger's limit until full (the env clips at the bounds)."""

    name = "cafap"

    def __init__(self, n_chargers: int) -> None:
        self.n_chargers = n_chargers

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Full charging power at every port (+1)."""
        return torch.ones(observation.shape[0], self.n_chargers, dtype=observation.dtype)


class NoCharging:
    """The reference with no EV power at all."""

    name = "no_charging"

    def __init__(self, n_chargers: int) -> None:
        self.n_chargers = n_chargers

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Zero power at every port."""
        return torch.zeros(observation.shape[0], self.n_chargers, dtype=observation.dtype)


class DischargeAsFastAsPossible:
    """Every connected EV discharges at the charger's limit down to its V2G floor: the opposite end from CAFAP
    of what the fleet can do to the voltages (with CAFAP it brackets the range the EVs control)."""

    name = "discharge_all"

    def __init__(self, n_chargers: int) -> None:
        self.n_chargers = n_chargers

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Full discharging power at every port (-1)."""
        return -torch.ones(observation.shape[0], self.n_chargers, dtype=observation.dtype)


HEURISTICS: dict[str, Callable[[int], Policy]] = {
    "cafap": ChargeAsFastAsPossible,
    "no_charging": NoCharging,
    "discharge_all": DischargeAsFastAsPossible,
}


def heuristic(name: str, n_chargers: int) -> Policy:
    """A heuristic policy by name (see `HEURISTICS`)."""
    if name not in HEURISTICS:
        raise KeyError(name)
    return HEURISTICS[name](n_chargers)
