"""Settings every service shares, read from the environment (each service adds its own prefix)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class StackSettings(BaseSettings):
    """The case being run and where the router is. Subclasses set ``env_prefix``."""

    model_config = SettingsConfigDict(extra="ignore", frozen=True)

    router: str = "tcp/127.0.0.1:7447"
    """Zenoh endpoint of the router the service connects to as a client."""
    feeder: str = "34bus"
    """34bus or 123bus."""
    site: str = "site1"
    """Charging site name used in key expressions."""
    chargers: int = Field(default=150, gt=0)
    seed: int = 1
    """Scenario seed when no scenario file is given (the offline evaluation's ``--seed`` convention)."""
    scenario_index: int = Field(default=0, ge=0)
    """Which scenario of the seed (or of the file) to replay."""
    scenario_file: Path | None = None
    """A frozen `.npz` from `simulator.scenario.save_scenarios`; overrides seed."""
    steps: int = Field(default=96, gt=0)
    """Steps of a generated scenario (96 = one day of 15-minute steps)."""
    log_level: str = "INFO"

    def replay_case(self) -> dict[str, Any]:
        """The replayed case as keyword arguments of `simulator.scenario_source.ScenarioSource`."""
        names = ("feeder", "chargers", "seed", "scenario_index", "scenario_file", "steps")
        return {name: getattr(self, name) for name in names}
