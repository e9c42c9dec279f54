"""Response models of the agent's status API: every field with its unit, as OpenAPI shows it at /docs."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from services.schemas import Mode


class Health(BaseModel):
    status: Literal["ok"] = Field(description="Always ok while the agent's HTTP server answers.")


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


class Latency(BaseModel):
    last_decision: float = Field(description="Time of the last decision [ms].")
    p50_decision: float = Field(description="Median decision time over the last 1000 decisions [ms].")
    p99_decision: float = Field(description="99th percentile decision time over the last 1000 decisions [ms].")


class Violations(BaseModel):
    steps_measured: int = Field(description="Steps whose measured voltages reached the agent.")
    violating_steps: int = Field(description="Of those, steps with any bus outside 0.95-1.05 p.u.")
    violation_pu: float = Field(description="Sum over steps and buses of the voltage outside the band [p.u.].")


class Status(BaseModel):
    """What the agent is doing and how it got there."""

    site: str = Field(description="Charging site name of the key expressions.")
    feeder: str = Field(description="Feeder the policy was trained for.")
    policy: PolicyInfo
    step: int = Field(description="Last decided global step (-1 before the first).")
    mode: Mode | Literal["waiting"] = Field(description="Mode of the last decision; waiting before the first.")
    decisions: dict[str, int] = Field(description="Decisions so far per mode.")
    latency_ms: Latency
    violations: Violations
    rejected: dict[str, dict[str, int]] = Field(description="Rejected messages per key expression and reason.")
    rejected_total: int = Field(description="All rejected messages.")
    input_age_s: dict[str, float] = Field(description="Seconds since the newest feed, fleet, voltages, topology.")
    topology_verified: bool = Field(description="Whether the DSO's topology matches the policy's feeder.")
    topology_change: str | None = Field(
        description="How the DSO's topology differs from the policy's since a switching operation (grid_safe mode)."
    )
    uptime_s: float = Field(description="Seconds since the agent started [s].")
