"""Scenarios: the exogenous inputs of one episode (loads, PV, prices, EV sessions), reproducible from a seed.

A scenario is plain data. It serialises to ``.npz`` and back bit-exactly (`save_scenarios`/`load_scenarios`),
so an evaluation set can be frozen and replayed.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import numpy as np
import pandas as pd

from simulator.physics import feeders, grids, measured, timeseries
from simulator.physics.elaad import ARRIVALS, PRICES, elaadnl_sessions, nl_day_ahead_prices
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
_FORMAT_VERSION = 2
"""2: per-session battery capacity and charge / discharge limits (mixed fleets); version-1 files are read too."""


class ScenarioError(ValueError):
    """Scenario data that the simulator cannot run, with what is wrong."""


@dataclass(frozen=True, eq=False)
class Scenario:
    """One episode's exogenous inputs on a feeder with ``n_chargers`` ports (one EV at a time per port)."""

    feeder: str
    start: pd.Timestamp
    step_minutes: int
    load_kw: np.ndarray
    """Active load per bus [T, n_buses] in kW, load multiplier applied."""
    load_kvar: np.ndarray
    """Reactive load per bus [T, n_buses] in kvar, load multiplier applied."""
    pv_kw: np.ndarray
    """PV generation per bus [T, n_buses] in kW."""
    price_charge_eur_mwh: np.ndarray
    """Price paid for charging [T]."""
    price_discharge_eur_mwh: np.ndarray
    """Price earned for discharging [T]."""
    charger_bus: np.ndarray
    """Bus index of each port [n_chargers]."""
    session_charger: np.ndarray
    session_arrival: np.ndarray
    """Step at which each session's EV is first connected."""
    session_departure: np.ndarray
    """Step at which it has left (connected for arrival .. departure - 1)."""
    session_energy_kwh: np.ndarray
    """Battery energy at arrival."""
    ev: EVParameters = field(default_factory=EVParameters)
    load_multiplier: float = 1.0
    seed: int | None = None
    session_capacity_kwh: np.ndarray | None = None
    """Each session's battery capacity; None (or a copy of it): the fleet's `EVParameters` for every EV."""
    session_max_charge_kw: np.ndarray | None = None
    """Each session's charging limit (its EV's and the charger's lower one); None: the charger's."""
    session_max_discharge_kw: np.ndarray | None = None
    """Each session's discharging limit; None: the charger's."""

    def __post_init__(self) -> None:
        n = self.session_charger.shape[0]
        defaults = {
            "session_capacity_kwh": self.ev.capacity_kwh,
            "session_max_charge_kw": self.ev.max_charge_kw,
            "session_max_discharge_kw": self.ev.max_discharge_kw,
        }
        for name, value in defaults.items():  # frozen: filled once, so every session has its EV's numbers
            if getattr(self, name) is None:
                object.__setattr__(self, name, np.full(n, value, dtype=np.float64))
        self.validate()

    @property
    def homogeneous(self) -> bool:
        """Whether every EV is the fleet's `EVParameters` (the paper's setting)."""
        assert self.session_capacity_kwh is not None and self.session_max_charge_kw is not None
        assert self.session_max_discharge_kw is not None
        return bool(
            np.all(self.session_capacity_kwh == self.ev.capacity_kwh)
            and np.all(self.session_max_charge_kw == self.ev.max_charge_kw)
            and np.all(self.session_max_discharge_kw == self.ev.max_discharge_kw)
        )

    @property
    def n_steps(self) -> int:
        """Steps of the scenario."""
        return int(self.load_kw.shape[0])

    @property
    def n_chargers(self) -> int:
        """Charging ports."""
        return int(self.charger_bus.shape[0])

    @property
    def n_sessions(self) -> int:
        """EV sessions."""
        return int(self.session_charger.shape[0])

    @property
    def timestamps(self) -> pd.DatetimeIndex:
        """Start of every step (UTC)."""
        return pd.date_range(self.start, periods=self.n_steps, freq=f"{self.step_minutes}min")

    def sessions(self) -> list[Session]:
        """The EV sessions as records."""
        assert self.session_capacity_kwh is not None and self.session_max_charge_kw is not None
        assert self.session_max_discharge_kw is not None
        return [
            Session(int(c), int(a), int(d), float(e), float(cap), float(pc), float(pd_))
            for c, a, d, e, cap, pc, pd_ in zip(
                self.session_charger,
                self.session_arrival,
                self.session_departure,
                self.session_energy_kwh,
                self.session_capacity_kwh,
                self.session_max_charge_kw,
                self.session_max_discharge_kw,
                strict=True,
            )
        ]

    def validate(self) -> None:
        """Raise `ScenarioError` for inconsistent arrays."""
        t, n = self.load_kw.shape
        for name in ("load_kvar", "pv_kw"):
            if getattr(self, name).shape != (t, n):
                raise ScenarioError(f"{name} has shape {getattr(self, name).shape}, expected {(t, n)}")
        for name in ("price_charge_eur_mwh", "price_discharge_eur_mwh"):
            if getattr(self, name).shape != (t,):
                raise ScenarioError(f"{name} has shape {getattr(self, name).shape}, expected {(t,)}")
        for name in ("load_kw", "load_kvar", "pv_kw", "price_charge_eur_mwh", "price_discharge_eur_mwh"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ScenarioError(f"{name} contains NaN or inf")
        if np.any(self.pv_kw < 0):
            raise ScenarioError("pv_kw must be >= 0")
        if np.any((self.charger_bus < 1) | (self.charger_bus >= n)):
            raise ScenarioError(f"charger_bus must index non-slack buses 1..{n - 1}")
        if not np.isfinite(self.load_multiplier) or self.load_multiplier < 0:
            raise ScenarioError(f"load_multiplier must be finite and >= 0, got {self.load_multiplier}")
        per_session = (self.session_capacity_kwh, self.session_max_charge_kw, self.session_max_discharge_kw)
        for name, values in zip(("session_capacity_kwh", "session_max_charge_kw", "session_max_discharge_kw"),
                                per_session, strict=True):  # fmt: skip
            if values is None or values.shape != self.session_charger.shape:
                raise ScenarioError(f"{name} needs one value per session")
            if not np.all(np.isfinite(values)) or np.any(values < 0):
                raise ScenarioError(f"{name} must be finite and >= 0")
        assert self.session_capacity_kwh is not None
        if np.any(self.session_capacity_kwh <= self.ev.min_energy_kwh):
            raise ScenarioError(f"every battery must hold more than the V2G floor of {self.ev.min_energy_kwh} kWh")
        order = np.lexsort((self.session_arrival, self.session_charger))
        previous_charger, previous_departure = -1, -1
        for k in order:
            charger, arrival = int(self.session_charger[k]), int(self.session_arrival[k])
            departure, energy = int(self.session_departure[k]), float(self.session_energy_kwh[k])
            where = f"session {k} (charger {charger}, steps {arrival}-{departure})"
            if not 0 <= charger < self.n_chargers:
                raise ScenarioError(f"{where}: unknown charger; ports are 0..{self.n_chargers - 1}")
            if not 0 <= arrival < departure <= t:
                raise ScenarioError(f"{where}: need 0 <= arrival < departure <= {t}")
            capacity = float(self.session_capacity_kwh[k])
            if not (np.isfinite(energy) and 0 <= energy <= capacity):
                raise ScenarioError(f"{where}: arrival energy {energy} kWh outside [0, {capacity}]")
            if charger == previous_charger and arrival < previous_departure:
                raise ScenarioError(f"{where}: overlaps the previous session on the same charger")
            previous_charger, previous_departure = charger, departure

    def dense_sessions(self) -> dict[str, np.ndarray]:
        """Per-step, per-port arrays [T, n_chargers]: present, arriving, arrival energy, departure step, and the
        connected EV's capacity and charge / discharge limits (the fleet's `EVParameters` at empty ports)."""
        t, ports = self.n_steps, self.n_chargers
        present = np.zeros((t, ports), dtype=bool)
        arriving = np.zeros((t, ports), dtype=bool)
        arrival_energy = np.zeros((t, ports))
        departure = np.zeros((t, ports), dtype=np.int64)
        capacity = np.full((t, ports), self.ev.capacity_kwh)
        max_charge = np.full((t, ports), self.ev.max_charge_kw)
        max_discharge = np.full((t, ports), self.ev.max_discharge_kw)
        for session in self.sessions():
            charger, arrival, leave = session.charger, session.arrival_step, session.departure_step
            present[arrival:leave, charger] = True
            departure[arrival:leave, charger] = leave
            arriving[arrival, charger] = True
            arrival_energy[arrival, charger] = session.arrival_energy_kwh
            capacity[arrival:leave, charger] = session.capacity_kwh
            max_charge[arrival:leave, charger] = session.max_charge_kw
            max_discharge[arrival:leave, charger] = session.max_discharge_kw
        return {
            "present": present,
            "arriving": arriving,
            "arrival_energy": arrival_energy,
            "departure": departure,
            "capacity_kwh": capacity,
            "max_charge_kw": max_charge,
            "max_discharge_kw": max_discharge,
        }

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The scenario as named arrays (for .npz files)."""
        arrays = {
            name: getattr(self, name)
            for name in (
                "load_kw",
                "load_kvar",
                "pv_kw",
                "price_charge_eur_mwh",
                "price_discharge_eur_mwh",
                "charger_bus",
                "session_charger",
                "session_arrival",
                "session_departure",
                "session_energy_kwh",
                "session_capacity_kwh",
                "session_max_charge_kw",
                "session_max_discharge_kw",
            )
        }
        meta = {
            "version": _FORMAT_VERSION,
            "feeder": self.feeder,
            "start": self.start.isoformat(),
            "step_minutes": self.step_minutes,
            "ev": asdict(self.ev),
            "load_multiplier": self.load_multiplier,
            "seed": self.seed,
        }
        arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray]) -> Scenario:
        """The inverse of `to_arrays`."""
        meta = json.loads(bytes(arrays["meta"]).decode())
        if meta.get("version") == 1:  # before per-EV fleets: every EV is the file's EVParameters (filled below)
            meta["version"] = _FORMAT_VERSION
        if meta.get("version") != _FORMAT_VERSION:
            raise ScenarioError(f"unsupported scenario format version {meta.get('version')}")
        fields = {k: np.array(v) for k, v in arrays.items() if k != "meta"}
        return cls(
            feeder=meta["feeder"],
            start=pd.Timestamp(meta["start"]),
            step_minutes=int(meta["step_minutes"]),
            ev=EVParameters(**meta["ev"]),
            load_multiplier=float(meta["load_multiplier"]),
            seed=meta["seed"],
            **fields,
        )

    def with_sessions(self, sessions: Sequence[Session]) -> Scenario:
        """The same grid inputs with other EV sessions (e.g. real ones from `fleet.sessions_from_csv`)."""
        return Scenario(
            feeder=self.feeder,
            start=self.start,
            step_minutes=self.step_minutes,
            load_kw=self.load_kw,
            load_kvar=self.load_kvar,
            pv_kw=self.pv_kw,
            price_charge_eur_mwh=self.price_charge_eur_mwh,
            price_discharge_eur_mwh=self.price_discharge_eur_mwh,
            charger_bus=self.charger_bus,
            ev=self.ev,
            load_multiplier=self.load_multiplier,
            seed=self.seed,
            **_session_columns(sessions, self.ev),
        )


def _session_columns(sessions: Sequence[Session], ev: EVParameters | None = None) -> dict[str, Any]:
    ev = ev or EVParameters()
    columns: dict[str, Any] = {
        "session_charger": np.array([s.charger for s in sessions], dtype=np.int64),
        "session_arrival": np.array([s.arrival_step for s in sessions], dtype=np.int64),
        "session_departure": np.array([s.departure_step for s in sessions], dtype=np.int64),
        "session_energy_kwh": np.array([s.arrival_energy_kwh for s in sessions], dtype=np.float64),
    }
    per_ev = {
        "session_capacity_kwh": ("capacity_kwh", ev.capacity_kwh),
        "session_max_charge_kw": ("max_charge_kw", ev.max_charge_kw),
        "session_max_discharge_kw": ("max_discharge_kw", ev.max_discharge_kw),
    }
    for column, (name, default) in per_ev.items():
        values = [getattr(s, name) for s in sessions]
        columns[column] = np.array([default if v is None else v for v in values], dtype=np.float64)
    return columns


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
    if fleet not in FLEETS:
        raise ScenarioError(f"fleet must be one of {', '.join(FLEETS)}, got {fleet!r}")
    if arrivals not in ARRIVALS:
        raise ScenarioError(f"arrivals must be one of {', '.join(ARRIVALS)}, got {arrivals!r}")
    if prices not in PRICES:
        raise ScenarioError(f"prices must be one of {', '.join(PRICES)}, got {prices!r}")
    feeder = feeders.load(feeder) if isinstance(feeder, str) else feeder
    if load_multiplier is None:
        load_multiplier = default_load_multiplier(feeder.name)
    ev = ev or EVParameters()
    model = model or SessionModel()
    if n_steps < 1:
        raise ScenarioError(f"n_steps must be >= 1, got {n_steps}")
    if not np.isfinite(load_multiplier) or load_multiplier < 0:
        raise ScenarioError(f"load_multiplier must be finite and >= 0, got {load_multiplier}")
    if profiles not in PROFILES and not profiles.startswith(measured.PREFIX):
        raise ScenarioError(f"profiles must be one of {', '.join(PROFILES)} or measured:<path>, got {profiles!r}")
    if profiles.startswith(measured.PREFIX):
        try:
            series = measured.series_for(profiles, feeder)
        except measured.MeasuredSeriesError as exc:
            raise ScenarioError(str(exc)) from exc
        days = days or f"{series.timestamps[0]:%Y-%m-%d}:{series.timestamps[-1]:%Y-%m-%d}"  # the whole file
    elif profiles == "simbench":
        if not feeder.name.startswith("simbench:"):
            raise ScenarioError(f"profiles simbench needs a simbench:<code> feeder, got {feeder.name!r}")
        series = timeseries.simbench_series(feeder)
        days = days or "train"
    else:
        series = timeseries.for_feeder(feeder)
    rng = np.random.default_rng(seed)
    step_minutes = timeseries.STEP_MINUTES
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
    begin = begin.tz_localize("UTC") if begin.tzinfo is None else begin
    first = int(series.timestamps.searchsorted(begin))
    if first + n_steps > len(series) or series.timestamps[first] != begin:
        raise ScenarioError(f"no {n_steps} steps of data from {begin}")
    rows = slice(first, first + n_steps)
    if arrivals == "elaadnl":
        sessions = elaadnl_sessions(
            rng, n_chargers=n_chargers, n_steps=n_steps, start=begin, step_minutes=step_minutes, ev=ev
        )
    else:
        sessions = generate_sessions(
            rng, n_chargers=n_chargers, n_steps=n_steps, start=begin, step_minutes=step_minutes, model=model, ev=ev
        )
    if fleet == "mixed":
        models = draw_models(np.random.default_rng([seed, 0x4D495844]), len(sessions), ev_models())
        sessions = [
            replace(
                s,
                arrival_energy_kwh=s.arrival_energy_kwh / ev.capacity_kwh * m.capacity_kwh,
                capacity_kwh=m.capacity_kwh,
                max_charge_kw=min(m.max_charge_kw, ev.max_charge_kw),
                max_discharge_kw=min(m.max_discharge_kw, ev.max_discharge_kw),
            )
            for s, m in zip(sessions, models, strict=True)
        ]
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
        **_session_columns(sessions, ev),
    )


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


def save_scenarios(path: str | os.PathLike[str], scenarios: Sequence[Scenario]) -> None:
    """Freeze a list of scenarios into one ``.npz`` file."""
    arrays: dict[str, Any] = {}
    for k, scenario in enumerate(scenarios):
        arrays.update({f"{k}/{name}": value for name, value in scenario.to_arrays().items()})
    arrays["count"] = np.array(len(scenarios))
    with open(path, "wb") as handle:
        np.savez(handle, **arrays)


def load_scenarios(path: str | os.PathLike[str]) -> list[Scenario]:
    """The scenarios frozen by `save_scenarios`, bit-exact."""
    try:
        with np.load(path) as data:
            count = int(data["count"])
            return [
                Scenario.from_arrays({key.split("/", 1)[1]: data[key] for key in data.files if key.startswith(f"{k}/")})
                for k in range(count)
            ]
    except (OSError, KeyError, ValueError) as exc:
        if isinstance(exc, ScenarioError):
            raise
        raise ScenarioError(f"cannot read scenario file {os.fspath(path)!r}: {exc}") from exc
