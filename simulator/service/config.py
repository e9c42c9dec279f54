"""Simulator service settings, from ``SIM_*`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.settings import StackSettings


class SimSettings(StackSettings):
    model_config = SettingsConfigDict(env_prefix="SIM_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "simulator"

    metrics_host: str = "127.0.0.1"
    """Where /metrics listens (loopback unless configured)."""
    metrics_port: int = Field(default=0, ge=0, le=65535)
    """Prometheus /metrics port; 0: none (the launcher uses 9102)."""

    step_seconds: float = Field(default=0.0, ge=0)
    """Wall time per 15-minute step: 900 is real time, 0 runs each step as soon as the last one is done."""
    days: int = Field(default=1, ge=0)
    """Days to replay; 0 runs until stopped."""
    setpoint_timeout_s: float = Field(default=2.0, gt=0)
    """How long a step waits for the agent's setpoints before the chargers idle at 0 kW."""
    wait_for_peers_s: float = Field(default=60.0, ge=0)
    """How long to wait at start for the feed's and the agent's liveliness before starting anyway."""
    summary_dir: Path | None = None
    """Where to write summary.json (metrics, counters) and power_kw.npy (applied setpoints) at the end."""
