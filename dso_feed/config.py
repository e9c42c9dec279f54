"""DSO feed settings, from ``DSO_FEED_*`` environment variables."""

from __future__ import annotations

from typing import ClassVar

from pydantic_settings import SettingsConfigDict

from services.settings import StackSettings


class FeedSettings(StackSettings):
    model_config = SettingsConfigDict(env_prefix="DSO_FEED_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "dso_feed"
