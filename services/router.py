"""The local zenoh router: the eclipse-zenoh wheel itself in router mode, so no separate binary is needed.

python -m services.router            (ROUTER_LISTEN=tcp/127.0.0.1:7447)
"""

from __future__ import annotations

import zenoh
from pydantic_settings import BaseSettings, SettingsConfigDict

from services import bus
from services.lifecycle import configure_logging, load_settings, stop_on_signals


class RouterSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ROUTER_", extra="ignore")
    listen: str = "tcp/127.0.0.1:7447"
    log_level: str = "INFO"


def main() -> None:
    settings = load_settings(RouterSettings)
    log = configure_logging(settings.log_level, "router")
    stop = stop_on_signals()
    session = zenoh.open(bus.config(mode="router", endpoint=settings.listen))
    log.info("zenoh router listening on %s", settings.listen)
    try:
        stop.wait()
    finally:
        session.close()
        log.info("router stopped")


if __name__ == "__main__":
    main()
