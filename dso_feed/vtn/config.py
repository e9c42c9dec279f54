"""The VTN's settings, from ``VTN_*`` environment variables."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


class VtnSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="VTN_", extra="ignore", frozen=True, use_attribute_docstrings=True)

    host: str = "127.0.0.1"
    """Where the VTN listens (loopback unless configured)."""
    port: int = 8443
    """Its HTTPS port."""
    tls_cert: Path | None = None
    """Its server certificate (PEM); required unless insecure."""
    tls_key: Path | None = None
    """Its private key (PEM)."""
    insecure: bool = False
    """Plain HTTP, for development only (said at start)."""
    clients: Path = Path("vtn_clients.json")
    """The OAuth2 clients file (`python -m dso_feed.vtn.clients`): hashed secrets, roles, VEN names."""
    database_url: str = "sqlite:///vtn.sqlite"
    """The DSO's own database of programs, events, VENs, reports and subscriptions."""
    token_ttl_s: float = Field(default=3600.0, gt=0)
    """How long an access token is good for [s]."""
    check_two_days: bool = True
    """Refuse events that do not cover the two local days after publication (GAC); off for replays in
    simulated time."""
