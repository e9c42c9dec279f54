"""The DSO feed's messages: the feeder topology and one step's bus loads, PV and prices of the replayed
scenario."""

from __future__ import annotations

import pandas as pd

from services.schemas import FeedStep, Topology
from simulator.physics.feeders import Feeder
from simulator.physics.scenario_source import ScenarioSource


def topology_message(feeder: Feeder) -> Topology:
    """The feeder as the DSO publishes it (lines in ohms, bases)."""
    return Topology(
        feeder=feeder.name,
        n_buses=feeder.n_buses,
        s_base_kva=feeder.s_base_kva,
        v_base_kv=feeder.v_base_kv,
        line_from=feeder.line_from.tolist(),
        line_to=feeder.line_to.tolist(),
        r_ohm=feeder.r_ohm.tolist(),
        x_ohm=feeder.x_ohm.tolist(),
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
