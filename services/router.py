"""The local zenoh router: the eclipse-zenoh wheel itself in router mode, so no separate binary is needed.

python -m services.router            (ROUTER_LISTEN=tcp/127.0.0.1:7447)
"""

from __future__ import annotations

import logging
import threading

import zenoh
from pydantic_settings import BaseSettings, SettingsConfigDict

from services import zenoh_session
from services.lifecycle import run_service

log = logging.getLogger("router")


class RouterSettings(BaseSettings):
    """Router settings, from ``ROUTER_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="ROUTER_", extra="ignore", frozen=True)
    listen: str = "tcp/127.0.0.1:7447"
    """Endpoint the router listens on (loopback unless configured)."""
    log_level: str = "INFO"


def run(settings: RouterSettings, stop: threading.Event) -> None:
    """Route until ``stop`` is set."""
    session = zenoh.open(zenoh_session.config(mode="router", endpoint=settings.listen))
    log.info("zenoh router listening on %s", settings.listen)
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")


def main() -> None:
    """``python -m services.router``."""
    run_service(RouterSettings, "router", run)


if __name__ == "__main__":
    main()
