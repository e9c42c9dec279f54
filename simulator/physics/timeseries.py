"""Real 15-minute load, PV and price series shipped with the ``rl-adn`` package, mapped onto a feeder.

The package carries one CSV (34 nodes, 2020-07-17 to 2021-01-01, 15-minute steps): active load and PV per node
in kW and a day-ahead price in EUR/MWh. Mapping onto a feeder, per bus n with source node c(n):

- load:  p_n(t) = k PD_n A_c(t) / max_t A_c  and  q_n(t) = k QD_n A_c(t) / max_t A_c, so each bus peaks at
  k x its nominal load over the data set (power factor as in the node table);
- PV:    pv_n(t) = k PV_c(t) PD_n / max_t A_c, the same per-bus scale as the load (PV/load ratio kept);
- k = `PEAK_TO_NOMINAL` = 0.8 is a calibration: with it, load multiplier 1.0 reproduces the violation
  statistics of the paper's overloaded 34-bus case (No Charging: 129 violating bus-steps, 27 violating steps
  and -0.63 p.u. per 300-step scenario here, against 106.6, 24.5 and -0.43 in its Table II; CAFAP: 176, 35 and
  -0.96 against 169.5, 36.5 and -0.79; with k = 1 No Charging gave 573, 83 and -4.9). Measured by
  ``python -m cpo_agent.algorithms.evaluate --policy no_charging --policy cafap --scenarios 50 --seed 1``;
- 34-bus: c(n) = n; 123-bus: c(n) = the loaded 34-bus bus whose nominal load bus n borrows
  (`simulator.physics.feeders.donor_nodes`), so each bus keeps its donor's load shape and PV/load ratio.

The source has one timestamp with missing PV and price values; they are filled from the previous step.

An imported grid (`simulator.physics.grids`) that comes without series gets these generated days scaled to its own
loads and generators: the load rule above with its buses' nominal loads, and its PV pv_n(t) = PVN_n S(t) / max_t S
with PVN_n the bus's rated static generation and S the sum of the source's PV columns (every generator follows
one regional PV shape and peaks at its rating). A SimBench grid also has its own year (`simbench_series`).

`simbench_series`: the 15-minute profiles of every load, static generator and storage unit (SimBench's future
scenarios 1 and 2 have batteries; they count as load, charging positive) of a SimBench grid over its year
(2016, 35 136 quarter-hours, ``simbench.get_absolute_values``), summed per bus; the timestamps are SimBench's,
read as UTC (the data has no daylight-saving change), and the price is the Dutch day-ahead price of the same hour
(`simulator.physics.elaad`).
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from functools import cache, lru_cache
from importlib import resources

import numpy as np
import pandas as pd

from simulator.physics import elaad, grids
from simulator.physics.feeders import Feeder, donor_nodes

__all__ = ["PEAK_TO_NOMINAL", "STEP_MINUTES", "FeederSeries", "for_feeder", "raw_series", "simbench_series"]

STEP_MINUTES = 15
PEAK_TO_NOMINAL = 0.8
"""Each bus's peak load over the data set, as a fraction of its nominal PD/QD (calibrated, see the module doc)."""
_SOURCE_NODES = 34


@dataclass(frozen=True)
class FeederSeries:
    """Exogenous series on one feeder's buses; row t is the 15-minute interval starting at ``timestamps[t]``."""

    timestamps: pd.DatetimeIndex
    load_kw: np.ndarray
    """Active load per bus [T, n_buses], kW (0 at the slack)."""
    load_kvar: np.ndarray
    """Reactive load per bus [T, n_buses], kvar."""
    pv_kw: np.ndarray
    """PV generation per bus [T, n_buses], kW (>= 0)."""
    price_eur_mwh: np.ndarray
    """Day-ahead price [T], EUR/MWh."""

    def __len__(self) -> int:
        return int(self.load_kw.shape[0])

    def day(self, date: str) -> slice:
        """The rows of one calendar day (UTC), e.g. ``"2020-11-16"``."""
        start = pd.Timestamp(date, tz="UTC")
        first = int(self.timestamps.searchsorted(start))
        last = int(self.timestamps.searchsorted(start + pd.Timedelta(days=1)))
        if last - first != 24 * 60 // STEP_MINUTES:
            raise ValueError(
                f"no complete day {date} in the data ({self.timestamps[0]:%Y-%m-%d} to {self.timestamps[-1]:%Y-%m-%d})"
            )
        return slice(first, last)


@cache
def raw_series() -> pd.DataFrame:
    """The package's 34-node time series, gaps filled, indexed by UTC timestamp."""
    text = resources.files("power_network_rl.data_sources.time_series_data").joinpath("34_node_time_series.csv")
    frame = pd.read_csv(io.StringIO(text.read_text()))
    frame.index = pd.DatetimeIndex(pd.to_datetime(frame.pop("date_time"), utc=True))
    return frame.ffill()


def source_nodes(feeder: Feeder) -> np.ndarray:
    """The 1-based source node c(n) of each bus of the feeder (the slack maps to node 1): `feeders.donor_nodes`."""
    return donor_nodes(feeder.n_buses)


def for_feeder(feeder: Feeder) -> FeederSeries:
    """The whole data set mapped onto ``feeder``'s buses (see the module doc)."""
    frame = raw_series()
    active = frame[[f"active_power_node_{i}" for i in range(1, _SOURCE_NODES + 1)]].to_numpy(dtype=float)
    pv = frame[[f"renewable_active_power_node_{i}" for i in range(1, _SOURCE_NODES + 1)]].to_numpy(dtype=float)
    columns = source_nodes(feeder) - 1
    scale = PEAK_TO_NOMINAL / active.max(axis=0)[columns]
    load_kw = active[:, columns] * scale * feeder.pd_kw
    load_kvar = active[:, columns] * scale * feeder.qd_kvar
    if feeder.pv_kw is None:
        pv_kw = pv[:, columns] * scale * feeder.pd_kw
    else:  # an imported grid's own generators, on one regional shape (module doc)
        shape = pv.sum(axis=1)
        pv_kw = (shape / shape.max())[:, None] * feeder.pv_kw[None, :]
    return FeederSeries(
        timestamps=pd.DatetimeIndex(frame.index),
        load_kw=load_kw,
        load_kvar=load_kvar,
        pv_kw=np.clip(pv_kw, 0.0, None),
        price_eur_mwh=frame["price"].to_numpy(dtype=float),
    )


@lru_cache(maxsize=2)
def simbench_series(feeder: Feeder) -> FeederSeries:
    """A SimBench grid's year on its buses (module doc); ``feeder`` is `simulator.physics.grids.load`'s."""
    import simbench

    if not feeder.name.startswith("simbench:"):
        raise ValueError(f"--profiles simbench needs a simbench:<code> feeder, got {feeder.name!r}")
    grid = grids.load(feeder.name)
    profiles = simbench.get_absolute_values(grid.net, profiles_instead_of_study_cases=True)
    times = pd.to_datetime(grid.net.profiles["load"]["time"], format="%d.%m.%Y %H:%M", utc=True)
    load_p = profiles[("load", "p_mw")][list(grid.load_ids)].to_numpy(dtype=float) * 1000.0
    load_q = profiles[("load", "q_mvar")][list(grid.load_ids)].to_numpy(dtype=float) * 1000.0
    sgen_p = profiles[("sgen", "p_mw")][list(grid.sgen_ids)].to_numpy(dtype=float) * 1000.0
    stamps = pd.DatetimeIndex(times)
    load_kw = grid.on_buses("load", load_p)
    if grid.storage_ids.size:  # a future scenario's batteries: constant power on their own profiles
        storage_p = profiles[("storage", "p_mw")][list(grid.storage_ids)].to_numpy(dtype=float) * 1000.0
        load_kw = load_kw + grid.on_buses("storage", storage_p)
    return FeederSeries(
        timestamps=stamps,
        load_kw=load_kw,
        load_kvar=grid.on_buses("load", load_q),
        pv_kw=np.clip(grid.on_buses("sgen", sgen_p), 0.0, None),
        price_eur_mwh=elaad.nl_day_ahead_prices(stamps[0], n_steps=len(stamps), step_minutes=STEP_MINUTES),
    )
