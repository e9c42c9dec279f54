"""The EV fleet: charger layout, EV parameters, a statistical session model and a CSV loader for real sessions.

Session model (public charging, one EV at a time per port; parameters in `SessionModel`):

- arrivals: per idle port, a non-homogeneous Poisson process whose hourly rate follows a weekday or weekend
  profile shaped like ElaadNL public-charging arrivals (weekday peaks 08-09 h and 17-18 h, weekend a broad
  midday hump), scaled so that a port sees ``sessions_per_day`` arrivals per day on average;
- stays: log-normal, median ``stay_median_h`` with log-sd ``stay_sigma``, at least ``min_stay_minutes``
  (ElaadNL's public sessions have a median connection time of about 6 h with a long tail);
- energy at arrival: SoC ~ Beta(``arrival_soc_alpha``, ``arrival_soc_beta``), mean 0.5 by default, so an EV
  wants about 35 kWh to be full. ElaadNL sessions charge less (median about 10 kWh) because real users do not
  all ask for a full battery; the paper's setting (desired energy = full, No Charging at about 52 % satisfaction)
  is what is reproduced here.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from simulator.physics.feeders import Feeder

__all__ = [
    "FLEETS",
    "EVModel",
    "EVParameters",
    "Session",
    "SessionModel",
    "charger_buses",
    "draw_models",
    "ev_models",
    "generate_sessions",
    "sessions_from_csv",
]

FLEETS = ("homogeneous", "mixed")
"""``homogeneous``: every EV is `EVParameters` (the paper's setting); ``mixed``: each EV a model of `ev_models`,
drawn by registrations."""

# Relative arrival intensity per hour of day (index 0 = 00:00-01:00), ElaadNL-like public charging.
WEEKDAY_ARRIVAL_PROFILE = (
    0.10,
    0.05,
    0.03,
    0.03,
    0.05,
    0.15,
    0.45,
    1.10,
    1.60,
    1.40,
    1.00,
    0.85,
    0.85,
    0.90,
    0.90,
    1.00,
    1.20,
    1.40,
    1.30,
    1.00,
    0.75,
    0.50,
    0.30,
    0.20,
)
WEEKEND_ARRIVAL_PROFILE = (
    0.15,
    0.08,
    0.05,
    0.04,
    0.04,
    0.06,
    0.15,
    0.35,
    0.65,
    0.95,
    1.20,
    1.35,
    1.40,
    1.40,
    1.35,
    1.30,
    1.25,
    1.15,
    1.00,
    0.85,
    0.65,
    0.45,
    0.30,
    0.20,
)


@dataclass(frozen=True)
class EVParameters:
    """Battery and charger limits, homogeneous over the fleet (the paper's setting)."""

    capacity_kwh: float = 70.0
    """Usable battery capacity."""
    min_energy_kwh: float = 15.0
    """V2G floor: discharging stops at this energy (charging from below it is allowed)."""
    desired_energy_kwh: float = 70.0
    """Energy the user wants at departure."""
    max_charge_kw: float = 22.0
    """Charger limit when charging."""
    max_discharge_kw: float = 22.0
    """Charger limit when discharging (V2G)."""
    efficiency: float = 1.0
    """One-way efficiency: charging stores p·dt·eta, discharging drains p·dt/eta."""

    def __post_init__(self) -> None:
        if not 0 < self.efficiency <= 1:
            raise ValueError(f"efficiency must be in (0, 1], got {self.efficiency}")
        if not 0 <= self.min_energy_kwh < self.capacity_kwh:
            raise ValueError(f"need 0 <= min_energy_kwh < capacity_kwh, got {self.min_energy_kwh}, {self.capacity_kwh}")
        if not 0 < self.desired_energy_kwh <= self.capacity_kwh:
            raise ValueError(f"desired_energy_kwh must be in (0, capacity], got {self.desired_energy_kwh}")
        if self.max_charge_kw < 0 or self.max_discharge_kw < 0:
            raise ValueError("charger limits must be >= 0")


@dataclass(frozen=True)
class EVModel:
    """One EV model of a mixed fleet (EV2Gym's field-data specifications)."""

    name: str
    registrations: int
    """Registrations in the Netherlands: the model's weight in a mixed fleet."""
    capacity_kwh: float
    max_charge_kw: float
    """AC charging limit (the chargers here are AC)."""
    max_discharge_kw: float
    """AC discharging limit (V2G)."""


EV_SPECS = "ev_specs_v2g_enabled2024.json"
"""The V2G-capable models the paper's simulator ships (package data of the ``ev2gym`` wheel)."""


def ev_models(specs: str = EV_SPECS) -> tuple[EVModel, ...]:
    """The EV models of ``ev2gym``'s package data ``ev2gym/data/<specs>``, read where the wheel installed them (no
    copy in this repository); their capacity and AC charge and discharge limits."""
    import json
    from importlib import resources

    rows = json.loads((resources.files("ev2gym") / "data" / specs).read_text())
    return tuple(
        EVModel(
            name,
            int(row["number_of_registrations"]),
            float(row["battery_capacity"]),
            float(row["max_ac_charge_power"]),
            float(row.get("max_ac_discharge_power", 0.0)),
        )
        for name, row in rows.items()
    )


def draw_models(rng: np.random.Generator, count: int, models: tuple[EVModel, ...]) -> list[EVModel]:
    """``count`` EV models drawn with probability proportional to their registrations."""
    weights = np.array([m.registrations for m in models], dtype=float)
    picks = rng.choice(len(models), size=count, p=weights / weights.sum())
    return [models[int(k)] for k in picks]


@dataclass(frozen=True)
class SessionModel:
    """Statistical model of public-charging sessions (see the module doc)."""

    sessions_per_day: float = 1.0
    """Mean arrivals per port per day while the port is free."""
    stay_median_h: float = 6.0
    """Median connection time."""
    stay_sigma: float = 0.55
    """Log-sd of the connection time."""
    min_stay_minutes: float = 200.0
    """Shortest stay; long enough for a full charge from empty at 22 kW."""
    max_stay_h: float = 30.0
    """Longest stay."""
    arrival_soc_alpha: float = 4.0
    """Beta distribution of the SoC at arrival."""
    arrival_soc_beta: float = 4.0
    weekday_profile: tuple[float, ...] = field(default=WEEKDAY_ARRIVAL_PROFILE)
    weekend_profile: tuple[float, ...] = field(default=WEEKEND_ARRIVAL_PROFILE)
    first_arrival_step: int = 2
    """No arrivals before this step."""
    departure_margin_steps: int = 4
    """Every EV leaves at least this many steps before the end of the episode."""

    def __post_init__(self) -> None:
        if self.sessions_per_day <= 0 or self.stay_median_h <= 0 or self.stay_sigma < 0:
            raise ValueError("sessions_per_day and stay_median_h must be > 0, stay_sigma >= 0")
        if len(self.weekday_profile) != 24 or len(self.weekend_profile) != 24:
            raise ValueError("arrival profiles need 24 hourly values")


@dataclass(frozen=True)
class Session:
    """One EV's stay at one port: connected for steps arrival_step .. departure_step - 1."""

    charger: int
    arrival_step: int
    departure_step: int
    arrival_energy_kwh: float
    capacity_kwh: float | None = None
    """This EV's battery (None: the fleet's `EVParameters`)."""
    max_charge_kw: float | None = None
    """This EV's charging limit (None: the charger's)."""
    max_discharge_kw: float | None = None
    """This EV's discharging limit (None: the charger's)."""


def charger_buses(feeder: Feeder, n_chargers: int) -> np.ndarray:
    """Bus index of each charger, by the feeder's ``charger_placement`` rule (the same ports in every scenario).

    - ``"even"`` (the paper's feeders): spread evenly over the non-slack buses, earlier buses get the extra ones;
    - ``"load"`` (imported grids): at the buses with load, in proportion to their nominal (peak) load ``pd_kw``,
      by largest remainders (Hamilton's apportionment; ties to the lower bus index), so a household bus of a
      SimBench LV grid gets about one charger per household of its size and a bus without load gets none.
    """
    if n_chargers < 1:
        raise ValueError(f"n_chargers must be >= 1, got {n_chargers}")
    buses = feeder.n_buses - 1
    if feeder.charger_placement == "load":
        weight = np.clip(np.asarray(feeder.pd_kw[1:], dtype=float), 0.0, None)
        if weight.sum() > 0:
            quota = n_chargers * weight / weight.sum()
            per_bus = np.floor(quota).astype(np.int64)
            remainder = quota - per_bus
            order = np.lexsort((np.arange(buses), -remainder))
            per_bus[order[: n_chargers - int(per_bus.sum())]] += 1
            return np.repeat(np.arange(1, feeder.n_buses), per_bus)
    per_bus = np.full(buses, n_chargers // buses)
    per_bus[: n_chargers % buses] += 1
    return np.repeat(np.arange(1, feeder.n_buses), per_bus)


def generate_sessions(
    rng: np.random.Generator,
    *,
    n_chargers: int,
    n_steps: int,
    start: pd.Timestamp,
    step_minutes: int,
    model: SessionModel,
    ev: EVParameters,
) -> list[Session]:
    """Draw sessions for every port over an episode, port by port."""
    steps_per_hour = 60 // step_minutes
    hours = start + pd.to_timedelta(np.arange(n_steps) * step_minutes, unit="min")
    weekday = np.asarray(model.weekday_profile) / np.mean(model.weekday_profile)
    weekend = np.asarray(model.weekend_profile) / np.mean(model.weekend_profile)
    profile = np.where(hours.dayofweek < 5, weekday[hours.hour], weekend[hours.hour])
    arrival_probability = 1 - np.exp(-model.sessions_per_day / 24 / steps_per_hour * profile)
    min_stay = int(np.ceil(model.min_stay_minutes / step_minutes))
    last_departure = n_steps - model.departure_margin_steps
    sessions = []
    for charger in range(n_chargers):
        step = model.first_arrival_step
        while step < last_departure - min_stay:
            if rng.random() >= arrival_probability[step]:
                step += 1
                continue
            stay_h = min(model.max_stay_h, rng.lognormal(np.log(model.stay_median_h), model.stay_sigma))
            stay = max(min_stay, round(stay_h * steps_per_hour))
            departure = min(step + stay, last_departure)
            soc = rng.beta(model.arrival_soc_alpha, model.arrival_soc_beta)
            sessions.append(Session(charger, step, departure, float(soc * ev.capacity_kwh)))
            step = departure + 1
    return sessions


def sessions_from_csv(
    source: str | os.PathLike[str] | io.TextIOBase, *, start: pd.Timestamp, step_minutes: int
) -> list[Session]:
    """Real sessions from a CSV with columns ``charger, arrival, departure, energy``.

    ``arrival``/``departure`` are step indices or timestamps (converted to steps from ``start``, departure
    rounded up); ``energy`` is the battery energy at arrival in kWh.
    """
    frame = pd.read_csv(source)
    missing = {"charger", "arrival", "departure", "energy"} - set(frame.columns)
    if missing:
        raise ValueError(f"session CSV is missing column(s) {', '.join(sorted(missing))}")
    origin = start.tz_convert("UTC") if start.tzinfo else start.tz_localize("UTC")

    def to_step(value: object, row: int, column: str) -> float:
        number = pd.to_numeric(pd.Series([value]), errors="coerce").iloc[0]
        if pd.notna(number):
            return float(number)
        try:
            when = pd.Timestamp(str(value))
        except ValueError as exc:
            raise ValueError(f"session row {row + 1}: {column}={value!r} is neither a step nor a timestamp") from exc
        when = when.tz_convert("UTC") if when.tzinfo else when.tz_localize("UTC")
        offset = (when - origin).total_seconds() / 60 / step_minutes
        return float(np.floor(offset) if column == "arrival" else np.ceil(offset))

    steps = {
        column: [to_step(value, row, column) for row, value in enumerate(frame[column])]
        for column in ("arrival", "departure")
    }
    sessions = []
    for row in range(len(frame)):
        arrival, departure = steps["arrival"][row], steps["departure"][row]
        charger, energy = frame["charger"].iloc[row], float(frame["energy"].iloc[row])
        if not (np.isfinite(arrival) and np.isfinite(departure) and np.isfinite(energy)):
            raise ValueError(f"session row {row + 1}: arrival, departure and energy must be finite")
        sessions.append(Session(int(charger), int(arrival), int(departure), energy))
    return sessions
