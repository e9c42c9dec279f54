"""DSO feed settings, from ``DSO_FEED_*`` environment variables."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.settings import ReplaySettings
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR


class FeedSettings(ReplaySettings):
    model_config = SettingsConfigDict(env_prefix="DSO_FEED_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "dso_feed"

    metrics_host: str = "127.0.0.1"
    """Where /metrics listens (loopback unless configured)."""
    metrics_port: int = Field(default=0, ge=0, le=65535)
    """Prometheus /metrics port; 0: none (the launcher uses 9101)."""
    forecast_horizon_steps: int = Field(default=16, ge=0, le=96)
    """Steps of the rolling forecast published on dso/<feeder>/forecast after every feed step; 0: none."""
    forecast_error: float = Field(default=DEFAULT_FORECAST_ERROR, ge=0, le=1)
    """Relative error of the forecast at its horizon, one standard deviation (`simulator.physics.forecast`: it
    grows with the square root of the lead time; 3 %, of the order of a DSO's day-ahead error for feeder load)."""
    forecast_seed: int = 0
    """Seed of the forecast's errors (with the step of the day: the same forecast on every replay of a day)."""
