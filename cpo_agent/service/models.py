"""Response models of the agent's status API: every field with its unit, as OpenAPI shows it at /docs."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.schemas import Mode


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field(
        description="ok, or degraded while the chargers cannot be reached (the HTTP server answers either way)."
    )
    reasons: list[str] = Field(default_factory=list, description="Why degraded (empty when ok).")


class PolicyInfo(BaseModel):
    """The policy deciding the setpoints, with the training metadata of its checkpoint."""

    model_config = ConfigDict(extra="forbid")
    name: str = Field(description="Policy name as in the evaluation CLI (pi_td3, td3, cafap, ...).")
    checkpoint: str = Field(description='Checkpoint path, or "shipped" for the policy shipped with the project.')
    algo: str | None = Field(default=None, description="Algorithm that trained the checkpoint.")
    command: str | None = Field(default=None, description="Command that trained the checkpoint.")
    seed: int | None = Field(default=None, description="Training seed.")
    training_time_s: float | None = Field(default=None, description="Training wall time [s].")
    env_steps: int | None = Field(default=None, description="Environment transitions seen in training.")
    validation: dict[str, float] | None = Field(
        default=None, description="Validation metrics of the checkpoint (reward, satisfaction [%], violation [p.u.])."
    )
    config: dict[str, Any] | None = Field(default=None, description="The algorithm's hyperparameters, whole.")
    trained_by: str | None = Field(default=None, description="How an actor was fitted (imitate: taught by the oracle).")
    ensemble_members: int | None = Field(
        default=None, description="How many actors the checkpoint averages (python -m cpo_agent.algorithms.ensemble)."
    )


class Latency(BaseModel):
    last_decision: float = Field(description="Time of the last decision [ms].")
    p50_decision: float = Field(description="Median decision time over the last 1000 decisions [ms].")
    p99_decision: float = Field(description="99th percentile decision time over the last 1000 decisions [ms].")
    mean_decision: float = Field(
        default=0.0, description="Mean decision time over the last 1000 decisions [ms] (the tables' step time)."
    )


class Violations(BaseModel):
    steps_measured: int = Field(description="Steps whose measured voltages reached the agent.")
    violating_steps: int = Field(description="Of those, steps with any bus outside 0.95-1.05 p.u.")
    violation_pu: float = Field(description="Sum over steps and buses of the voltage outside the band [p.u.].")


class ShieldState(BaseModel):
    """What the voltage shield did so far."""

    on: bool = Field(description="Whether the policy's setpoints go through the shield.")
    lookahead: float = Field(
        default=0.0,
        description="Its look-ahead weight on the DSO's forecast the policy waits for (CPO_AGENT_SHIELD_LOOKAHEAD; "
        "0: each step corrected alone, always so for a policy that reads no forecast).",
    )
    floor_margin_steps: float | None = Field(
        default=None,
        description="The in-band departure floor's margin [steps] before the shield (CPO_AGENT_DEPARTURE_FLOOR: the "
        "action raised so that each EV can reach its target that many steps before it leaves, where those setpoints "
        "keep the step's band); null: no floor.",
    )
    activations: int = Field(description="Decisions whose setpoints it changed.")
    removed_violation_pu: float = Field(description="Voltage violation removed, by the exact power flow [p.u.].")
    moved_kw: float = Field(description="Sum of the setpoint changes [kW].")


class ForecastState(BaseModel):
    """The DSO's forecast as a policy that reads it used it (the MPC with CPO_AGENT_FORECAST=dso)."""

    used: int = Field(description="Decisions planned on the forecast made at their step.")
    missing: int = Field(description="Decisions on their own feed without their forecast (planned on persistence).")


class RecordsState(BaseModel):
    """The system of record as the agent writes it."""

    healthy: bool = Field(description="Whether the last write succeeded.")
    written: int = Field(description="Facts written.")
    queued: int = Field(description="Facts waiting (the database away: written once it is back).")
    lost: int = Field(description="Facts dropped because the queue was full.")
    write_errors: int = Field(description="Batches that failed (each retried).")
    error: str | None = Field(description="The database's last error while it is away.")


class AgentState(BaseModel):
    """What the controller knows of its own work (`Controller.status`); `/status` adds who and where."""

    step: int = Field(description="Last decided global step (-1 before the first).")
    mode: Mode | Literal["waiting"] = Field(description="Mode of the last decision; waiting before the first.")
    decisions: dict[str, int] = Field(description="Decisions so far per mode.")
    latency_ms: Latency
    violations: Violations
    rejected: dict[str, dict[str, int]] = Field(description="Rejected messages per key expression and reason.")
    rejected_total: int = Field(description="All rejected messages.")
    input_age_s: dict[str, float] = Field(description="Seconds since the newest feed, fleet, voltages, topology.")
    topology_verified: bool = Field(description="Whether the DSO's topology matches the policy's feeder.")
    charger_link: bool = Field(
        default=True, description="Whether the service that reaches the chargers (CSMS or simulator) is alive."
    )
    charger_link_outages: int = Field(default=0, description="Times the charger link was lost.")
    topology_change: str | None = Field(
        description="How the DSO's topology differs from the policy's since a switching operation (grid_safe mode)."
    )
    uptime_s: float = Field(description="Seconds since the agent started [s].")
    role: Literal["active", "standby"] = Field(
        default="active",
        description="active: this agent decides the site; standby: another does (it holds the site's lease, or "
        "with records off its liveliness token alive/<site>/cpo_agent is up), and this one takes the site over when "
        "that lease expires or that token goes.",
    )
    takeovers: int = Field(default=0, description="Times this agent took the site over from one that disappeared.")
    decider_epoch: int = Field(
        default=0,
        description="The site's lease epoch this agent decides (or last decided) under, stamped on its setpoints; "
        "0: no lease (records off).",
    )
    step_downs: int = Field(
        default=0, description="Times this agent found its lease taken by another (it had been frozen) and stood by."
    )
    shield: ShieldState | None = Field(default=None, description="The voltage shield (cpo_agent.algorithms.shield).")
    forecast: ForecastState | None = Field(
        default=None, description="The DSO's forecast (dso/<feeder>/forecast); null when the policy does not read it."
    )
    resumed_from: dict[str, Any] | None = Field(
        default=None,
        description="The last decision a previous run recorded (epoch, step, time), where this one went on.",
    )
    dso: dict[str, Any] | None = Field(
        default=None,
        description="The DSO's OpenADR 3 limits (CPO_AGENT_DSO_INTERFACE=openadr3): the limit in force and where it "
        "came from, steps capped, measured steps over it, safe-mode steps, how long changes took to reach the "
        "setpoints, and the VEN's own counts; null with the zenoh feed.",
    )


class Status(AgentState):
    """What the agent is doing and how it got there."""

    site: str = Field(description="Charging site name of the key expressions.")
    feeder: str = Field(description="Feeder the policy was trained for.")
    policy: PolicyInfo
    records: RecordsState | None = Field(default=None, description="The records writer (None: records off).")


class SiteSummary(BaseModel):
    """One site this agent decides, in a line of the fleet overview."""

    site: str = Field(description="Charging site name of the key expressions.")
    feeder: str = Field(description="Feeder the site is on.")
    chargers: int = Field(description="Charging ports of the site.")
    policy: str = Field(description="The deciding policy as the setpoints name it (e.g. pi_td3+shield).")
    mode: Mode | Literal["waiting"] = Field(description="Mode of the last decision; waiting before the first.")
    role: Literal["active", "standby"] = Field(default="active", description="Whether this agent decides the site.")
    step: int = Field(description="Last decided global step (-1 before the first).")
    evs_connected: int = Field(description="EVs plugged in at the last fleet telemetry.")
    vm_min_pu: float | None = Field(description="Lowest bus voltage measured after the last applied step [p.u.].")
    vm_max_pu: float | None = Field(description="Highest bus voltage measured after the last applied step [p.u.].")
    violation_pu: float | None = Field(description="Voltage outside 0.95-1.05 p.u. at that step, summed [p.u.].")


class ChargerState(BaseModel):
    """One charging port as the agent last saw it."""

    id: int = Field(description="Charger id, as in the setpoints.")
    bus: int = Field(description="Feeder bus index the charger is connected to (0 is the slack).")
    present: bool = Field(description="Whether an EV is connected (last fleet telemetry).")
    energy_kwh: float = Field(description="Battery energy of the connected EV at the start of the step [kWh].")
    steps_left: int = Field(description="15-minute steps until the EV's departure (0 without an EV).")
    last_setpoint_kw: float | None = Field(
        description="Power of the last decided setpoint [kW]: positive charges, negative discharges (V2G)."
    )
    mode: str | None = Field(description="Mode of the decision that set it.")
    step: int = Field(description="Global step of the telemetry these values are from.")


class VoltagesLatest(BaseModel):
    """The bus voltages measured after the last applied step."""

    step: int = Field(description="Global step the voltages belong to.")
    time: str = Field(description="Start of that step (ISO 8601, UTC).")
    vm_pu: list[float] = Field(description="Voltage magnitude per bus, slack first [p.u.].")
    min_pu: float = Field(description="Lowest bus voltage [p.u.].")
    max_pu: float = Field(description="Highest bus voltage [p.u.].")
    violation_pu: float = Field(description="Sum over buses of the voltage outside 0.95-1.05 p.u. [p.u.].")
    setpoints_source: str = Field(description="agent, or idle_fallback when the step had no setpoints.")


class FeedLatest(BaseModel):
    """The DSO feed's newest step."""

    step: int = Field(description="Global step.")
    time: str = Field(description="Start of the step (ISO 8601, UTC).")
    price_charge_eur_mwh: float = Field(description="Price of charging [EUR/MWh].")
    price_discharge_eur_mwh: float = Field(description="Price paid for discharging [EUR/MWh].")
    load_kw: list[float] = Field(description="Active load per bus, slack first [kW].")
    load_kvar: list[float] = Field(description="Reactive load per bus [kvar].")
    pv_kw: list[float] = Field(description="PV generation per bus [kW].")


class Session(BaseModel):
    """One EV charging session (an OCPP transaction), as the CSMS recorded it."""

    transaction_id: str = Field(description="OCPP transactionId.")
    charge_point_id: str = Field(description="The charge point's identity.")
    site: str | None = Field(default=None, description="The site of the charge point (None: recorded before 0006).")
    evse_id: int = Field(description="EVSE of the charge point.")
    id_token: str | None = Field(description="The idToken that started it.")
    started_at: str = Field(description="Start (ISO 8601, UTC, the site's clock).")
    ended_at: str | None = Field(description="End, None while it runs.")
    energy_charged_kwh: float = Field(description="Energy into the EV, from the station's import register [kWh].")
    energy_discharged_kwh: float = Field(description="Energy out of the EV (V2G), export register [kWh].")
    soc_start: float | None = Field(description="State of charge at the start [%].")
    soc_end: float | None = Field(description="State of charge at the end [%].")
    status: Literal["active", "ended", "not_authorized"] = Field(description="Where the session stands.")


class SessionList(BaseModel):
    sessions: list[Session]
    next_cursor: str | None = Field(
        default=None, description="Pass as ?cursor= for the next page (same filters); None: this was the last."
    )


class MeterValue(BaseModel):
    measured_at: str = Field(description="Sample time (ISO 8601, UTC).")
    energy_import_wh: float | None = Field(description="Energy.Active.Import.Register [Wh].")
    energy_export_wh: float | None = Field(description="Energy.Active.Export.Register [Wh].")
    power_kw: float | None = Field(description="Active power, import positive [kW].")
    soc_pct: float | None = Field(description="State of charge [%].")


class ProfileSent(BaseModel):
    epoch: str = Field(description="The replay the step belongs to.")
    step: int = Field(description="Global step of the setpoint.")
    limit_kw: float = Field(description="The TxProfile's power: positive charges, negative discharges [kW].")
    status: str = Field(description="The station's answer (Accepted, Rejected) or why none came.")
    sent_at: str = Field(description="When it was answered (ISO 8601, UTC, the site's clock).")


class SessionDetail(Session):
    """A session with its meter values and every charging profile it was sent."""

    stop_reason: str | None = Field(description="OCPP stoppedReason.")
    requested_energy_kwh: float | None = Field(description="Energy the EV asked for (NotifyEVChargingNeeds) [kWh].")
    departure_at: str | None = Field(description="Departure the EV announced (ISO 8601, UTC).")
    authorized: bool = Field(description="An accepted idToken authorized it.")
    bidirectional: bool = Field(description="The charge point announced V2G (OCPP 2.1 bidirectional transfer).")
    meter_values: list[MeterValue]
    profiles: list[ProfileSent]


class Decision(BaseModel):
    """One step's decision as the agent recorded it."""

    epoch: str = Field(description="The replay the step belongs to.")
    step: int = Field(description="Global step.")
    site: str
    time: str = Field(description="Start of the step (ISO 8601, UTC).")
    mode: str = Field(description="normal, stale_feed, safe_fallback, grid_safe or chargers_unreachable.")
    policy: str
    decision_ms: float = Field(description="Time to decide [ms].")
    charge_kw: float = Field(description="Sum of charging setpoints [kW].")
    discharge_kw: float = Field(description="Sum of discharging setpoints [kW].")
    sessions: int = Field(description="EVs present at the step.")
    vm_min_pu_predicted: float | None = Field(description="Lowest bus voltage the power flow predicted [p.u.].")
    vm_max_pu_predicted: float | None = Field(description="Highest bus voltage predicted [p.u.].")
    vm_min_pu_measured: float | None = Field(description="Lowest bus voltage the simulator measured [p.u.].")
    vm_max_pu_measured: float | None = Field(description="Highest bus voltage measured [p.u.].")
    decider: int = Field(
        default=0, description="The deciding agent's lease epoch (0: no lease); a step keeps the newest one's row."
    )


class DecisionList(BaseModel):
    decisions: list[Decision]
    next_cursor: str | None = Field(
        default=None, description="Pass as ?cursor= for the next page (same filters); None: this was the last."
    )
