"""The scenario as data: one episode's exogenous inputs (loads, PV, prices, EV sessions) on a feeder, checked when
made, serialised to ``.npz`` and back bit-exactly (`save_scenarios`/`load_scenarios`), so an evaluation set can be
frozen and replayed. How a scenario is drawn from a seed is `simulator.physics.scenario`."""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from simulator.physics.fleet import EVParameters, Session

__all__ = ["Scenario", "ScenarioError", "load_scenarios", "save_scenarios", "session_columns"]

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
            **session_columns(sessions, self.ev),
        )


def session_columns(sessions: Sequence[Session], ev: EVParameters | None = None) -> dict[str, Any]:
    """Sessions as a scenario's columns (a session without its own battery or limits gets the fleet's)."""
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
