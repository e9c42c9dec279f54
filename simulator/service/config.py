"""Simulator service settings, from ``SIM_*`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.certs import site_identity
from services.keys import ChargersVia
from services.settings import ReplaySettings


class SimSettings(ReplaySettings):
    model_config = SettingsConfigDict(env_prefix="SIM_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "simulator"

    site_identity: bool = False
    """Connect as ``simulator@<site>`` (a stack of many sites: each site's simulator its own certificate, which
    the router's access control keeps to that site's keys) instead of ``simulator``."""

    @property
    def tls_identity(self) -> str:
        return site_identity("simulator", self.site) if self.site_identity else self.identity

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
    dso_feed: bool = True
    """Whether the DSO runs its zenoh feed (the simulator waits for it at start); false where the DSO speaks
    OpenADR 3 and sends limits instead."""
    state_file: Path | None = None
    """Where the replay's progress is kept after every step (`simulator.service.snapshot`), so that a restarted
    simulator resumes the day where it was; None: a restart starts a new replay (the launcher keeps
    <out>/simulator_state.json, fresh per run)."""
    summary_dir: Path | None = None
    """Where to write summary.json (metrics, counters) and power_kw.npy (applied setpoints) at the end."""

    chargers_via: ChargersVia = ChargersVia.ZENOH
    """zenoh: the agent's setpoints reach the chargers directly; ocpp: through the CSMS gateway, to one emulated
    OCPP charge point per charger."""
    csms_url: str = "wss://127.0.0.1:9000/ocpp"
    """Where the emulated charge points connect (ocpp); ws:// only in insecure mode."""
    charge_points: Path | None = None
    """The emulated site's credentials (site.json of `services.charge_points`; ocpp)."""
    external_charge_points: tuple[int, ...] = ()
    """Chargers left to real charge points (hardware in the loop): no emulated charge point and no scenario EV
    there; their reported power is load on their bus."""
    ocpp201_chargers: tuple[int, ...] = ()
    """Emulated charge points that speak OCPP 2.0.1 only (charging only); the others speak 2.1 with V2G."""
    ocpp_versions: tuple[str, ...] = ("2.1",)
    """OCPP versions of the emulated site (1.6, 2.0.1, 2.1), dealt out to the chargers in turn (launcher:
    --ocpp-versions 1.6,2.0.1,2.1)."""
    ocpp_reject_profiles: tuple[int, ...] = ()
    """Emulated charge points that reject every charging profile (to exercise the gateway's handling)."""
