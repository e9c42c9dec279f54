"""The DSO's load, PV and price forecast with a stated error model, for an MPC that plans over the next steps.

The forecast of step t + k (k = 1 … horizon) is the true value times (1 + σ_k ε), ε standard normal, independent
per bus, quantity and step, with σ_k = ``error`` · √(k / 16): the relative error grows with the lead time and
reaches ``error`` four hours (16 steps of 15 minutes) ahead (3 % by default, of the order of a DSO's day-ahead error
for aggregated feeder load), whatever the horizon asked: a forecast that reaches further is not more accurate at
the leads both cover (before, σ_k was ``error`` · √(k / horizon), so the day-ahead forecast of the OpenADR limits,
300 steps long, was 4.3 times as accurate four hours ahead as the MPC's 16-step one). Step t itself is known (it
is the feed's current step). PV stays ≥ 0. Reproducible: the noise is drawn from ``seed`` and t.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from simulator.physics.scenario import Scenario

__all__ = ["DEFAULT_FORECAST_ERROR", "ERROR_LEAD_STEPS", "Forecast", "dso_forecast"]

DEFAULT_FORECAST_ERROR = 0.03
"""Relative error (one standard deviation) `ERROR_LEAD_STEPS` ahead."""
ERROR_LEAD_STEPS = 16
"""The lead at which the error reaches ``error`` [steps]: four hours of 15-minute steps (the DSO feed's horizon)."""


@dataclass(frozen=True)
class Forecast:
    """Steps t … t + h − 1 of a day as the DSO forecasts them at step t (row 0: step t itself, exact)."""

    load_kw: np.ndarray
    """[h, n_buses]."""
    load_kvar: np.ndarray
    pv_kw: np.ndarray
    price_charge_eur_mwh: np.ndarray
    """[h]."""
    price_discharge_eur_mwh: np.ndarray

    def first(self, steps: int | None) -> Forecast:
        """Its first ``steps`` rows (None: all of them): what a reader of fewer steps than were forecast sees."""
        return Forecast(**{f.name: getattr(self, f.name)[:steps] for f in fields(self)})


def dso_forecast(
    day: Scenario, t: int, *, horizon: int = 16, error: float = DEFAULT_FORECAST_ERROR, seed: int = 0
) -> Forecast:
    """The forecast made at step ``t`` of ``day`` for steps t … t + horizon − 1 (fewer at the day's end)."""
    if error < 0:
        raise ValueError(f"forecast error must be >= 0, got {error}")
    end = min(day.n_steps, t + max(horizon, 1))
    lead = np.arange(end - t)
    sigma = error * np.sqrt(lead / ERROR_LEAD_STEPS)  # 0 at step t itself
    rng = np.random.default_rng([seed, t])

    def noisy(values: np.ndarray) -> np.ndarray:
        shape = values.shape
        scale = sigma.reshape((-1,) + (1,) * (len(shape) - 1))
        return values * (1.0 + scale * rng.standard_normal(shape))

    return Forecast(
        load_kw=noisy(day.load_kw[t:end]),
        load_kvar=noisy(day.load_kvar[t:end]),
        pv_kw=np.maximum(noisy(day.pv_kw[t:end]), 0.0),
        price_charge_eur_mwh=noisy(day.price_charge_eur_mwh[t:end]),
        price_discharge_eur_mwh=noisy(day.price_discharge_eur_mwh[t:end]),
    )
