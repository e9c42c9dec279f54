"""Agent service settings, from ``CPO_AGENT_*`` environment variables."""

from __future__ import annotations

from pathlib import Path
from typing import ClassVar, Literal

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from cpo_agent.algorithms.lookahead import DEFAULT_LOOKAHEAD, MAX_LOOKAHEAD
from services.keys import ChargersVia
from services.settings import SiteSettings
from services.sites import SiteSpec


class AgentSettings(SiteSettings):
    model_config = SettingsConfigDict(env_prefix="CPO_AGENT_", extra="ignore", frozen=True)
    identity: ClassVar[str] = "cpo_agent"

    policy: str = "pi_td3"
    """Any policy of the evaluation CLI that decides step by step: pi_td3, td3, sac, ppo, cafap, no_charging, mpc
    (persistence forecast); not the oracle or the perfect-forecast MPC, which need the whole scenario."""
    checkpoint: Path | None = None
    """A checkpoint (or SB3 folder) instead of the shipped one."""
    forecast: Literal["persistence", "dso"] = "persistence"
    """What the mpc policy plans on: persistence (the current loads and price persist), or dso: the DSO feed's
    rolling forecast on dso/<feeder>/forecast (a step without one plans on persistence)."""
    mpc_horizon_steps: int = Field(default=16, ge=1, le=96)
    """The mpc's window [steps]; with forecast dso, a feed's forecast shorter than it shortens the window."""
    http_host: str = "127.0.0.1"
    """Where the API listens: loopback by default (plain HTTP, with the login); beyond loopback only over TLS
    (CPO_AGENT_HTTP_TLS_CERT/KEY, or the cpo_agent_https certificate in CPO_AGENT_CERTS), or insecure (said
    loudly)."""
    http_port: int = 8000
    http_tls_cert: Path | None = None
    """The API's server certificate (PEM); default beyond loopback: <CPO_AGENT_CERTS>/cpo_agent_https.pem."""
    http_tls_key: Path | None = None
    """Its private key (PEM); default beyond loopback: <CPO_AGENT_CERTS>/cpo_agent_https.key."""
    api_tokens: Path | None = None
    """The API's token file (`cpo_agent.service.auth`: hashed bearer tokens with roles; the launcher writes
    <out>/api_tokens/tokens.json). Required: without it the agent refuses to start, unless insecure (every route
    open, said at start)."""
    http_allowed_hosts: str = "127.0.0.1,localhost,[::1]"
    """Host names the API answers by, comma-separated (others get 400: no DNS rebinding from an operator's
    browser); add the name the API is reached by where it listens beyond loopback."""
    feed_timeout_s: float = Field(default=0.5, gt=0)
    """How long a step waits for its DSO feed data once the fleet telemetry is in."""
    max_feed_age_steps: int = Field(default=4, ge=0)
    """Up to this many steps old, the last feed stands in for a missing one; beyond, the safe fallback."""
    topology_timeout_s: float = Field(default=10.0, ge=0)
    """How long to wait at start for the DSO's topology before running unverified."""
    shield: bool = True
    """Project the policy's setpoints onto the 0.95-1.05 p.u. band linearised at each step's operating point
    (`cpo_agent.algorithms.shield`; the setpoints then name the policy <policy>+shield); off: the policy's own."""
    shield_lookahead: float = Field(default=DEFAULT_LOOKAHEAD, ge=0, le=MAX_LOOKAHEAD, allow_inf_nan=False)
    """The shield's look-ahead on the DSO's forecast the policy waits for (`cpo_agent.algorithms.lookahead`): the
    weight of what the energy it moves is worth at the coming steps; 0: each step corrected alone. A policy that
    reads no forecast is always shielded step by step."""
    departure_floor: bool = True
    """Raise the shielded decisions of the shipped PI-TD3 to the departure floor where those setpoints keep the
    step's band (`cpo_agent.algorithms.departure_floor`: each EV charges at least what full power later cannot
    cover, that many steps before it leaves), at the margin chosen on the feeder's validation days
    (``VALIDATED_MARGIN_STEPS``: 34bus 6, 123bus 2; the setpoints name it <policy>+floor+shield). Another policy,
    checkpoint or feeder is floored only at CPO_AGENT_DEPARTURE_FLOOR_MARGIN_STEPS; off: never."""
    departure_floor_margin_steps: float | None = Field(default=None, ge=0, le=96, allow_inf_nan=False)
    """The departure floor's margin [steps] for any policy, checkpoint and feeder (None: the validated one)."""
    database_url: str | None = None
    """The system of record (`services.records`): sqlite:///PATH or postgresql+psycopg://USER@HOST/DB; None:
    records off (no /sessions). The launcher sets <out>/records.sqlite (or --database-url)."""
    sites: list[SiteSpec] = Field(default_factory=list)
    """Every site this agent decides, as JSON: [{"site": "site1", "feeder": "34bus", "feeder_id": "34bus-1",
    "chargers": 150}, ...] (`services.sites`; the launcher's --sites writes it); empty: the one site of
    CPO_AGENT_SITE, CPO_AGENT_FEEDER, CPO_AGENT_FEEDER_ID and CPO_AGENT_CHARGERS."""
    spool_dir: Path | None = None
    """With records on: keep each site's last published steps here until the journal has them
    (`cpo_agent.service.spool`, a folder per lease holder and site), so that a kill between the setpoints and the
    records loses no row once the agent is restarted; None: no spool (a standby still witnesses them). The launcher
    sets <out>/cpo_agent_spool."""
    standby: bool = False
    """Start as the standby of every site: take the inputs in, decide nothing, and take a site over once the
    liveliness token of the agent deciding it (alive/<site>/cpo_agent) is gone. An agent that starts while another
    holds a site's token is that site's standby too, so a restarted agent does not take its sites back."""
    lease_ttl_s: float = Field(default=3.0, gt=0)
    """With records on, each site's decider holds a lease in the records database (`services.records.leases`),
    renewed 3 times per ttl: a standby takes the site over once the lease went this long unrenewed (a frozen
    decider), or at once when the decider's liveliness token goes (a killed one)."""
    instance: str = ""
    """This agent's name as a lease holder (empty: <hostname>:<http_port>): an agent restarted under the same name
    takes its own sites back at once, with a new epoch."""
    dso_interface: Literal["zenoh", "openadr3", "both"] = "zenoh"
    """How the DSO speaks to this agent: zenoh (the DSO feed of the network, its bus loads and forecast: the
    paper's full information) or openadr3 (limits only: the agent is the CPO's VEN of the DSO's Grid-Aware
    Charging programme, `cpo_agent.service.ven`; it decides without the network, each EV charging to its target,
    within the limit in force at its grid connection) or both (the feed and the limits: the policy acts on the
    network, and the shield keeps the band within the limit, its LP carrying the site's total as a row)."""
    openadr: Path | None = None
    """With openadr3: the VEN's credentials (JSON: vtn_url, client_id, client_secret, ven_name, connections {site:
    EAN18}, ca); the launcher writes <out>/openadr/ven.json."""
    vtn_poll_s: float = Field(default=30.0, gt=0)
    """With openadr3: how often the VEN polls the VTN (a webhook notification polls at once)."""
    vtn_webhook: bool = True
    """With openadr3: subscribe to the VTN's notifications (webhook to /openadr/notifications); off: polling alone
    (what a VEN behind a firewall that the VTN cannot call does)."""
    vtn_timeout_s: float = Field(default=120.0, gt=0)
    """With openadr3: the VTN silent this long, the site is held to the safe-mode event's limit until it answers."""
    chargers_via: ChargersVia = ChargersVia.ZENOH
    """Where the fleet telemetry comes from: the simulator's chargers (zenoh) or the CSMS gateway (ocpp)."""
