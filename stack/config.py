"""One local stack, declared once (`StackConfig`): which services run, on which feeders and sites, with which
certificates, ports and records; and the settings each service reads, derived from its own settings class
(`SERVICE_SETTINGS`): a `StackConfig` field goes to each service whose settings have a field of the same name,
`extra` adds service-specific fields by name, and the class validates the values and names the variables by its
prefix. Making a config touches no disk; `stack.local.LocalStack` prepares the run's folder."""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from functools import cached_property
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic_settings import BaseSettings

from cpo_agent.csms.config import CsmsSettings, CsmsSite
from cpo_agent.service.config import AgentSettings
from dso_feed.config import FeedSettings, FeedSite
from dso_feed.vtn.config import VtnSettings
from services.keys import ChargersVia
from services.records import sqlite_url
from services.router import RouterSettings
from services.settings import ReplaySettings
from services.sites import SitesError, SiteSpec, feeder_id_of, parse_sites
from simulator.physics import feeders
from simulator.physics.forecast import DEFAULT_FORECAST_ERROR
from simulator.physics.scenario import default_chargers
from simulator.service.config import SimSettings

from .fields import settings_environment
from .openadr import vtn_settings
from .options import StackError, check_options

SERVICE_SETTINGS: dict[str, type[BaseSettings]] = {
    "router": RouterSettings,
    "dso_feed": FeedSettings,
    "cpo_agent": AgentSettings,
    "simulator": SimSettings,
    "csms": CsmsSettings,
    "vtn": VtnSettings,
}
START_ORDER = ("router", "dso_feed", "cpo_agent", "csms", "simulator")
"""With ``--dso-interface openadr3`` the DSO's VTN (``vtn``) runs where the DSO feed would."""
"""The CSMS gateway runs only when the chargers are reached through OCPP (`StackConfig.chargers_via`)."""


def service_of(process: str) -> str:
    """The service a process of the stack runs: ``simulator@site2`` is a ``simulator``, ``router@2`` a ``router``."""
    return process.partition("@")[0]


DEMO_SCENARIO_INDEX = 1
"""The scenario of a seed the stack replays unless told: a day with voltage stress (k = 1 of seed 1)."""


@dataclass(frozen=True)
class StackConfig:
    """One local stack, declared once: the launcher's options and defaults are these fields (`stack.launch`).
    Fields named like a service setting are that setting (see the module doc)."""

    out: Path = Path("runs/demo")
    """Logs, summary and plots (the simulator's summary.json / power_kw.npy / vm_pu.npy)."""
    feeder: str = "34bus"
    """34bus, 123bus, simbench:<code> (e.g. simbench:1-LV-semiurb4--0-sw) or pandapower:<path.json>."""
    chargers: int = 0
    """Charging ports of the site, and of every --sites part that names none; 0: the feeder's own default (150 on
    34bus, 500 on 123bus: the shipped policies' sizes)."""
    seed: int = 1
    """Scenario seed (the evaluation CLI's convention)."""
    scenario_index: int | None = None
    """Scenario k of the seed or of the scenario file; default: 1 of a seed (a day with voltage stress), 0 of a
    file."""
    steps: int = 96
    """Steps per day."""
    scenario_file: Path | None = None
    """A frozen .npz replay instead of the seed."""
    policy: str = "pi_td3"
    """Any step-by-step policy of the evaluation CLI."""
    forecast: str = "persistence"
    """What --policy mpc plans on: persistence, or dso (the DSO feed's rolling forecast, dso/<feeder>/forecast)."""
    forecast_error: float = DEFAULT_FORECAST_ERROR
    """The DSO feed's forecast error four hours ahead, one standard deviation (simulator.physics.forecast)."""
    forecast_horizon_steps: int = 16
    """Steps of forecast the DSO feed publishes (0-96)."""
    mpc_horizon_steps: int = 16
    """The mpc's window [steps] (1-96; with --forecast dso at most --forecast-horizon-steps; docs/results.md)."""
    checkpoint: Path | None = None
    """A checkpoint instead of the shipped policy."""
    step_seconds: float = 0.0
    """Wall seconds per step; 0 = as fast as possible."""
    days: int = 1
    """Days to replay; 0 runs until stopped."""
    router_port: int = 7447
    """Zenoh router port on 127.0.0.1."""
    http_port: int = 8000
    """Status API and dashboard port."""
    http_host: str = "127.0.0.1"
    """Where the agent's API listens: 127.0.0.1 (plain HTTP, with the login), or an address beyond loopback
    (0.0.0.0: every interface), served over HTTPS with the run's own certificate (cpo_agent_https, trusted through
    <certs>/ca.pem); plain HTTP there only with --insecure."""
    certs: Path | None = None
    """Folder of python -m services.certs; default: a fresh set in <out>/certs."""
    insecure: bool = False
    """Plain TCP, no certificates, no access control (development only)."""
    chargers_via: ChargersVia = ChargersVia.OCPP
    """ocpp: through the CSMS gateway to OCPP charge points; zenoh: the agent's setpoints direct to the simulator."""
    csms_port: int = 9000
    """CSMS gateway (OCPP websocket) port on 127.0.0.1."""
    external_charge_points: tuple[int, ...] = ()
    """Charger ids (as in the setpoints) left to real charge points, e.g. 3,7 (ocpp); their credentials go to
    <out>/charge_points/<id>.json."""
    fleet: str = "homogeneous"
    """EVs of the generated day: homogeneous (the paper's EVs) or mixed (EV2Gym's V2G models, each its own
    limits; `simulator.physics.fleet.FLEETS`)."""
    profiles: str = "auto"
    """Loads and PV of the generated day: generated (the rl-adn series on the grid), simbench (a simbench: grid's
    own year, its held-out test days), measured:<path> (a DSO's CSV or Parquet file of its own measurements,
    `simulator.physics.measured`) or auto (simbench on a simbench: grid, generated otherwise)."""
    ocpp_versions: tuple[str, ...] = ("2.1",)
    """OCPP versions of the emulated charge points (1.6, 2.0.1, 2.1), dealt out to the chargers in turn."""
    shield: bool = True
    """Project the policy's setpoints onto the voltage band at every step (`cpo_agent.algorithms.shield`)."""
    records: bool = True
    """Keep the system of record (`services.records`: /sessions, /decisions); off: no database."""
    database_url: str | None = None
    """The records database: postgresql+psycopg://USER@HOST/DB or sqlite:///PATH; default: a fresh
    <out>/records.sqlite per run."""
    sites: str | None = None
    """Many sites in one stack: KIND:COUNT[:CHARGERS],... (e.g. 34bus:4,123bus:1; `services.sites`): each site on a
    feeder instance of its own with its own day (scenario index + k for site k) and simulator process; one DSO
    feed, one agent and (ocpp) one CSMS serve them all. Default: one site of --feeder and --chargers."""
    routers: int = 1
    """Zenoh routers, peered into a mesh over mutual TLS (their own router_link certificates) on --router-port,
    +1, ...; the services connect to them in turn, each with the others as fall-back."""
    standby_agent: bool = False
    """A second agent process (cpo_agent@standby, status API on --http-port + 1) as the standby of every site:
    it takes a site over when the deciding agent's liveliness token goes (CPO_AGENT_STANDBY)."""
    dso_interface: str = "zenoh"
    """zenoh (the DSO's feed of its network, loads and forecast: the paper's full information), openadr3 (limits
    only: its OpenADR 3 VTN, GAC 2.2, on --vtn-port, certificate and clients in <out>/openadr/; the agent its VEN) or
    both (the feed and the VTN: the policy acts on the network, the shield's LP keeps the site within the limit)."""
    vtn_port: int = 8443
    """The DSO's VTN on 127.0.0.1 (HTTPS unless --insecure)."""
    vtn_base_kw: float = 0.0
    """openadr3: each site's import limit outside 16:00-20:30 local [kW] (also its export limit); 0: half its
    chargers' charging power."""
    vtn_cut_kw: float = 0.0
    """openadr3: its import limit 16:00-20:30 local, the field's congestion window [kW]; 0: a tenth of its chargers'
    charging power."""
    vtn_limits: str = "congestion"
    """openadr3: congestion (the profile of --vtn-base-kw and --vtn-cut-kw) or grid (the DSO's network and forecast:
    the largest import and export that keep the band and every rating, simulator.physics.hosting)."""
    vtn_republish_steps: int = 0
    """openadr3, grid: every this many steps the rest of the day again from the DSO's forecast made then (0: never)."""
    extra: dict[str, dict[str, Any]] = field(default_factory=dict)
    """More settings per service by field name: {"simulator": {"setpoint_timeout_s": 1}}."""
    chargers_given: int | None = None
    """What --chargers said (0: nothing), for the sites' parts that name no count of their own: set when the
    config is made, kept by `dataclasses.replace`."""

    def __post_init__(self) -> None:
        # Frozen: the few values resolved here are set once, while the config is made.
        resolve = object.__setattr__
        resolve(self, "chargers_via", ChargersVia(self.chargers_via))  # "ocpp" as well as ChargersVia.OCPP
        check_options(self)
        if self.chargers_given is None:
            resolve(self, "chargers_given", self.chargers)
        if self.sites is not None:
            try:
                specs = parse_sites(self.sites, chargers=self.site_chargers)
            except SitesError as error:
                raise StackError(str(error)) from None
            if len(specs) == 1:  # one site: the stack of --feeder and --chargers, as before
                for name, value in (("feeder", specs[0].feeder), ("chargers", specs[0].chargers), ("sites", None)):
                    resolve(self, name, value)
            elif self.external_charge_points:
                raise StackError(
                    f"--external-charge-points runs with one site; --sites {self.sites} is {len(specs)} sites"
                )
        networks = {self.feeder} if self.sites is None else {s.feeder for s in parse_sites(self.sites, chargers=1)}
        for name in sorted(networks):
            try:  # a grid the importer cannot take is named before anything starts
                feeders.load(name)
            except feeders.FeederError as error:
                raise StackError(f"--feeder {name}: {error}") from None
        if not self.chargers:
            resolve(self, "chargers", default_chargers(self.feeder))

    @cached_property
    def site_specs(self) -> list[SiteSpec]:
        """Every site of the stack, in order (one: the site of ``feeder`` and ``chargers``); read once."""
        if self.sites is None:
            return [
                SiteSpec(site="site1", feeder=self.feeder, feeder_id=feeder_id_of(self.feeder), chargers=self.chargers)
            ]
        return parse_sites(self.sites, chargers=self.site_chargers)

    @property
    def site_chargers(self) -> int | Callable[[str], int]:
        """The chargers of a --sites part that names none: --chargers, or else each feeder's default."""
        return self.chargers_given or default_chargers

    @property
    def many_sites(self) -> bool:
        """More than one site: a simulator process per site (named ``simulator@<site>``), one feed serving all."""
        return self.sites is not None

    def site_scenario_index(self, k: int) -> int:
        """The scenario site k replays (each site its own day: the stack's scenario index + k)."""
        return self.replay_index + k

    def site_out(self, site: str) -> Path:
        """Where one site's simulator writes its summary, arrays and state (a stack of many sites)."""
        return self.out / "sites" / site

    def site_charge_points(self, site: str) -> Path:
        """One site's OCPP credentials (a stack of many sites: their ids prefixed by the site, SITE2-CP0001)."""
        return self.site_out(site) / "charge_points"

    def csms_sites(self) -> list[CsmsSite]:
        """Every site as the CSMS serves it: its charge point files and its replay's start."""
        return [
            CsmsSite(
                **asdict(spec),
                registry=self.site_charge_points(spec.site) / "registry.json",
                id_tokens=self.site_charge_points(spec.site) / "id_tokens.json",
                clock_start=self.replay_start(k),
            )
            for k, spec in enumerate(self.site_specs)
        ]  # fmt: skip

    @property
    def replay_index(self) -> int:
        """The scenario the stack replays (`scenario_index` with its default resolved)."""
        if self.scenario_index is not None:
            return self.scenario_index
        return 0 if self.scenario_file is not None else DEMO_SCENARIO_INDEX

    @property
    def router_endpoint(self) -> str:
        """The first router's endpoint (where the stack's own probes connect)."""
        return self.router_endpoints[0]

    @property
    def router_endpoints(self) -> list[str]:
        """Every router's endpoint, in order."""
        scheme = "tcp" if self.insecure else "tls"
        return [f"{scheme}/127.0.0.1:{self.router_port + k}" for k in range(self.routers)]

    def routers_of(self, service: str) -> str:
        """The routers a service connects to, nearest first: the services take the routers in turn."""
        others = [name for name in self.services if service_of(name) != "router"]
        start = others.index(service) % self.routers if service in others else 0
        ring = self.router_endpoints[start:] + self.router_endpoints[:start]
        return ",".join(ring)

    @property
    def csms_url(self) -> str:
        """Where charge points connect (append their id)."""
        return f"{'ws' if self.insecure else 'wss'}://127.0.0.1:{self.csms_port}/ocpp"

    @property
    def charge_points(self) -> Path:
        """The folder of the OCPP credentials (`services.charge_points`)."""
        return self.out / "charge_points"

    @property
    def api_tokens(self) -> Path:
        """Where the run's API tokens are: ``tokens.json`` (hashed, what the agent reads) and one
        ``<role>.token`` per role (owner-only), written when the stack is prepared."""
        return self.out / "api_tokens"

    @property
    def records_url(self) -> str | None:
        """The database every service that writes records uses (None: records off)."""
        if not self.records:
            return None
        return self.database_url or sqlite_url(self.out / "records.sqlite")

    @property
    def services(self) -> tuple[str, ...]:
        """The processes this stack runs, in start order (many sites: one DSO feed serving every feeder instance,
        ``simulator@<site>`` for each site)."""
        names = self._processes()
        if not self.openadr:
            return names
        vtn = ("vtn",) if self.dso_interface == "openadr3" else ("dso_feed", "vtn")  # both: the feed and the VTN
        return tuple(p for n in names for p in (vtn if n == "dso_feed" else (n,)))

    @property
    def openadr(self) -> bool:
        """The DSO speaks OpenADR 3 (its VTN instead of its zenoh feed, or beside it with ``both``)."""
        return self.dso_interface in ("openadr3", "both")

    @property
    def openadr_folder(self) -> Path:  # the DSO's VTN files (`stack.openadr`)
        return self.out / "openadr"

    @property
    def vtn_url(self) -> str:
        return f"{'http' if self.insecure else 'https'}://127.0.0.1:{self.vtn_port}"

    def _processes(self) -> tuple[str, ...]:
        agents = ("cpo_agent", "cpo_agent@standby") if self.standby_agent else ("cpo_agent",)
        routers = ("router", *(f"router@{k}" for k in range(2, self.routers + 1)))
        if self.many_sites:
            names = [spec.site for spec in self.site_specs]
            csms = ("csms",) if self.chargers_via is ChargersVia.OCPP else ()
            return (*routers, "dso_feed", *agents, *csms, *(f"simulator@{n}" for n in names))
        single = [s for s in START_ORDER if s != "csms" or self.chargers_via is ChargersVia.OCPP]
        at = single.index("cpo_agent")
        return (*routers, *single[1:at], *agents, *single[at + 1 :])

    def processes_of(self, service: str) -> list[str]:
        """The processes of one service, in start order (the routers of a mesh, the simulators of many sites)."""
        return [name for name in self.services if service_of(name) == service]

    def stack_settings(self) -> ReplaySettings:
        """The case the services replay, as they read it from their environment."""
        return ReplaySettings.model_validate(self._values(ReplaySettings))

    def settings(self, service: str) -> BaseSettings:
        """The settings ``service`` (a process name: ``simulator@site2`` is site2's simulator) will read from its
        environment, validated here first."""
        base, _, site = service.partition("@")
        settings_class = SERVICE_SETTINGS[base]
        extra = {key.lower(): value for key, value in self.extra.get(base, {}).items()}
        unknown = sorted(set(extra) - set(settings_class.model_fields))
        if unknown:
            raise StackError(f"{service} has no setting {', '.join(unknown)}")
        if base == "vtn":  # the VTN's files in <out>/openadr/, the replay's days instead of the two after now
            values = vtn_settings(self.openadr_folder, port=self.vtn_port, insecure=self.insecure) | extra
        else:
            values = self._values(settings_class) | extra
        if base == "cpo_agent" and site == "standby":
            values |= {"standby": True, "http_port": self.http_port + 1}
        elif site and base != "router":
            values |= self._site_values(settings_class, site)
        if self.routers > 1 and base == "router":
            k = int(site or 1) - 1
            values |= {"listen": self.router_endpoints[k], "peers": self.router_endpoints[:k], "mesh": True}
        elif self.routers > 1:
            values |= {"router": self.routers_of(service)}
        try:
            return settings_class(**values)
        except ValidationError as exc:
            raise StackError(f"invalid settings for {service}: {exc}") from None

    def environment(self, service: str) -> dict[str, str]:
        """The process environment of ``service``: ours without any service's variables, plus its settings."""
        prefixes = tuple(cls.model_config.get("env_prefix", "") for cls in SERVICE_SETTINGS.values())
        env = {k: v for k, v in os.environ.items() if not k.startswith(prefixes)}
        env["PYTHONUNBUFFERED"] = "1"
        env.update(settings_environment(self.settings(service)))
        return env

    def _values(self, settings_class: type[BaseSettings]) -> dict[str, Any]:
        names = settings_class.model_fields
        derived: dict[str, Any] = {
            "router": self.router_endpoint,
            "listen": self.router_endpoint,
            "summary_dir": self.out,
            "csms_url": self.csms_url,
            "registry": self.charge_points / "registry.json",
            "id_tokens": self.charge_points / "id_tokens.json",
            "charge_points": self.charge_points / "site.json",
            "database_url": self.records_url,
            "spool_dir": self.out / "cpo_agent_spool",
            "state_file": self.out / "simulator_state.json",
            "api_tokens": self.api_tokens / "tokens.json",
            "scenario_index": self.replay_index,
        }
        if self.chargers_via is ChargersVia.OCPP and settings_class is CsmsSettings:
            derived["clock_start"] = self.replay_start()
        if self.insecure:
            derived["certs"] = None
        if self.many_sites and settings_class is AgentSettings:
            derived["sites"] = self.site_specs
        if self.openadr and settings_class is AgentSettings:
            derived["openadr"] = self.openadr_folder / "ven.json"
        if self.dso_interface == "openadr3" and settings_class is SimSettings:
            derived["dso_feed"] = False
        if self.many_sites and settings_class is FeedSettings:
            derived["sites"] = [
                FeedSite(**asdict(spec), scenario_index=self.site_scenario_index(k))
                for k, spec in enumerate(self.site_specs)
            ]
        if self.many_sites and settings_class is CsmsSettings:
            derived["sites"] = self.csms_sites()
        if self.many_sites and settings_class is RouterSettings:
            derived["sites"] = [(spec.feeder_id, spec.site) for spec in self.site_specs]
        # The stack's own fields, not the services':
        own = ("sites", "standby_agent", "routers", "chargers_given", "vtn_port", "vtn_base_kw", "vtn_cut_kw",
               "vtn_limits", "vtn_republish_steps")  # fmt: skip
        values = {f.name: getattr(self, f.name) for f in fields(self) if f.name in names and f.name not in own}
        return values | {name: value for name, value in derived.items() if name in names}

    def _site_values(self, settings_class: type[BaseSettings], site: str) -> dict[str, Any]:
        """One site's process of a stack of many: its site, feeder instance, chargers and day, its own output
        folder, and its /metrics port moved by 10 per site (site1 keeps the launcher's)."""
        specs = self.site_specs
        k = [spec.site for spec in specs].index(site)
        spec, out = specs[k], self.site_out(site)
        values: dict[str, Any] = {
            **asdict(spec), "scenario_index": self.site_scenario_index(k),
            "summary_dir": out, "state_file": out / "simulator_state.json",
            "charge_points": self.site_charge_points(site) / "site.json",
            "sites": [],  # one site's process (a feed of one feeder instance, e.g. on a host of its own)
            "site_identity": True,  # a stack of many sites: each site's simulator connects as simulator@<site>
        }  # fmt: skip
        names = settings_class.model_fields
        values = {name: value for name, value in values.items() if name in names}
        if "metrics_port" in names:
            base = {FeedSettings: "dso_feed", SimSettings: "simulator"}.get(settings_class)
            port = self.extra.get(base or "", {}).get("metrics_port", 0)
            values["metrics_port"] = port + 10 * k if port else 0
        return values

    def replay_start(self, k: int = 0) -> Any:
        """When the replayed day (of site k) begins: the simulated clock the CSMS speaks before the first step."""
        from simulator.physics.scenario_source import ScenarioSource

        case = self.stack_settings().replay_case()
        if self.many_sites:
            spec = self.site_specs[k]
            case |= {"feeder": spec.feeder, "chargers": spec.chargers, "scenario_index": self.site_scenario_index(k)}
        return ScenarioSource(**case).day(0).start.to_pydatetime()
