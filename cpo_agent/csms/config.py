"""CSMS gateway settings, from ``CSMS_*`` environment variables."""

from __future__ import annotations

from datetime import datetime
from pathlib import Path
from typing import ClassVar

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from services.settings import SiteSettings
from services.sites import SiteFields


class CsmsSite(SiteFields):
    """One site of a CSMS that serves many (``CSMS_SITES``): its keys, chargers and charge point files."""

    registry: Path
    """Its charge point registry (ids unique across the sites: the launcher prefixes them, SITE2-CP0001)."""
    id_tokens: Path
    clock_start: datetime | None = None
    """The site's replay start (its simulated time before its first clock message)."""


class CsmsSettings(SiteSettings):
    model_config = SettingsConfigDict(env_prefix="CSMS_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "csms"

    csms_host: str = "127.0.0.1"
    """Where the OCPP websocket server listens (loopback unless configured)."""
    csms_port: int = Field(default=9000, ge=1, le=65535)
    """OCPP websocket port: charge points connect to ws(s)://HOST:PORT/ocpp/<charge point id>."""
    sites: list[CsmsSite] = Field(default_factory=list)
    """Every site this CSMS serves, as JSON (one gateway each behind one websocket server; the launcher's --sites
    writes it); empty: the one site of CSMS_SITE, CSMS_FEEDER, CSMS_CHARGERS, CSMS_REGISTRY, CSMS_ID_TOKENS."""
    registry: Path | None = None
    """The charge point registry of `services.charge_points` (ids, charger ids, password hashes)."""
    id_tokens: Path | None = None
    """The idToken allow-list (`services.id_tokens`; the launcher writes <out>/charge_points/id_tokens.json)."""
    clock_start: datetime | None = None
    """Simulated time to speak before the first clock message (the replay's start; None: the wall clock)."""
    step_seconds: float = Field(default=0.0, ge=0)
    """Wall seconds per step of the simulated clock (0: as fast as the stack runs), to advance time between steps."""
    profile_timeout_s: float = Field(default=2.0, gt=0)
    """How long a SetChargingProfile waits for the charge point's answer before it counts as unanswered."""
    heartbeat_interval_s: int = Field(default=300, gt=0)
    """Heartbeat interval told to charge points in BootNotification [s]."""
    metrics_host: str = "127.0.0.1"
    """Where /metrics listens."""
    metrics_port: int = Field(default=0, ge=0, le=65535)
    """Prometheus /metrics port; 0: none (the launcher uses 9103)."""
    ocpp16_discharge: bool = False
    """Send OCPP 1.6 stations negative limits to discharge (a vendor convention, not OCPP 1.6's); off: clipped at
    0 W and counted (ocpp1.6_no_discharge)."""
    rate_limit_frames_per_s: float = Field(default=50.0, gt=0)
    """Inbound frames per second each charge point connection may send, sustained; more are dropped (counted)."""
    rate_limit_burst: int = Field(default=200, gt=0)
    """Inbound frames a connection may send at once; after this many dropped in a row it is closed (1008)."""
    max_frame_bytes: int = Field(default=65536, gt=0)
    """Largest OCPP frame accepted; a larger one closes that charge point's connection (counted)."""
    database_url: str | None = None
    """The system of record (`services.records`): sqlite:///PATH or postgresql+psycopg://USER@HOST/DB; None:
    records off. The launcher sets <out>/records.sqlite (or --database-url)."""
    summary_dir: Path | None = None
    """Where to write csms_summary.json at the end: per step, profiles sent and accepted and the time from the
    agent publishing the setpoints to every SetChargingProfile answered; what was refused and counted."""
