"""DSO feed settings, from ``DSO_FEED_*`` environment variables."""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.settings import ReplaySettings
from services.sites import SiteFields
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR


class FeedSite(SiteFields):
    """One feeder instance the feed serves (``DSO_FEED_SITES``): the site whose clock it follows and its day."""

    scenario_index: int = Field(ge=0)
    """Which scenario of the seed (or file) this instance replays."""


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
    sites: list[FeedSite] = Field(default_factory=list)
    """Every feeder instance this feed serves, as JSON (the launcher's --sites writes it); empty: the one of
    DSO_FEED_FEEDER, DSO_FEED_FEEDER_ID, DSO_FEED_SITE, DSO_FEED_CHARGERS and DSO_FEED_SCENARIO_INDEX."""
    forecast_seed: int = 0
    """Seed of the forecast's errors (with the step of the day: the same forecast on every replay of a day)."""

    def feed_sites(self) -> list[FeedSite]:
        """The feeder instances served, in order."""
        return list(self.sites) if self.sites else [FeedSite(**self.own_site(), scenario_index=self.scenario_index)]

    def case_of(self, site: FeedSite) -> dict[str, Any]:
        """The replayed case of one feeder instance (`simulator.physics.scenario_source.ScenarioSource`)."""
        return self.replay_case() | {"feeder": site.feeder, "chargers": site.chargers,
                                     "scenario_index": site.scenario_index}  # fmt: skip
