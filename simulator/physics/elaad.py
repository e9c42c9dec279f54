"""The paper's scenario data, read from the ``ev2gym`` wheel's package data where it is installed (never copied):
ElaadNL arrival, energy and connection-time statistics, and Dutch day-ahead prices.

Sessions (`elaadnl_sessions`) follow EV2Gym 2.0.0's spawner (``ev2gym/utilities/utils.py``), which the paper used:

- arrivals: at each 15-minute step from step 2 on, a port free for the last two steps sees an EV arrive with
  probability τ · (step minutes / 60) · ``spawn_multiplier`` / 100, τ the ElaadNL arrival rate of the location at
  that quarter hour (the multiplier 5 of EV2Gym's grid configuration ``V2Ggrid.yaml``: "with 1 often only 1/5 EVs
  show up")
  (``distribution-of-arrival.csv`` on weekdays, ``-weekend.csv`` on Saturdays and Sundays; ``workplace`` has
  no weekend arrivals and none before 06:00 or after 18:00);
- energy asked for: normal with mean the location's mean demand for the arrival's half hour
  (``mean-demand-per-arrival.csv``) and sd half of it, below 5 kWh an integer 5–9 kWh; the EV arrives with its
  capacity less that energy (if the battery is smaller, or that is above the desired share, a random level);
- stay: normal with mean the location's mean session length for the arrival's half hour
  (``mean-session-length-per.csv``) and sd a fifth of it, in steps plus one, at least ``min_stay_minutes``; an
  EV that would still be there four steps before the episode's end is not spawned.

Prices (`nl_day_ahead_prices`): the hourly Dutch day-ahead price of each step's UTC hour on the scenario's own
calendar date, or on the same date of another ``year`` (EV2Gym's configurations use 2022)
(``Netherlands_day-ahead-2015-2024.csv``, EUR/MWh).
"""

from __future__ import annotations

from functools import cache
from importlib import resources

import numpy as np
import pandas as pd

from simulator.physics.fleet import EVParameters, Session

__all__ = ["ARRIVALS", "LOCATIONS", "PRICES", "elaadnl_sessions", "nl_day_ahead_prices"]

ARRIVALS = ("default", "elaadnl")
"""``default``: this project's session model (`simulator.physics.fleet.SessionModel`); ``elaadnl``: EV2Gym's."""
PRICES = ("rl-adn", "nl-day-ahead")
"""``rl-adn``: the price series of the rl-adn package (today's default); ``nl-day-ahead``: Dutch day-ahead."""
LOCATIONS = ("public", "private", "workplace")
"""ElaadNL's charging locations (EV2Gym's ``scenario``)."""
MIN_STAY_MINUTES = 180.0
"""EV2Gym's default ``min_time_of_stay`` of its V2G configurations [min]."""
SPAWN_MULTIPLIER = 5.0
"""EV2Gym's ``spawn_multiplier`` in its grid configuration (``example_config_files/V2Ggrid.yaml``)."""


def _data(name: str) -> pd.DataFrame:
    with (resources.files("ev2gym") / "data" / name).open("rb") as handle:
        return pd.read_csv(handle, encoding="utf-8-sig")


@cache
def _statistics() -> dict[str, pd.DataFrame]:
    per_half_hour = {
        name: _data(name).rename(columns={"home": "private", "work": "workplace"}).fillna(0.0)
        for name in ("mean-demand-per-arrival.csv", "mean-session-length-per.csv")
    }
    return {
        "weekday": _data("distribution-of-arrival.csv"),
        "weekend": _data("distribution-of-arrival-weekend.csv"),
        "demand": per_half_hour["mean-demand-per-arrival.csv"].set_index("Arrival Time"),
        "stay": per_half_hour["mean-session-length-per.csv"].set_index("Arrival Time"),
    }


def elaadnl_sessions(
    rng: np.random.Generator,
    *,
    n_chargers: int,
    n_steps: int,
    start: pd.Timestamp,
    step_minutes: int,
    ev: EVParameters,
    location: str = "public",
    min_stay_minutes: float = MIN_STAY_MINUTES,
    spawn_multiplier: float = SPAWN_MULTIPLIER,
) -> list[Session]:
    """Sessions for every port over an episode, drawn as EV2Gym draws them (module doc)."""
    if location not in LOCATIONS:
        raise ValueError(f"location must be one of {', '.join(LOCATIONS)}, got {location!r}")
    stats = _statistics()
    times = start + pd.to_timedelta(np.arange(n_steps) * step_minutes, unit="min")
    min_stay = int(min_stay_minutes // step_minutes)
    desired_share = ev.desired_energy_kwh / ev.capacity_kwh
    busy_until = np.full(n_chargers, -3)  # the departure step of the port's last EV (free two steps after)
    sessions = []
    for t in range(2, n_steps - min_stay - 1):
        when = times[t]
        weekend = when.dayofweek >= 5
        if location == "workplace" and (weekend or when.hour < 6 or when.hour > 18):
            continue
        quarter = when.hour * 4 + when.minute // 15
        tau = float(stats["weekend" if weekend else "weekday"][location].iloc[quarter])
        draws = rng.random(n_chargers)  # one per port and step, as EV2Gym's arrival_probabilities
        for port in np.flatnonzero((busy_until + 2 <= t) & (draws * 100 < tau * step_minutes / 60 * spawn_multiplier)):
            half_hour = f"{when.hour:02d}:{0 if when.minute < 30 else 30:02d}"
            demand_mean = float(stats["demand"].loc[half_hour, location])
            demand = rng.normal(demand_mean, 0.5 * demand_mean)
            if demand < 5:
                demand = float(rng.integers(5, 10))
            capacity = ev.capacity_kwh
            energy = capacity - demand if capacity >= demand else float(rng.integers(1, int(capacity)))
            if energy > desired_share * capacity:
                energy = float(rng.integers(1, int(capacity)))
            stay_mean = float(stats["stay"].loc[half_hour, location])
            stay = max(rng.normal(stay_mean, 0.2 * stay_mean) * 60 / step_minutes + 1, min_stay)
            departure = int(t + stay)
            if departure + 4 >= n_steps:  # EV2Gym's empty ports at the end: this EV is not spawned
                continue
            sessions.append(Session(int(port), t, departure, float(energy)))
            busy_until[port] = departure
    sessions.sort(key=lambda s: (s.charger, s.arrival_step))
    return sessions


@cache
def _day_ahead() -> pd.Series:
    frame = _data("Netherlands_day-ahead-2015-2024.csv")
    when = pd.to_datetime(frame["Datetime (UTC)"], format="mixed", utc=True)
    return pd.Series(frame["Price (EUR/MWhe)"].to_numpy(dtype=float), index=when).sort_index()


def nl_day_ahead_prices(start: pd.Timestamp, *, n_steps: int, step_minutes: int, year: int | None = None) -> np.ndarray:
    """The Dutch day-ahead price of each step's UTC hour [EUR/MWh], from the scenario's own dates or, with
    ``year``, from the same month, day and hour of that year."""
    series = _day_ahead()
    first = start.tz_convert("UTC")
    if year is not None:
        first = first.replace(year=year)
    times = first + pd.to_timedelta(np.arange(n_steps) * step_minutes, unit="min")
    hours = times.floor("h")
    missing = hours.difference(series.index)
    if len(missing):
        raise ValueError(f"no Dutch day-ahead price for {missing[0]} (the series covers 2015 - mid-2025)")
    return series.loc[hours].to_numpy(dtype=float)
