"""Versioned message schemas. Every message carries ``schema_version``; a receiver rejects any other version.

Arrays are numpy arrays validated on arrival (one-dimensional, finite); they travel as raw bytes in a frame
(see `services.codec`). Control messages (setpoints, clock, topology) are plain JSON.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PlainValidator, model_validator

SCHEMA_VERSION = 2


def _float_array(value: Any) -> np.ndarray:
    array = np.array(value, dtype=np.float64)  # a copy: frames decode into read-only buffers
    if array.ndim != 1:
        raise ValueError(f"must be one-dimensional, got shape {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError("contains NaN or inf")
    return array


def _int_array(value: Any) -> np.ndarray:
    array = np.array(value)
    if array.ndim != 1:
        raise ValueError(f"must be one-dimensional, got shape {array.shape}")
    if array.size and not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"must hold integers, got {array.dtype}")
    return array.astype(np.int64)


FloatArray = Annotated[np.ndarray, PlainValidator(_float_array)]
IntArray = Annotated[np.ndarray, PlainValidator(_int_array)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
SetpointsSource = Literal["agent", "idle_fallback"]
"""Where a step's powers came from: the agent's setpoints, or the chargers idling without them."""
Mode = Literal["normal", "stale_feed", "safe_fallback", "grid_safe", "chargers_unreachable", "dso_limits"]
"""How the agent decided a step: with that step's feed, with an older feed, with the safe fallback (no usable
feed), grid_safe: the safe fallback because the DSO's topology changed and the policy does not fit it, or
chargers_unreachable: the service that reaches the chargers (CSMS or simulator) is gone, so nothing is steered
(0 kW everywhere) and the step is only paced; dso_limits: the DSO speaks OpenADR 3 (limits only, no network), so
every EV charges to its target within the limit in force at the site's grid connection."""


class Message(BaseModel):
    """Base of every message: a schema version, no unknown fields, immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True, use_attribute_docstrings=True)
    schema_version: Literal[2] = 2
    """`SCHEMA_VERSION`; bump both together (2: step messages carry the replay's epoch)."""
    kind: ClassVar[str]


class Topology(Message):
    """The DSO's feeder topology: branches (lines and transformers) in total ohms at their receiving bus's voltage,
    and, for a grid of several voltage levels (`simulator.physics.grids`), what that needs: each bus's nominal
    voltage, each branch's off-nominal ratio, shunts and thermal ratings, the slack's voltage. The paper's feeders
    leave those out (one level, no shunts, no ratings)."""

    kind = "topology"
    feeder: str
    n_buses: int = Field(gt=1)
    s_base_kva: FiniteFloat = Field(gt=0)
    v_base_kv: FiniteFloat = Field(gt=0)
    line_from: list[int]
    line_to: list[int]
    r_ohm: list[FiniteFloat]
    x_ohm: list[FiniteFloat]
    bus_vn_kv: list[FiniteFloat] | None = None
    """Nominal voltage of each bus [kV]; None: ``v_base_kv`` everywhere."""
    tap_ratio: list[FiniteFloat] | None = None
    """Off-nominal ratio of each branch at its sending end; None: 1."""
    branch_shunt_pu: list[tuple[FiniteFloat, FiniteFloat, FiniteFloat, FiniteFloat]] | None = None
    """Per branch (g, b) at the sending end and (g, b) at the receiving end, p.u. on the system base; None: 0."""
    bus_shunt_pu: list[tuple[FiniteFloat, FiniteFloat]] | None = None
    """Per bus (g, b) p.u.; None: 0."""
    rating_from_ka: list[FiniteFloat | None] | None = None
    """Each branch's rated current at its sending end [kA] (None: unrated); None: no ratings at all."""
    rating_to_ka: list[FiniteFloat | None] | None = None
    """The same at its receiving end [kA]."""
    branch_names: list[str] | None = None
    """What each branch is in the DSO's model (``line 12``, ``trafo 0``)."""
    slack_vm_pu: FiniteFloat = 1.0
    """The voltage the substation holds [p.u.]."""


class StepMessage(Message):
    """A message about one step of the simulated clock."""

    epoch: str = Field(min_length=1, max_length=64)
    """The replay this step belongs to, chosen by the simulator when it starts one (`services.streams`)."""
    step: int = Field(ge=0)
    """Step index since the start of the replay (0-based)."""
    time: datetime
    """Start of the interval (UTC)."""


class SiteEvs(BaseModel):
    """The site's EVs as the scenario has them (`simulator.physics.fleet.EVParameters`, field for field): what
    the CSMS takes a session that states nothing over OCPP to be, so that the agent observes the same fleet over
    OCPP as over zenoh."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    capacity_kwh: FiniteFloat = Field(gt=0)
    min_energy_kwh: FiniteFloat = Field(ge=0)
    desired_energy_kwh: FiniteFloat = Field(gt=0)
    max_charge_kw: FiniteFloat = Field(ge=0)
    max_discharge_kw: FiniteFloat = Field(ge=0)
    efficiency: FiniteFloat = Field(gt=0, le=1)


class Clock(StepMessage):
    """The simulated clock: announces a step before it happens."""

    kind = "clock"
    site: str
    n_steps: int = Field(gt=0)
    step_minutes: int = Field(gt=0)
    ev: SiteEvs | None = None
    """The site's EVs (the simulator's scenario; None from a clock that does not say)."""


class FeedStep(StepMessage):
    """One step of the DSO feed: bus loads [kW, kvar], PV [kW] and prices [EUR/MWh]."""

    kind = "feed_step"
    feeder: str
    price_charge_eur_mwh: FiniteFloat
    price_discharge_eur_mwh: FiniteFloat
    load_kw: FloatArray
    load_kvar: FloatArray
    pv_kw: FloatArray
    published_ns: int = Field(ge=0)
    """time.time_ns() when the feed published the step (for end-to-end latency)."""

    @model_validator(mode="after")
    def _consistent(self) -> FeedStep:
        sizes = {self.load_kw.size, self.load_kvar.size, self.pv_kw.size}
        if len(sizes) != 1:
            raise ValueError(f"load_kw, load_kvar and pv_kw differ in length: {sorted(sizes)}")
        if (self.pv_kw < 0).any():
            raise ValueError("pv_kw must be >= 0")
        return self


class FeedForecast(StepMessage):
    """The DSO's rolling forecast made at ``step``: bus loads [kW, kvar], PV [kW] and prices [EUR/MWh] of steps
    step … step + horizon_steps − 1 (row 0 is the step itself, exact), with the error model it was made under
    (`simulator.physics.forecast`). Arrays are row-major [horizon_steps, n_buses] flattened (`rows`)."""

    kind = "feed_forecast"
    feeder: str
    horizon_steps: int = Field(gt=0, le=96)
    n_buses: int = Field(gt=1)
    error: FiniteFloat = Field(ge=0, le=1)
    """Relative error (one standard deviation) at the horizon, as the DSO states it."""
    price_charge_eur_mwh: FloatArray
    """[horizon_steps]."""
    price_discharge_eur_mwh: FloatArray
    load_kw: FloatArray
    """[horizon_steps × n_buses]."""
    load_kvar: FloatArray
    pv_kw: FloatArray
    published_ns: int = Field(ge=0)

    @model_validator(mode="after")
    def _consistent(self) -> FeedForecast:
        h, n = self.horizon_steps, self.n_buses
        for name in ("price_charge_eur_mwh", "price_discharge_eur_mwh"):
            if getattr(self, name).size != h:
                raise ValueError(f"{name} has {getattr(self, name).size} values, not horizon_steps = {h}")
        for name in ("load_kw", "load_kvar", "pv_kw"):
            if getattr(self, name).size != h * n:
                raise ValueError(f"{name} has {getattr(self, name).size} values, not {h} steps × {n} buses")
        if (self.pv_kw < 0).any():
            raise ValueError("pv_kw must be >= 0")
        return self

    def rows(self, name: str) -> np.ndarray:
        """One bus quantity as [horizon_steps, n_buses] (load_kw, load_kvar or pv_kw)."""
        return np.asarray(getattr(self, name)).reshape(self.horizon_steps, self.n_buses)


class FleetTelemetry(StepMessage):
    """One step of charger and EV state at a site."""

    kind = "fleet"
    site: str
    charger_ids: IntArray
    charger_bus: IntArray
    """Feeder bus index of each charger."""
    present: IntArray
    """1 where an EV is connected during this step."""
    energy_kwh: FloatArray
    """Battery energy at the start of the step (0 at empty ports)."""
    steps_left: IntArray
    """Steps until departure for connected EVs, 0 elsewhere."""
    arrivals: list[int]
    """Charger ids where an EV plugged in at this step."""
    departures: list[int]
    """Charger ids whose EV left at the end of the previous step."""
    capacity_kwh: FiniteFloat = Field(gt=0)
    min_energy_kwh: FiniteFloat = Field(ge=0)
    desired_energy_kwh: FiniteFloat = Field(gt=0)
    max_charge_kw: FiniteFloat = Field(ge=0)
    max_discharge_kw: FiniteFloat = Field(ge=0)
    efficiency: FiniteFloat = Field(gt=0, le=1)
    step_minutes: int = Field(gt=0)
    ev_capacity_kwh: FloatArray | None = None
    """Per charger: the connected EV's battery (a mixed fleet; None: every EV has ``capacity_kwh``)."""
    ev_max_charge_kw: FloatArray | None = None
    """Per charger: the connected EV's charging limit (None: ``max_charge_kw``)."""
    ev_max_discharge_kw: FloatArray | None = None
    """Per charger: the connected EV's discharging limit (None: ``max_discharge_kw``)."""

    @model_validator(mode="after")
    def _consistent(self) -> FleetTelemetry:
        n = self.charger_ids.size
        per_ev = [name for name in PER_EV_TELEMETRY if getattr(self, name) is not None]
        if per_ev and len(per_ev) != len(PER_EV_TELEMETRY):
            raise ValueError(f"the per-EV fields come together: {', '.join(PER_EV_TELEMETRY)}")
        for name in ("charger_bus", "present", "energy_kwh", "steps_left", *per_ev):
            if getattr(self, name).size != n:
                raise ValueError(f"{name} has {getattr(self, name).size} entries for {n} chargers")
        for name in per_ev:
            if (getattr(self, name) < 0).any():
                raise ValueError(f"{name} must be >= 0")
        capacity = self.ev_capacity_kwh if self.ev_capacity_kwh is not None else self.capacity_kwh
        if np.unique(self.charger_ids).size != n:
            raise ValueError("charger_ids are not unique")
        if ((self.present != 0) & (self.present != 1)).any():
            raise ValueError("present must be 0 or 1")
        if (self.energy_kwh < 0).any() or (self.energy_kwh > capacity + 1e-9).any():
            raise ValueError("energy_kwh must lie in [0, capacity_kwh] (each EV's own in a mixed fleet)")
        if (self.steps_left < 0).any():
            raise ValueError("steps_left must be >= 0")
        return self


PER_EV_TELEMETRY = ("ev_capacity_kwh", "ev_max_charge_kw", "ev_max_discharge_kw")
"""The `FleetTelemetry` fields of a mixed fleet, all or none."""


class Setpoints(StepMessage):
    """Per-charger power setpoints for one step."""

    kind = "setpoints"
    site: str
    """Charging site the setpoints are for."""
    charger_ids: list[int]
    """Charger ids, one per entry of power_kw."""
    power_kw: list[FiniteFloat]
    """Power per charger [kW]: positive charges, negative discharges (V2G)."""
    mode: Mode
    """How the agent decided: normal (this step's feed), stale_feed (an older feed), safe_fallback."""
    policy: str
    """Policy that decided."""
    decision_ms: FiniteFloat = Field(ge=0)
    """Time the decision took [ms]."""
    published_ns: int = Field(default=0, ge=0)
    """time.time_ns() when the agent published them (for end-to-end latency; 0: not stated)."""
    decider: int = Field(default=0, ge=0)
    """The deciding agent's lease epoch for the site (`services.records.leases`; 0: no lease, records off): the
    CSMS and the simulator refuse setpoints below the highest they have seen (stale_decider)."""

    @model_validator(mode="after")
    def _consistent(self) -> Setpoints:
        if len(self.charger_ids) != len(self.power_kw):
            raise ValueError(f"{len(self.charger_ids)} charger_ids for {len(self.power_kw)} power_kw values")
        if len(set(self.charger_ids)) != len(self.charger_ids):
            raise ValueError("charger_ids are not unique")
        return self


class MeteredPower(StepMessage):
    """The active power each charge point last reported over OCPP (MeterValues Power.Active.Import), at a step."""

    kind = "metered"
    site: str
    charger_ids: list[int]
    power_kw: list[FiniteFloat]
    """Reported power [kW]: positive charges, negative discharges."""

    @model_validator(mode="after")
    def _consistent(self) -> MeteredPower:
        if len(self.charger_ids) != len(self.power_kw):
            raise ValueError(f"{len(self.charger_ids)} charger_ids for {len(self.power_kw)} power_kw values")
        return self


class Voltages(StepMessage):
    """Bus voltages measured after a step's setpoints were applied."""

    kind = "voltages"
    site: str
    vm_pu: FloatArray
    violation_pu: FiniteFloat = Field(ge=0)
    """Sum over buses of the voltage outside 0.95-1.05 p.u."""
    setpoints_source: SetpointsSource
    import_kw: FiniteFloat | None = None
    """The site's net import at its grid connection over the step [kW] (its chargers' applied powers summed:
    negative exports), as the connection's meter reads it; None from a simulator before it was sent."""
