"""The DSO feed's messages: the feeder topology, one step's bus loads, PV and prices of the replayed scenario, and
the rolling forecast of the next steps made at each step (`simulator.physics.forecast`, its error model)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from services.schemas import FeedForecast, FeedStep, Topology
from simulator.physics.feeders import Feeder
from simulator.physics.forecast import dso_forecast
from simulator.physics.scenario_source import ScenarioSource


def topology_message(feeder: Feeder) -> Topology:
    """The feeder as the DSO publishes it (branches in ohms, bases; a multi-level grid's ratios, shunts, ratings)."""
    assert feeder.bus_vn_kv is not None and feeder.tap_ratio is not None and feeder.shunt_bus_pu is not None
    assert feeder.shunt_from_pu is not None and feeder.shunt_to_pu is not None
    assert feeder.rating_from_ka is not None and feeder.rating_to_ka is not None
    extra: dict[str, Any] = {}
    if feeder.multi_level or feeder.rated:
        extra = {
            "bus_vn_kv": feeder.bus_vn_kv.tolist(),
            "tap_ratio": feeder.tap_ratio.tolist(),
            "branch_shunt_pu": [
                (float(f.real), float(f.imag), float(t.real), float(t.imag))
                for f, t in zip(feeder.shunt_from_pu, feeder.shunt_to_pu, strict=True)
            ],
            "bus_shunt_pu": [(float(y.real), float(y.imag)) for y in feeder.shunt_bus_pu],
            "rating_from_ka": [float(r) if np.isfinite(r) else None for r in feeder.rating_from_ka],
            "rating_to_ka": [float(r) if np.isfinite(r) else None for r in feeder.rating_to_ka],
            "branch_names": list(feeder.branch_names or ()),
            "slack_vm_pu": feeder.slack_vm_pu,
        }
    return Topology(
        feeder=feeder.name,
        n_buses=feeder.n_buses,
        s_base_kva=feeder.s_base_kva,
        v_base_kv=feeder.v_base_kv,
        line_from=feeder.line_from.tolist(),
        line_to=feeder.line_to.tolist(),
        r_ohm=feeder.r_ohm.tolist(),
        x_ohm=feeder.x_ohm.tolist(),
        **extra,
    )


def feed_message(source: ScenarioSource, step: int, epoch: str) -> FeedStep:
    """Loads, PV and prices of a global step of replay ``epoch`` (``published_ns`` is set when sent)."""
    day, t = source.locate(step)
    return FeedStep(
        epoch=epoch,
        step=step,
        time=pd.Timestamp(day.timestamps[t]).to_pydatetime(),
        feeder=day.feeder,
        price_charge_eur_mwh=float(day.price_charge_eur_mwh[t]),
        price_discharge_eur_mwh=float(day.price_discharge_eur_mwh[t]),
        load_kw=day.load_kw[t],
        load_kvar=day.load_kvar[t],
        pv_kw=day.pv_kw[t],
        published_ns=0,
    )


def forecast_message(
    source: ScenarioSource, step: int, epoch: str, *, horizon_steps: int, error: float, seed: int
) -> FeedForecast:
    """The forecast made at a global step of replay ``epoch`` for the next ``horizon_steps`` steps of its day
    (fewer at the day's end; the noise is drawn from ``seed`` and the step of the day, so it is reproducible)."""
    day, t = source.locate(step)
    forecast = dso_forecast(day, t, horizon=horizon_steps, error=error, seed=seed)
    return FeedForecast(
        epoch=epoch,
        step=step,
        time=pd.Timestamp(day.timestamps[t]).to_pydatetime(),
        feeder=day.feeder,
        horizon_steps=forecast.load_kw.shape[0],
        n_buses=forecast.load_kw.shape[1],
        error=error,
        price_charge_eur_mwh=forecast.price_charge_eur_mwh,
        price_discharge_eur_mwh=forecast.price_discharge_eur_mwh,
        load_kw=forecast.load_kw.ravel(),
        load_kvar=forecast.load_kvar.ravel(),
        pv_kw=forecast.pv_kw.ravel(),
        published_ns=0,
    )
