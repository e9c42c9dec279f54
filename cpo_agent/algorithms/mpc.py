"""Online model-predictive control (`--policy mpc`): every step, the reward-exact LP of
`cpo_agent.algorithms.oracle` over a
rolling window of the next ``horizon`` steps, of which only the first step's powers are applied.

Two forecasts (`MPCConfig.forecast`):

- ``"persistence"`` (what an operator can run, also online as ``CPO_AGENT_POLICY=mpc``): built from the
  observation of eq. (14) alone. The current net loads and charging price persist over the window, the
  connected EVs stay until their known departures, nobody new arrives; the discharge price is taken equal to the
  charging price (the observation has only the latter; the rl-adn prices are equal).
- ``"perfect"`` (the paper's "oracle MPC"): the scenario's true loads, prices and future arrivals over the window
  (`plan` receives the scenarios, so it runs in the evaluation only).
- ``"dso"``: the DSO's forecast of loads, PV and prices (`simulator.physics.forecast.dso_forecast`, its error model
  stated there, ``forecast_error``) over the first steps of its ``horizon``-step forecast, with the persistence
  forecast's EVs (the connected ones stay until their departures, nobody new arrives). It is handed the forecast
  before each step (`ForecastPolicy`): online the DSO feed's ``dso/<feeder>/forecast``, offline the evaluation
  draws it with the same model; a step without one falls back to the persistence window.

The power flow is linearised once per step around the window's base load plus the previous step's plan, shifted.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
import pandas as pd
import torch

from cpo_agent.algorithms.oracle_lp import OracleConfig, solve_lp
from cpo_agent.algorithms.site_limit import SiteLimit
from simulator.physics.branches import grid_sensitivities
from simulator.physics.dynamics import RewardWeights
from simulator.physics.env import ChargingEnv
from simulator.physics.feeders import Feeder
from simulator.physics.fleet import EVParameters, charger_buses
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR, Forecast
from simulator.physics.layout import ObservationLayout
from simulator.physics.scenario import Scenario

__all__ = ["ForecastMPCPolicy", "MPCConfig", "MPCPolicy", "PerfectMPCPolicy", "perfect_schedule"]


@dataclass(frozen=True)
class MPCConfig:
    """The rolling horizon and its forecast."""

    horizon: int = 16
    """Steps of the window re-solved every step."""
    forecast: Literal["persistence", "perfect", "dso"] = "persistence"
    """What the window assumes of the future (module doc)."""
    forecast_error: float = DEFAULT_FORECAST_ERROR
    """``dso``: the forecast's relative error four hours ahead (one standard deviation)."""
    weights: RewardWeights = field(default_factory=RewardWeights)
    """The reward the window maximises (the evaluation's)."""
    ev: EVParameters = field(default_factory=EVParameters)
    """Battery and charger limits (the scenarios' defaults)."""
    step_minutes: int = 15


class MPCPolicy:
    """Decides each step by solving the window's LP (see the module doc); ``decision_times_s`` per `act`."""

    def __init__(self, feeder: Feeder, n_chargers: int, config: MPCConfig | None = None) -> None:
        self.feeder, self.n_chargers = feeder, n_chargers
        self.config = config or MPCConfig()
        self.name = {"persistence": "mpc", "perfect": "mpc_perfect", "dso": "mpc_dso"}[self.config.forecast]
        self.layout = ObservationLayout(feeder.n_buses, n_chargers)
        self.charger_bus = charger_buses(feeder, n_chargers)
        self.lp = OracleConfig(objective="reward", weights=self.config.weights, passes=1)
        self.scenarios: list[Scenario] | None = None
        self.t = 0
        self.decision_times_s: list[float] = []
        self._previous: dict[int, np.ndarray] = {}
        self._true_departure: dict[int, np.ndarray] = {}
        self._forecasts: list[Forecast | None] = []
        """The DSO's forecast per row for the coming step (`ForecastMPCPolicy.take_forecasts`)."""
        self._site_limits: list[Sequence[SiteLimit | None] | None] = []
        """A DSO's limit at the site's grid connection per row, for each step of the window ahead
        (`take_site_limits`; online with ``CPO_AGENT_DSO_INTERFACE=both``); empty: none."""
        self._limits: tuple[np.ndarray, np.ndarray] | None = None
        """Each EV's charge and discharge limits [batch, T, n_chargers], from `plan` (the perfect forecast)."""

    def act(self, observation: torch.Tensor) -> torch.Tensor:
        """Normalised actions [batch, n_chargers]: the first step of each row's window solution."""
        started = time.perf_counter()
        obs = observation.detach().to(torch.float64).numpy()
        powers = np.stack([self._decide(row, obs[row]) for row in range(obs.shape[0])])
        ev = self.config.ev
        if self._limits is not None:  # the perfect forecast knows each EV's own limits
            charge, discharge = self._limits
            limits = np.where(powers >= 0, charge[:, self.t], discharge[:, self.t])
        else:  # the observation alone: the fleet's limits (a mixed fleet's own are not in eq. 14's state)
            limits = np.where(powers >= 0, ev.max_charge_kw, ev.max_discharge_kw)
        self.t += 1
        actions = np.clip(np.divide(powers, limits, out=np.zeros_like(powers), where=limits > 0), -1.0, 1.0)
        self.decision_times_s.append(time.perf_counter() - started)
        return torch.as_tensor(actions, dtype=observation.dtype)

    def take_site_limits(self, limits: Sequence[Sequence[SiteLimit | None] | None]) -> None:
        """The DSO's limits per row for the coming steps (index 0: the step about to be decided)."""
        self._site_limits = list(limits)

    def _site_kw(self, row: int, steps: int) -> tuple[np.ndarray, np.ndarray] | None:
        ahead = self._site_limits[row] if row < len(self._site_limits) else None
        if not ahead:
            return None
        known = [ahead[min(t, len(ahead) - 1)] for t in range(steps)]  # the last known limit holds beyond
        imports = np.array([np.inf if x is None or x.import_kw is None else x.import_kw for x in known])
        exports = np.array([np.inf if x is None or x.export_kw is None else x.export_kw for x in known])
        return imports, exports

    def _decide(self, row: int, obs: np.ndarray) -> np.ndarray:
        window = self._window(row, obs)
        h = window.n_steps
        dense = window.dense_sessions()
        present = dense["present"]
        pairs = np.argwhere(present)
        k_of = -np.ones(present.shape, dtype=np.int64)
        k_of[pairs[:, 0], pairs[:, 1]] = np.arange(len(pairs))
        steps_left = self._steps_left(row, obs, window, present)
        if len(pairs) == 0:
            return np.zeros(self.n_chargers)
        incidence = np.zeros((self.n_chargers, self.feeder.n_buses))
        incidence[np.arange(self.n_chargers), self.charger_bus] = 1
        previous = self._previous.get(row)
        plan = np.zeros((h, self.n_chargers))
        if previous is not None:
            shifted = previous[1 : h + 1]
            plan[: len(shifted)] = shifted
        x0 = (plan * present) @ incidence
        net_kw = window.load_kw - window.pv_kw + x0
        v0, jac, loading = grid_sensitivities(self.feeder, net_kw, window.load_kvar)
        power, _ = solve_lp(
            self.feeder,
            window,
            self.lp,
            pairs,
            k_of,
            steps_left,
            v0,
            jac,
            x0,
            window.ev,
            self.dt_h,
            loading=loading,
            site_kw=self._site_kw(row, h),
        )
        self._previous[row] = power
        return power[0]

    @property
    def dt_h(self) -> float:
        """Step length [h]."""
        return self.config.step_minutes / 60.0

    def _steps_left(self, row: int, obs: np.ndarray, window: Scenario, present: np.ndarray) -> np.ndarray:
        """Steps to the true departure (it may lie beyond the window) per (window step, port)."""
        if self.scenarios is not None and self.config.forecast == "perfect":  # each session its own departure
            return self._true_departure[row]
        now = np.rint(obs[self.layout.block("steps_left")] * 96).astype(np.int64)
        return np.where(present, now[None, :] - np.arange(window.n_steps)[:, None], 0)

    def _window(self, row: int, obs: np.ndarray) -> Scenario:
        cfg, layout = self.config, self.layout
        soc = obs[layout.block("soc")]
        steps_left = np.rint(obs[layout.block("steps_left")] * 96).astype(np.int64)
        connected = np.flatnonzero(steps_left > 0)
        if self.scenarios is not None and cfg.forecast == "perfect":
            return self._perfect_window(row, soc)
        h = max(1, min(cfg.horizon, int(steps_left.max(initial=1))))
        forecast = self._forecasts[row] if cfg.forecast == "dso" and row < len(self._forecasts) else None
        if forecast is None:  # persistence: the current net loads and charging price over the window
            s_base = self.feeder.s_base_kva
            net_p = np.concatenate([[0.0], -obs[layout.block("p")] * s_base])
            net_q = np.concatenate([[0.0], -obs[layout.block("q")] * s_base])
            price = obs[2] / 10.0 * 1000.0  # EUR/MWh
            forecast = Forecast(
                load_kw=np.tile(net_p, (h, 1)),
                load_kvar=np.tile(net_q, (h, 1)),
                pv_kw=np.zeros((h, self.feeder.n_buses)),
                price_charge_eur_mwh=np.full(h, price),
                price_discharge_eur_mwh=np.full(h, price),
            )
        return self._connected_window(forecast, h, soc, steps_left, connected)

    def _connected_window(
        self, grid: Forecast, h: int, soc: np.ndarray, steps_left: np.ndarray, connected: np.ndarray
    ) -> Scenario:
        """The window of the grid's first ``h`` steps (fewer if the forecast is shorter) with the persistence
        forecast's EVs: the connected ones stay until their departures, nobody new arrives."""
        ev = self.config.ev
        h = min(h, grid.load_kw.shape[0])
        return Scenario(
            feeder=self.feeder.name,
            start=pd.Timestamp("2020-01-01", tz="UTC"),
            step_minutes=self.config.step_minutes,
            load_kw=grid.load_kw[:h],
            load_kvar=grid.load_kvar[:h],
            pv_kw=grid.pv_kw[:h],
            price_charge_eur_mwh=grid.price_charge_eur_mwh[:h],
            price_discharge_eur_mwh=grid.price_discharge_eur_mwh[:h],
            charger_bus=self.charger_bus,
            session_charger=connected,
            session_arrival=np.zeros(connected.size, dtype=np.int64),
            session_departure=np.minimum(steps_left[connected], h),
            session_energy_kwh=np.clip(soc[connected] * ev.capacity_kwh, 0.0, ev.capacity_kwh),
            ev=ev,
        )

    def _perfect_window(self, row: int, soc: np.ndarray) -> Scenario:
        assert self.scenarios is not None
        day, t = self.scenarios[row], self.t
        h = max(1, min(self.config.horizon, day.n_steps - t))
        ev = day.ev
        chargers, arrivals, departures, energies, true_departure = [], [], [], [], np.zeros((h, self.n_chargers))
        per_ev: list[tuple[float | None, float | None, float | None]] = []
        for s in day.sessions():
            if s.departure_step <= t or s.arrival_step >= t + h:
                continue
            arrival = max(s.arrival_step - t, 0)
            own = s.capacity_kwh or ev.capacity_kwh
            energy = s.arrival_energy_kwh if s.arrival_step >= t else float(soc[s.charger]) * own
            chargers.append(s.charger)
            arrivals.append(arrival)
            departures.append(min(s.departure_step - t, h))
            energies.append(np.clip(energy, 0.0, s.capacity_kwh or ev.capacity_kwh))
            per_ev.append((s.capacity_kwh, s.max_charge_kw, s.max_discharge_kw))
            inside = np.arange(arrival, min(s.departure_step - t, h))
            true_departure[inside, s.charger] = s.departure_step - t - inside  # steps left at each window step
        self._true_departure[row] = true_departure
        window = replace(
            day,
            load_kw=day.load_kw[t : t + h],
            load_kvar=day.load_kvar[t : t + h],
            pv_kw=day.pv_kw[t : t + h],
            price_charge_eur_mwh=day.price_charge_eur_mwh[t : t + h],
            price_discharge_eur_mwh=day.price_discharge_eur_mwh[t : t + h],
            session_charger=np.asarray(chargers, dtype=np.int64),
            session_arrival=np.asarray(arrivals, dtype=np.int64),
            session_departure=np.asarray(departures, dtype=np.int64),
            session_energy_kwh=np.asarray(energies, dtype=float),
            # each EV's own battery and limits, as its sessions carry them (the fleet's in a homogeneous one)
            session_capacity_kwh=np.array([c[0] for c in per_ev], dtype=float),
            session_max_charge_kw=np.array([c[1] for c in per_ev], dtype=float),
            session_max_discharge_kw=np.array([c[2] for c in per_ev], dtype=float),
        )
        return window


class _PlannedMPC(MPCPolicy):
    """An MPC the evaluation hands the scenarios to before the first step (`plan`): offline only."""

    def plan(self, scenarios: Sequence[Scenario]) -> None:
        """Keep the batch's scenarios; the clock starts again."""
        self.scenarios, self.t, self._previous = list(scenarios), 0, {}
        self.config = replace(self.config, ev=scenarios[0].ev, step_minutes=scenarios[0].step_minutes)


class ForecastMPCPolicy(MPCPolicy):
    """The MPC on the DSO's forecast, step by step (a `ForecastPolicy`: online as well as offline)."""

    def __init__(self, feeder: Feeder, n_chargers: int, config: MPCConfig | None = None) -> None:
        super().__init__(feeder, n_chargers, replace(config or MPCConfig(), forecast="dso"))
        self.forecast_horizon = self.config.horizon
        self.forecast_error = self.config.forecast_error

    def take_forecasts(self, forecasts: Sequence[Forecast | None]) -> None:
        """The forecast made at the coming step, per row (None: that row plans on persistence this step)."""
        self._forecasts = list(forecasts)


class PerfectMPCPolicy(_PlannedMPC):
    """The MPC with the scenario's true future (`plan` hands it the scenarios; offline only)."""

    def __init__(self, feeder: Feeder, n_chargers: int, config: MPCConfig | None = None) -> None:
        super().__init__(feeder, n_chargers, replace(config or MPCConfig(), forecast="perfect"))

    def plan(self, scenarios: Sequence[Scenario]) -> None:
        """Keep the batch's scenarios and each EV's own limits; the clock starts again."""
        super().plan(scenarios)
        dense = [day.dense_sessions() for day in scenarios]
        self._limits = (
            np.stack([d["max_charge_kw"] for d in dense]),
            np.stack([d["max_discharge_kw"] for d in dense]),
        )


def perfect_schedule(feeder: Feeder, day: Scenario, *, horizon: int = 16) -> np.ndarray:
    """The port powers [T, n_chargers] the perfect-forecast MPC applies over a whole scenario (the oracle's warm
    start)."""
    policy = PerfectMPCPolicy(feeder, day.n_chargers, MPCConfig(horizon=horizon))
    policy.plan([day])
    env = ChargingEnv(feeder, n_chargers=day.n_chargers)
    observation, done, applied = env.reset([day]), False, []
    while not done:
        result = env.step(policy.act(observation))
        observation, done = result.observation, result.done
        applied.append(result.info["power_kw"][0].numpy())
    return np.stack(applied)
