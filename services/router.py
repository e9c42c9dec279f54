"""The local zenoh router: the eclipse-zenoh wheel itself in router mode, so no separate binary is needed
(``--write-compose-config`` rewrites `deploy/zenoh-router.json5` instead of routing).

python -m services.router      (ROUTER_LISTEN=tls/127.0.0.1:7447, ROUTER_CERTS=DIR; ROUTER_INSECURE=true for TCP)

Secure by default: it listens for mutual TLS only, with the router's certificate, trusts only the deployment's
CA, and applies the access control of `services.acl` (deny by default, subjects by certificate common name).
`router_config` is also what `deploy/zenoh-router.json5` is written from, for the official router image.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
from pathlib import Path
from typing import Any, ClassVar

import zenoh
from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services import acl
from services.certs import ROUTER_LINK
from services.keys import Keys
from services.lifecycle import require_free_port, run_service
from services.settings import INSECURE_WARNING, check_link
from services.sites import feeder_id_of
from services.zenoh_session import TlsFiles

log = logging.getLogger("router")
MAX_MESSAGE_BYTES = 4 << 20
"""Messages larger than this are dropped at reassembly [bytes]; the largest of the stack (500 chargers) is
about 30 kB, so this only bounds what a flood can make the router hold."""


class RouterSettings(BaseSettings):
    """Router settings, from ``ROUTER_*`` environment variables."""

    model_config = SettingsConfigDict(env_prefix="ROUTER_", extra="ignore", frozen=True, use_attribute_docstrings=True)
    identity: ClassVar[str] = "router"
    listen: str = "tls/127.0.0.1:7447"
    """Endpoint the router listens on (loopback unless configured): tls/HOST:PORT, or tcp/ when insecure."""
    certs: Path | None = None
    """Folder of `python -m services.certs` with ca.pem and router.pem/.key."""
    insecure: bool = False
    """Plain TCP, no certificates, no access control (development only; says so at start)."""
    feeder: str = "34bus"
    """Feeder whose dso/<feeder id> keys the access control names (`services.sites.feeder_id_of`)."""
    site: str = "site1"
    """Charging site whose sim/<site>, cpo/<site> and alive/<site> keys the access control names."""
    peers: list[str] = Field(default_factory=list)
    """The other routers of a mesh this one connects to (tls/HOST:PORT; they connect to it too or not, a link
    either way suffices), over mutual TLS with the router_link certificate."""
    mesh: bool = False
    """This router is one of a mesh: the routers that connect to it (router_link certificate) may relay the stack's
    keys (implied by ``peers``)."""
    sites: list[tuple[str, str]] = Field(default_factory=list)
    """More than one site: (feeder id, site) of each, whose keys the access control names (then instead of
    ``feeder`` and ``site``; `services.sites`)."""
    log_level: str = "INFO"

    def site_keys(self) -> list[Keys]:
        """The keys of every site the access control names."""
        pairs = self.sites or [(feeder_id_of(self.feeder), self.site)]
        return [Keys(feeder_id, site) for feeder_id, site in pairs]

    @model_validator(mode="after")
    def _link_is_consistent(self) -> RouterSettings:
        check_link(self.listen, insecure=self.insecure, prefix="ROUTER_", name="LISTEN")
        for peer in self.peers:
            check_link(peer, insecure=self.insecure, prefix="ROUTER_", name="PEERS")
        if not self.insecure and self.certs is None:
            raise ValueError(
                "no certificates: set ROUTER_CERTS to a python -m services.certs folder, or ROUTER_INSECURE=true"
            )
        return self


def router_config(settings: RouterSettings, *, rest_port: int | None = None) -> dict[str, Any]:
    """The router's zenoh configuration as a plain mapping (the same for the wheel and the official image);
    ``rest_port`` adds the REST plugin on 127.0.0.1 inside the container, for its healthcheck only."""
    conf: dict[str, Any] = {
        "mode": "router",
        "listen": {"endpoints": [settings.listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"rx": {"max_message_size": MAX_MESSAGE_BYTES}}},
    }
    if settings.peers:  # a mesh: keep trying a peer that is down, and take it back when it returns
        conf["connect"] = {"endpoints": list(settings.peers), "timeout_ms": -1, "exit_on_failure": False}
    if not settings.insecure:
        assert settings.certs is not None
        conf["transport"]["link"]["protocols"] = ["tls"]
        tls = TlsFiles.named(settings.certs, "router").link("listen")
        if settings.peers:
            tls |= TlsFiles.named(settings.certs, ROUTER_LINK).link("connect")
        conf["transport"]["link"]["tls"] = tls
        conf["access_control"] = acl.access_control(*settings.site_keys(), mesh=settings.mesh or bool(settings.peers))
    if rest_port is not None:
        conf["plugins"] = {"rest": {"http_port": f"127.0.0.1:{rest_port}"}}
    return conf


COMPOSE_CONFIG = Path(__file__).resolve().parent.parent / "deploy" / "zenoh-router.json5"
COMPOSE_CONFIGS = (COMPOSE_CONFIG, COMPOSE_CONFIG.with_name("zenoh-router-2.json5"))
"""The compose stack's two routers, ``router`` and ``router2``, a mesh: router2 connects to router."""
COMPOSE_SETTINGS = {"listen": "tls/0.0.0.0:7447", "certs": "/certs", "feeder": "34bus", "site": "site1", "mesh": True}
COMPOSE_PEERS: tuple[list[str], ...] = ([], ["tls/router:7447"])


def compose_config_text(router: int = 1) -> str:
    """`deploy/zenoh-router.json5` (router 1) or `deploy/zenoh-router-2.json5` (router 2): the configuration the
    official router image runs in the compose stack."""
    settings = RouterSettings.model_validate(COMPOSE_SETTINGS | {"peers": COMPOSE_PEERS[router - 1]})
    body = json.dumps(router_config(settings, rest_port=8000), indent=2)
    header = "// Written by python -m services.router --write-compose-config (services/router.py); do not edit.\n"
    return header + body + "\n"


def open_router(settings: RouterSettings) -> Any:
    """A running router session (close it to stop routing)."""
    if not settings.insecure:
        assert settings.certs is not None
        TlsFiles.of(settings.certs, "router")  # a missing file ends the router with one line naming it
    conf = zenoh.Config()
    for key, value in router_config(settings).items():
        conf.insert_json5(key, json.dumps(value))
    return zenoh.open(conf)


STOP_POLL_S = 0.2
"""How often the router's main thread looks for a stop signal [s]."""


def run(settings: RouterSettings, stop: threading.Event) -> None:
    """Route until ``stop`` is set."""
    if settings.insecure:
        log.warning(INSECURE_WARNING)
    host, _, port = settings.listen.split("/", 1)[1].rpartition(":")
    require_free_port(host.strip("[]"), int(port), setting="ROUTER_LISTEN (launcher: --router-port)")
    session = open_router(settings)
    mode = "plain TCP, no access control" if settings.insecure else "mutual TLS, access control on"
    log.info("zenoh router listening on %s (%s)", settings.listen, mode)
    try:
        # A timed wait, not stop.wait(): a SIGTERM the kernel hands to one of zenoh's threads wakes no untimed wait
        # of the main thread, and Python runs the signal's handler only there (seen: a router that ignored SIGTERM).
        while not stop.wait(STOP_POLL_S):
            pass
    finally:
        session.close()
        log.info("router stopped")


def main() -> None:
    """``python -m services.router``; ``--write-compose-config`` rewrites `deploy/zenoh-router.json5` instead."""
    if sys.argv[1:] == ["--write-compose-config"]:
        for k, path in enumerate(COMPOSE_CONFIGS, start=1):
            path.write_text(compose_config_text(k))
            print(f"wrote {path}")
        return
    run_service(
        RouterSettings, "router", run, fatal=(FileNotFoundError, zenoh.ZError), command="python -m services.router"
    )


if __name__ == "__main__":
    main()
