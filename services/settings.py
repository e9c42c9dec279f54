"""Settings every service shares, read from the environment (each service adds its own prefix)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from services.keys import Keys
from services.sites import feeder_id_of
from services.zenoh_session import TlsFiles, ZenohSession, endpoints

INSECURE_WARNING = (
    "INSECURE MODE: plain TCP to the router, no certificate, no access control; any client on the router can "
    "publish as this service. For development only."
)


def check_link(endpoint: str, *, insecure: bool, prefix: str = "", name: str = "ROUTER") -> None:
    """Refuse an endpoint that is not what the mode says: tls/ when secure, tcp/ only with insecure (the message
    names the variables ``{prefix}{name}`` and ``{prefix}INSECURE``). Several endpoints, comma-separated, are
    the routers of a mesh, nearest first: each must be so."""
    for one in endpoints(endpoint):
        scheme = one.split("/", 1)[0]
        if insecure and scheme != "tcp":
            raise ValueError(f"{prefix}INSECURE=true needs a tcp/ endpoint in {prefix}{name}, got {one}")
        if not insecure and scheme != "tls":
            raise ValueError(f"{prefix}{name}={one} is not tls/...; set {prefix}INSECURE=true for plain TCP")


class LinkSettings(BaseSettings):
    """How a process reaches the router: mutual TLS with its identity's certificate, or, when asked for
    explicitly, plain TCP (``insecure``)."""

    model_config = SettingsConfigDict(extra="ignore", frozen=True, use_attribute_docstrings=True)
    identity: ClassVar[str] = ""
    """Common name of this process's certificate (set by each service's settings class)."""

    router: str = "tls/127.0.0.1:7447"
    """Zenoh endpoint of the router: tls/HOST:PORT, or tcp/HOST:PORT with insecure; a router mesh: its routers
    comma-separated, the nearest first (the others are where the session goes when that one is gone)."""
    certs: Path | None = None
    """Folder of `python -m services.certs`: ca.pem and <identity>.pem/.key."""
    insecure: bool = False
    """Plain TCP without certificates or access control (development only; every service warns at start)."""

    @model_validator(mode="after")
    def _link_is_consistent(self) -> LinkSettings:
        check_link(self.router, insecure=self.insecure, prefix=self.model_config.get("env_prefix", ""))
        return self

    def tls(self) -> TlsFiles | None:
        """This identity's certificate files (None in insecure mode); `FileNotFoundError` says what is missing."""
        if self.insecure:
            return None
        if self.certs is None:
            prefix = self.model_config.get("env_prefix", "")
            raise FileNotFoundError(
                f"no certificates: set {prefix}CERTS to a folder of python -m services.certs, or {prefix}INSECURE=true"
            )
        return TlsFiles.of(self.certs, self.tls_identity)

    @property
    def tls_identity(self) -> str:
        """The common name this process connects as (a per-site process's own, `services.certs.PER_SITE`)."""
        return self.identity

    def open_session(self) -> ZenohSession:
        """A client session to the router as this identity (enter it with ``with``; it waits for the router)."""
        how = "plain TCP" if self.insecure else f"mutual TLS as {self.tls_identity!r}"
        logging.getLogger("services").info("connecting to the router at %s (%s)", self.router, how)
        return ZenohSession(self.router, tls=self.tls())

    def warn_if_insecure(self, log: logging.Logger) -> None:
        """Say loudly, at start, that the link is not secured."""
        if self.insecure:
            log.warning(INSECURE_WARNING)


class SiteSettings(LinkSettings):
    """The site a service serves and where the router is: what every service reads. Subclasses set
    ``env_prefix`` and ``identity``."""

    feeder: str = "34bus"
    """34bus, 123bus, simbench:<code> or pandapower:<path.json> (`simulator.physics.grids`)."""
    site: str = "site1"
    """Charging site name used in key expressions."""
    feeder_id: str | None = None
    """The site's feeder instance in key expressions (dso/<feeder id>/...); default: the feeder's name (a stack
    of one site per network; `services.sites` numbers the instances of a fleet)."""
    chargers: int = Field(default=150, gt=0)
    """Charging ports of the site."""
    log_level: str = "INFO"

    @property
    def keys(self) -> Keys:
        """The key expressions of this site and its feeder instance."""
        return Keys(self.feeder_id or feeder_id_of(self.feeder), self.site)

    def own_site(self) -> dict[str, Any]:
        """The one site these settings name, as the fields of a site list's entry (`services.sites.SiteFields`,
        `SiteSpec`): what a service serves when it is given no list of sites."""
        return {"site": self.site, "feeder": self.feeder, "feeder_id": self.keys.feeder, "chargers": self.chargers}


class ReplaySettings(SiteSettings):
    """A site and the day it replays: what the services that make the day read (the DSO feed and the
    simulator); the agent and the CSMS learn the day from their messages."""

    seed: int = 1
    """Scenario seed when no scenario file is given (the offline evaluation's ``--seed`` convention)."""
    scenario_index: int = Field(default=0, ge=0)
    """Which scenario of the seed (or of the file) to replay."""
    scenario_file: Path | None = None
    """A frozen `.npz` from `simulator.physics.scenario.save_scenarios`; overrides seed."""
    steps: int = Field(default=96, gt=0)
    """Steps of a generated scenario (96 = one day of 15-minute steps)."""
    fleet: str = "homogeneous"
    """EVs of a generated scenario: homogeneous (the paper's) or mixed (EV2Gym's V2G models by registrations)."""
    profiles: str = "auto"
    """Loads and PV of a generated scenario: generated, simbench (a simbench: grid's own year, its test days),
    measured:<path> (a DSO's CSV or Parquet file, `simulator.physics.measured`) or auto (simbench on a simbench:
    grid, generated otherwise)."""

    def replay_case(self) -> dict[str, Any]:
        """The replayed case as keyword arguments of `simulator.physics.scenario_source.ScenarioSource`."""
        names = ("feeder", "chargers", "seed", "scenario_index", "scenario_file", "steps", "fleet", "profiles")
        return {name: getattr(self, name) for name in names}
