"""DSO feed settings, from ``DSO_FEED_*`` environment variables."""

from __future__ import annotations

from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.settings import ReplaySettings


class FeedSettings(ReplaySettings):
    model_config = SettingsConfigDict(env_prefix="DSO_FEED_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "dso_feed"

    metrics_host: str = "127.0.0.1"
    """Where /metrics listens (loopback unless configured)."""
    metrics_port: int = Field(default=0, ge=0, le=65535)
    """Prometheus /metrics port; 0: none (the launcher uses 9101)."""
