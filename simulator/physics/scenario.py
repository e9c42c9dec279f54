"""Scenarios: the exogenous inputs of one episode (loads, PV, prices, EV sessions), reproducible from a seed.

A scenario is plain data (`simulator.physics.episode`: `Scenario`, checked when made, and its ``.npz`` form,
`save_scenarios`/`load_scenarios`, re-exported here); this module draws one from a seed (`generate`) and names
the study cases' defaults and the days of a series each split may use.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import pandas as pd

from simulator.physics import feeders, grids, measured, timeseries
from simulator.physics.elaad import ARRIVALS, PRICES, elaadnl_sessions, nl_day_ahead_prices
from simulator.physics.episode import Scenario, ScenarioError, load_scenarios, save_scenarios, session_columns
from simulator.physics.fleet import (
    FLEETS,
    EVParameters,
    Session,
    SessionModel,
    charger_buses,
    draw_models,
    ev_models,
    generate_sessions,
)

__all__ = [
    "DAY_SPLITS",
    "DEFAULT_CHARGERS",
    "DEFAULT_LOAD_MULTIPLIER",
    "PROFILES",
    "Scenario",
    "ScenarioError",
    "day_split",
    "default_chargers",
    "default_load_multiplier",
    "default_profiles",
    "generate",
    "generate_many",
    "load_scenarios",
    "profiles_note",
    "save_scenarios",
    "start_days",
]

DEFAULT_STEPS = 300
DEFAULT_START_HOUR = 5
DEFAULT_CHARGERS: dict[str, int] = {"34bus": 150, "123bus": 500}
"""The paper's fleet size per feeder."""
DEFAULT_LOAD_MULTIPLIER: dict[str, float] = {"34bus": 1.0, "123bus": 2.8}
"""The load level of each study case. 34-bus: the paper's overloaded case as calibrated in
`simulator.physics.timeseries`. 123-bus: the lowest level at which No Charging leaves the band in >= 80 % of 50
scenarios
and CAFAP is >= 10 % worse in p.u. (``python -m cpo_agent.reports.stress``, see docs/results.md)."""
PROFILES = ("generated", "simbench")
"""Where a scenario's loads and PV come from: the rl-adn series mapped onto the feeder, or a SimBench grid's year;
``measured:<path>`` names a DSO's own file (`simulator.physics.measured`)."""
DAY_SPLITS = ("train", "validation", "test")
"""Splits of a series' days (`day_split`): training draws from ``train``, selection uses ``validation``, tables
``test``."""


def default_chargers(feeder: str) -> int:
    """The study case's fleet size for a feeder by name: the paper's on its feeders, one charger per load (per
    household on a SimBench LV grid) on an imported grid, 150 on any other."""
    if grids.is_grid_name(feeder):
        return max(1, int(grids.load(feeder).load_ids.size))
    return DEFAULT_CHARGERS.get(feeder, 150)


def profiles_note(feeder: str, profiles: str) -> str:
    """Where a run's loads and PV come from, in words (what the commands print, so that a grid without series
    of its own says it runs on generated days)."""
    if profiles.startswith(measured.PREFIX):
        return f"loads and PV measured by the DSO ({profiles.removeprefix(measured.PREFIX)})"
    if profiles == "simbench":
        return "loads and PV from SimBench's 15-minute profiles of the grid's year (2016)"
    if grids.is_grid_name(feeder):
        return ("loads and PV generated: the rl-adn days scaled to the grid's own loads and generators"
                + (" (--profiles simbench has the grid's own year)" if feeder.startswith("simbench:") else
                   " (the network came without series; --profiles measured:<path> takes the DSO's own)"))  # fmt: skip
    return "loads and PV: the rl-adn series mapped onto the feeder"


def default_profiles(feeder: str) -> str:
    """Where a feeder's scenario loads come from by default: a SimBench grid's own year, else generated."""
    return "simbench" if feeder.startswith("simbench:") else "generated"


def default_load_multiplier(feeder: str) -> float:
    """The study case's load level for a feeder by name (1.0 for feeders without one)."""
    return DEFAULT_LOAD_MULTIPLIER.get(feeder, 1.0)


def generate(
    feeder: str | feeders.Feeder,
    *,
    n_chargers: int,
    seed: int,
    n_steps: int = DEFAULT_STEPS,
    load_multiplier: float | None = None,
    ev: EVParameters | None = None,
    model: SessionModel | None = None,
    discharge_price_factor: float = 1.0,
    start: pd.Timestamp | str | None = None,
    fleet: str = "homogeneous",
    arrivals: str = "default",
    prices: str = "rl-adn",
    price_year: int | None = None,
    profiles: str = "generated",
    days: str | None = None,
) -> Scenario:
    """A scenario from a seed: a random start day (05:00 UTC) in the rl-adn series, and EV sessions drawn from
    the fleet's statistical model. The same arguments always give the same scenario. ``load_multiplier``
    defaults to the feeder's study case (`default_load_multiplier`). ``fleet="mixed"`` gives each EV a model of
    `simulator.physics.fleet.ev_models` (capacity, AC charge and discharge limits, each capped by the charger's), drawn
    by registrations from a stream of its own, so the sessions and grid inputs stay those of the homogeneous
    scenario of the same seed; the arrival SoC is kept, so the arrival energy scales with the battery.
    ``arrivals="elaadnl"`` draws the sessions as the paper's EV2Gym does from ElaadNL's public-charging statistics,
    ``prices="nl-day-ahead"`` takes the Dutch day-ahead prices of the scenario's dates (or of the same dates in
    ``price_year``) instead of the rl-adn series (`simulator.physics.elaad`; both read from the ``ev2gym`` wheel).

    ``profiles="measured:<path>"`` takes them from a DSO's file (`simulator.physics.measured`; the whole file
    unless ``days`` says otherwise); ``profiles="simbench"`` takes the loads and PV of a ``simbench:`` grid's own year
    (`simulator.physics.timeseries.simbench_series`; its price, for ``prices="rl-adn"``, is the day-ahead price of
    its dates). ``days`` picks the start day among a date (``"2016-01-10"``), an inclusive range
    (``"2016-01-10:2016-01-16"``) or a split of the series (`DAY_SPLITS`); the default is the whole series for
    generated profiles (as before) and ``"train"`` for SimBench's."""
    _check_options(fleet=fleet, arrivals=arrivals, prices=prices, profiles=profiles)
    feeder = feeders.load(feeder) if isinstance(feeder, str) else feeder
    if load_multiplier is None:
        load_multiplier = default_load_multiplier(feeder.name)
    ev = ev or EVParameters()
    model = model or SessionModel()
    if n_steps < 1:
        raise ScenarioError(f"n_steps must be >= 1, got {n_steps}")
    if not np.isfinite(load_multiplier) or load_multiplier < 0:
        raise ScenarioError(f"load_multiplier must be finite and >= 0, got {load_multiplier}")
    series, days = _series(feeder, profiles, days)
    rng = np.random.default_rng(seed)  # the start day first, then the sessions: the same seed, the same day
    step_minutes = timeseries.STEP_MINUTES
    begin = _start(series, start, days, rng, n_steps=n_steps, step_minutes=step_minutes)
    first = int(series.timestamps.searchsorted(begin))
    if first + n_steps > len(series) or series.timestamps[first] != begin:
        raise ScenarioError(f"no {n_steps} steps of data from {begin}")
    rows = slice(first, first + n_steps)
    where = {"n_chargers": n_chargers, "n_steps": n_steps, "start": begin, "step_minutes": step_minutes, "ev": ev}
    sessions = elaadnl_sessions(rng, **where) if arrivals == "elaadnl" else generate_sessions(rng, model=model, **where)
    if fleet == "mixed":
        sessions = _mixed(sessions, seed, ev)
    if prices == "nl-day-ahead":
        price = nl_day_ahead_prices(begin, n_steps=n_steps, step_minutes=step_minutes, year=price_year)
    else:
        price = series.price_eur_mwh[rows].copy()
    return Scenario(
        feeder=feeder.name,
        start=begin,
        step_minutes=step_minutes,
        load_kw=series.load_kw[rows] * load_multiplier,
        load_kvar=series.load_kvar[rows] * load_multiplier,
        pv_kw=series.pv_kw[rows].copy(),
        price_charge_eur_mwh=price,
        price_discharge_eur_mwh=price * discharge_price_factor,
        charger_bus=charger_buses(feeder, n_chargers),
        ev=ev,
        load_multiplier=float(load_multiplier),
        seed=seed,
        **session_columns(sessions, ev),
    )


def _check_options(*, fleet: str, arrivals: str, prices: str, profiles: str) -> None:
    if fleet not in FLEETS:
        raise ScenarioError(f"fleet must be one of {', '.join(FLEETS)}, got {fleet!r}")
    if arrivals not in ARRIVALS:
        raise ScenarioError(f"arrivals must be one of {', '.join(ARRIVALS)}, got {arrivals!r}")
    if prices not in PRICES:
        raise ScenarioError(f"prices must be one of {', '.join(PRICES)}, got {prices!r}")
    if profiles not in PROFILES and not profiles.startswith(measured.PREFIX):
        raise ScenarioError(f"profiles must be one of {', '.join(PROFILES)} or measured:<path>, got {profiles!r}")


def _series(feeder: feeders.Feeder, profiles: str, days: str | None) -> tuple[timeseries.FeederSeries, str | None]:
    """The loads and PV of ``profiles`` on the feeder, and the days a start is drawn from (the whole of a DSO's
    file, SimBench's training days, or what ``days`` says)."""
    if profiles.startswith(measured.PREFIX):
        try:
            series = measured.series_for(profiles, feeder)
        except measured.MeasuredSeriesError as exc:
            raise ScenarioError(str(exc)) from exc
        return series, days or f"{series.timestamps[0]:%Y-%m-%d}:{series.timestamps[-1]:%Y-%m-%d}"
    if profiles == "simbench":
        if not feeder.name.startswith("simbench:"):
            raise ScenarioError(f"profiles simbench needs a simbench:<code> feeder, got {feeder.name!r}")
        return timeseries.simbench_series(feeder), days or "train"
    return timeseries.for_feeder(feeder), days


def _start(
    series: timeseries.FeederSeries, start: pd.Timestamp | str | None, days: str | None, rng: np.random.Generator,
    *, n_steps: int, step_minutes: int,
) -> pd.Timestamp:  # fmt: skip
    """The scenario's first step (UTC): ``start``, else a day drawn within ``days``, else any day of the series."""
    if start is None and days is not None:
        choices = start_days(series.timestamps, days, n_steps=n_steps, step_minutes=step_minutes)
        start = choices[int(rng.integers(0, len(choices)))] + pd.Timedelta(hours=DEFAULT_START_HOUR)
    if start is None:
        first_day = series.timestamps[0].normalize()
        span_days = (series.timestamps[-1] - first_day).days - int(np.ceil(n_steps * step_minutes / 1440)) - 1
        if span_days < 0:
            raise ScenarioError(f"{n_steps} steps do not fit in the time series")
        start = first_day + pd.Timedelta(days=int(rng.integers(0, span_days + 1)), hours=DEFAULT_START_HOUR)
    begin = pd.Timestamp(start)
    return begin.tz_localize("UTC") if begin.tzinfo is None else begin


def _mixed(sessions: list[Session], seed: int, ev: EVParameters) -> list[Session]:
    """Each session an EV model of its own (a stream of its own: the homogeneous day's sessions stay), the arrival
    SoC kept, the limits capped by the charger's."""
    models = draw_models(np.random.default_rng([seed, 0x4D495844]), len(sessions), ev_models())
    return [
        replace(
            s,
            arrival_energy_kwh=s.arrival_energy_kwh / ev.capacity_kwh * m.capacity_kwh,
            capacity_kwh=m.capacity_kwh,
            max_charge_kw=min(m.max_charge_kw, ev.max_charge_kw),
            max_discharge_kw=min(m.max_discharge_kw, ev.max_discharge_kw),
        )
        for s, m in zip(sessions, models, strict=True)
    ]


def day_split(day_index: int) -> str:
    """The split a day of a series belongs to, by its 7-day block counted from the series' first day: block
    b % 5 == 3 is ``"validation"``, b % 5 == 4 ``"test"``, the rest ``"train"`` (a fifth of the weeks each for
    validation and test, spread over the seasons)."""
    block = day_index // 7
    return {3: "validation", 4: "test"}.get(block % 5, "train")


def start_days(timestamps: pd.DatetimeIndex, days: str, *, n_steps: int, step_minutes: int) -> list[pd.Timestamp]:
    """The days (midnight, UTC) a scenario of ``n_steps`` may start on (at `DEFAULT_START_HOUR`) within ``days``:
    a split of `DAY_SPLITS` (every day the scenario spans is in the split, so none is shared between splits), a
    date, or an inclusive range ``first:last`` (the scenario starts in the range and may run past its end)."""
    first_day = timestamps[0].normalize()
    last_time = timestamps[-1] + pd.Timedelta(minutes=step_minutes)
    span = pd.Timedelta(hours=DEFAULT_START_HOUR, minutes=n_steps * step_minutes)
    span_days = int(np.ceil(span / pd.Timedelta(days=1)))
    every = pd.date_range(first_day, timestamps[-1].normalize(), freq="D")
    fits = [d for d in every if d + span <= last_time]
    if days in DAY_SPLITS:
        index = {d: int((d - first_day) / pd.Timedelta(days=1)) for d in fits}
        chosen = [d for d in fits if all(day_split(index[d] + k) == days for k in range(span_days))]
    else:
        try:
            bounds = [pd.Timestamp(part.strip(), tz="UTC") for part in days.split(":")]
        except ValueError as exc:
            raise ScenarioError(f"days must be a date, a range first:last or one of {', '.join(DAY_SPLITS)}; "
                                f"got {days!r} ({exc})") from exc  # fmt: skip
        if len(bounds) not in (1, 2) or bounds[0] > bounds[-1]:
            raise ScenarioError(f"days must be a date or a range first:last with first <= last, got {days!r}")
        chosen = [d for d in fits if bounds[0] <= d <= bounds[-1]]
    if not chosen:
        raise ScenarioError(
            f"no {n_steps}-step scenario starts within days {days!r} of the data "
            f"({timestamps[0]:%Y-%m-%d} to {timestamps[-1]:%Y-%m-%d})"
        )
    return chosen


def generate_many(feeder: str | feeders.Feeder, *, count: int, seed: int, **options: Any) -> list[Scenario]:
    """``count`` scenarios with seeds derived from ``seed`` (scenario k uses seed * 100_003 + k)."""
    feeder = feeders.load(feeder) if isinstance(feeder, str) else feeder
    return [generate(feeder, seed=seed * 100_003 + k, **options) for k in range(count)]
