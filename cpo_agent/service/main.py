"""The agent service loop: decide as soon as a step's fleet telemetry and feed data are in (or the feed's wait
is over), publish the setpoints, and serve the status API from a uvicorn thread."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import torch
import uvicorn

from cpo_agent.algorithms import registry
from cpo_agent.algorithms.departure_floor import VALIDATED_MARGIN_STEPS
from cpo_agent.algorithms.policies import Policy, is_planner, keeps_row_state
from services import codec
from services.codec import MessageError
from services.keys import ChargersVia, alive_at_every_site, forecast_limit_bytes, payload_limit_bytes
from services.lifecycle import require_free_port, run_service
from services.records import Records, RecordWriter, connect, ensure_schema
from services.records.leases import Leases
from services.schemas import Topology
from services.sites import SiteSpec
from services.zenoh_session import ZenohSession
from simulator.physics import feeders
from simulator.physics.layout import ObservationLayout
from simulator.physics.runtime import set_threads

from .config import AgentSettings
from .controller import Controller, Limits
from .journal import Journal
from .leadership import Leadership
from .listening import PlainBeyondLoopback, api_access, api_tls
from .models import PolicyInfo
from .routes import build_app
from .sites import SiteFleet, subscriptions
from .spool import folder_name
from .ven import Ven, VenCredentials

log = logging.getLogger("cpo_agent")


def policy_info(policy: Any, settings: AgentSettings) -> dict[str, Any]:
    metadata = getattr(policy, "metadata", {})
    keep = [key for key in PolicyInfo.model_fields if key not in ("name", "checkpoint")]  # the checkpoint's own
    return {
        "name": policy.name,
        "checkpoint": str(settings.checkpoint) if settings.checkpoint else "shipped",
        **{key: metadata[key] for key in keep if key in metadata},
    }


def agent_sites(settings: AgentSettings) -> list[SiteSpec]:
    """The sites this agent decides: ``CPO_AGENT_SITES``, or else the one site of its site settings."""
    return list(settings.sites) if settings.sites else [SiteSpec(**settings.own_site())]


def build_controller(settings: AgentSettings, journal: Journal | None = None) -> tuple[Controller, dict[str, Any]]:
    """The controller of the agent's (first) site."""
    fleet, info = build_fleet(settings, lambda: journal)
    return fleet.first, info


def build_fleet(
    settings: AgentSettings, journal: Callable[[], Journal | None] = lambda: None
) -> tuple[SiteFleet, dict[str, Any]]:
    """One controller per site; sites of the same network and size share the policy (one forward pass for all of
    them that are ready together), except a policy with state per batch row (`SiteFleet`)."""
    shared: dict[tuple[str, int], Any] = {}
    controllers, info = [], None
    ven = open_ven(settings)
    # Limits only (OpenADR 3): no feed to wait for, a step is decided once its fleet telemetry is in.
    limits_only = settings.dso_interface == "openadr3"
    feed_timeout_s = 0.0 if limits_only else settings.feed_timeout_s
    limits = Limits(feed_timeout_s=feed_timeout_s, max_feed_age_steps=settings.max_feed_age_steps)
    for spec in agent_sites(settings):
        feeder = feeders.load(spec.feeder)
        policy = shared.get((spec.feeder, spec.chargers))
        if policy is None:
            policy = registry.load_policy(
                # Limits only (OpenADR 3): no network to act on, so no trained policy either (`limits_only`).
                "limits_only" if limits_only else settings.policy,
                feeder=feeder,
                n_chargers=spec.chargers,
                checkpoint=None if limits_only else settings.checkpoint,
                forecast=settings.forecast,
                horizon=settings.mpc_horizon_steps,
            )
            if is_planner(policy):
                raise registry.PolicyError(f"policy {settings.policy!r} plans whole scenarios and cannot run online")
            observation_size = ObservationLayout(feeder.n_buses, spec.chargers).size
            policy.act(torch.zeros(1, observation_size, dtype=torch.float64))  # warm up torch before the first step
            if not keeps_row_state(policy):  # the MPC keeps each row's plan: one object per site
                shared[(spec.feeder, spec.chargers)] = policy
        keys = spec.keys
        controllers.append(
            Controller(
                keys=keys,
                feeder=feeder,
                n_chargers=spec.chargers,
                policy=policy,
                limits=limits,
                fleet_key=keys.fleet_of(settings.chargers_via),
                journal=journal(),
                shield=settings.shield,
                shield_lookahead=settings.shield_lookahead,
                ven=ven,
                limits_only=limits_only,
                redecide_on_limit=settings.chargers_via is ChargersVia.OCPP,
                floor_margin_steps=None if limits_only else floor_margin_steps(settings, policy, spec.feeder),
            )
        )
        info = info or policy_info(policy, settings)
    assert info is not None
    return SiteFleet(controllers), info


def floor_margin_steps(settings: AgentSettings, policy: Policy, feeder: str) -> float | None:
    """The in-band departure floor's margin for a site's shielded decisions (`AgentSettings.departure_floor`), or
    None: the shipped PI-TD3's validated one, or the one configured for any policy."""
    if not settings.departure_floor or not settings.shield:
        return None
    if settings.departure_floor_margin_steps is not None:
        return settings.departure_floor_margin_steps
    shipped = policy.name == "pi_td3" and settings.checkpoint is None
    return VALIDATED_MARGIN_STEPS.get(feeder) if shipped else None


def open_ven(settings: AgentSettings) -> Ven | None:
    """The CPO's VEN when the DSO speaks OpenADR 3 (`cpo_agent.service.ven`), else None."""
    if settings.dso_interface == "zenoh":
        return None
    if settings.openadr is None or not settings.openadr.is_file():
        raise registry.PolicyError(
            f"CPO_AGENT_DSO_INTERFACE=openadr3 needs the VEN's credentials in CPO_AGENT_OPENADR, got {settings.openadr}"
        )
    scheme = "http" if api_tls(settings) is None else "https"
    host = "127.0.0.1" if settings.http_host in ("0.0.0.0", "::") else settings.http_host
    callback = f"{scheme}://{host}:{settings.http_port}/openadr/notifications" if settings.vtn_webhook else None
    return Ven(VenCredentials.read(settings.openadr), poll_s=settings.vtn_poll_s, timeout_s=settings.vtn_timeout_s,
               callback_url=callback)  # fmt: skip


def open_records(settings: AgentSettings) -> tuple[RecordWriter | None, Records | None]:
    """The writer of decisions and the reader behind /sessions and /decisions (None, None: records off). A
    database that cannot be reached at start degrades the agent (/health), it does not stop it."""
    if settings.database_url is None:
        return None, None
    engine = connect(settings.database_url)
    try:
        ensure_schema(engine)
    except Exception as error:
        log.error("records database %s not ready (%s): decisions are queued until it is", engine.url, error)
    return RecordWriter(engine, service="cpo_agent"), Records(connect(settings.database_url))


def resume(controller: Controller, records: Records) -> None:
    """Pick up where a previous run of the agent was: its last recorded decision, the day's decisions per mode
    and the dashboard's history (the next step's telemetry decides as usual)."""
    try:
        last = records.last_decision(site=controller.keys.site)
        if last is None:
            return
        recorded = records.decisions(epoch=last["epoch"])
    except Exception as error:
        log.error("no resume from the records (%s): starting afresh", error)
        return
    with controller.lock:
        controller.resumed_from = {"epoch": last["epoch"], "step": last["step"], "time": last["time"]}
        controller.last_decided_step = int(last["step"])
        controller.stats.modes.update(d["mode"] for d in recorded)
        for d in recorded[-controller.stats.history.maxlen if controller.stats.history.maxlen else 0 :]:
            controller.stats.history.append({
                "epoch": d["epoch"], "step": d["step"], "time": d["time"], "mode": d["mode"],
                "charge_kw": d["charge_kw"], "discharge_kw": d["discharge_kw"],
                "vm_min_pu": d["vm_min_pu_measured"], "vm_max_pu": d["vm_max_pu_measured"],
            })  # fmt: skip
    log.info(
        "site %s: resuming after step %d of replay %s (%d decisions recorded)",
        controller.keys.site, last["step"], last["epoch"], len(recorded),
    )  # fmt: skip


def verify_topology(
    session: ZenohSession, controller: Controller, settings: AgentSettings, stop: threading.Event
) -> None:
    deadline = time.monotonic() + settings.topology_timeout_s
    while not stop.is_set() and time.monotonic() < deadline:
        payload = session.query(controller.keys.topology, timeout_s=1.0)
        if payload is not None:
            controller.verify_topology(codec.decode(payload, Topology))  # a wrong feeder ends the service
            log.info("topology of %s verified against the DSO feed", controller.keys.feeder)
            return
        time.sleep(0.2)
    log.warning("no topology from the DSO feed after %.0f s; running unverified", settings.topology_timeout_s)


def run(settings: AgentSettings, stop: threading.Event) -> None:
    require_free_port(settings.http_host, settings.http_port, setting="CPO_AGENT_HTTP_PORT (launcher: --http-port)")
    set_threads(1)
    writer, records = open_records(settings)
    try:
        serve(settings, stop, writer, records)
    finally:
        if writer is not None:
            writer.close()


def serve(settings: AgentSettings, stop: threading.Event, writer: RecordWriter | None, records: Records | None) -> None:
    tls = api_tls(settings)
    fleet, info = build_fleet(settings, lambda: Journal(writer) if writer is not None else None)
    controllers = list(fleet.controllers.values())
    if records is not None:
        for controller in controllers:
            resume(controller, records)
        if settings.spool_dir is not None:  # what this agent published before a restart and may not have recorded
            restored = fleet.open_spools(settings.spool_dir / folder_name(holder_name(settings)))
            log.info("spool %s: %d published step(s) kept from before", settings.spool_dir, restored)
    server = uvicorn.Server(
        uvicorn.Config(
            build_app(
                fleet,
                info,
                access=api_access(settings),
                records=records,
                writer=writer,
                allowed_hosts=[h.strip() for h in settings.http_allowed_hosts.split(",") if h.strip()],
            ),
            host=settings.http_host,
            port=settings.http_port,
            ssl_certfile=None if tls is None else str(tls[0]),
            ssl_keyfile=None if tls is None else str(tls[1]),
            log_level="warning",
            timeout_graceful_shutdown=1,  # open dashboards (server-sent events) must not hold up SIGTERM
        )
    )
    steered = settings.chargers_via.steering_service
    with settings.open_session() as session:
        for controller in controllers:
            controller.gate.transport_drops = session.dropped
            limit = payload_limit_bytes(controller.feeder.n_buses, controller.n_chargers)
            for key in subscriptions(controller):
                if key == controller.keys.forecast:
                    session.subscribe(key, max_bytes=forecast_limit_bytes(controller.feeder.n_buses))
                else:
                    session.subscribe(key, max_bytes=limit)
            session.declare(controller.keys.setpoints)
        ven = fleet.first.ven
        for controller in controllers:
            if not controller.limits_only:
                verify_topology(session, controller, settings, stop)
        if ven is not None:  # the limits in force before the first step; then polled (and notified) in the back
            if not ven.poll_once():
                log.warning("the VTN did not answer at start: safe mode until it does")
            threading.Thread(target=ven.run, args=(stop,), name="ven", daemon=True).start()
        leadership = open_leadership(settings, session, controllers)
        leased = leadership is not None and leadership.start(standby=settings.standby)
        http = threading.Thread(target=server.run, name="http", daemon=True)
        http.start()
        start_deciding(settings, session, controllers, stop, leadership=leadership, leased=leased)
        if leadership is not None:
            threading.Thread(target=leadership.run, args=(stop,), name="leases", daemon=True).start()
        watch = threading.Thread(
            target=watch_charger_links, args=(session, fleet, steered, stop, leadership), daemon=True
        )
        watch.start()
        log.info(
            "running %s for %s; status on %s://%s:%d/status",
            info["name"],
            ", ".join(f"{c.keys.site} ({c.feeder.name}/{c.n_chargers} chargers)" for c in controllers),
            "http" if tls is None else "https",
            settings.http_host,
            settings.http_port,
        )
        try:
            while not stop.is_set():
                received = session.next(timeout_s=fleet.wait_s(time.monotonic()))
                while received is not None:  # take in everything that is there, so that sites ready together batch
                    fleet.receive(received)
                    received = session.next(timeout_s=0.0)
                recut_on_new_limits(session, controllers)
                decide_ready(session, fleet, records)
        finally:
            server.should_exit = True
            http.join(timeout=5)
    log.info("stopped at step %s", ", ".join(f"{c.keys.site} {c.last_decided_step}" for c in controllers))


def decide_ready(session: ZenohSession, fleet: SiteFleet, records: Records | None) -> None:
    """Decide the sites that are ready, publish their setpoints, then record (the records never delay them)."""
    ready = fleet.ready(time.monotonic())
    if not ready:
        return
    for setpoints in fleet.decide(ready):
        session.publish(fleet.controllers[setpoints.site].keys.setpoints, codec.encode(setpoints))
    fleet.spool(ready)  # a kill from here until the journal's commit loses no row (`spool`)
    for controller in ready:
        if records is not None:  # a site just taken over: what its gone decider published and did not record
            fleet.witnesses[controller.keys.setpoints].recover(records)
        controller.record()


def recut_on_new_limits(session: ZenohSession, controllers: list[Controller]) -> None:
    """A DSO limit that changed mid-step: each such site's running step cut again and published at once."""
    for controller in controllers:
        recut = controller.limit_changed()
        if recut is not None:
            session.publish(controller.keys.setpoints, codec.encode(recut))
            controller.record()


TAKEOVER_POLLS = 2
"""A standby takes a site over once the deciding agent's token was missing at this many polls in a row (0.5 s
apart): one missed poll can be a slow liveliness query, two are an agent gone."""


def start_deciding(
    settings: AgentSettings,
    session: ZenohSession,
    controllers: list[Controller],
    stop: threading.Event,
    *,
    leadership: Leadership | None,
    leased: bool,
) -> None:
    """Warm each site's setpoints publisher; unless the leases decided (``leased``), decide by the liveliness
    tokens: stand by while another agent's token is up (records off, or the database away at start, when the
    sites decided here are the ``leadership``'s to claim once it answers)."""
    steered = settings.chargers_via.steering_service
    for controller in controllers:
        keys = controller.keys
        if leased:
            pass  # the leases decided
        elif settings.standby or session.alive(keys.alive("cpo_agent"), timeout_s=1.0):
            controller.active = False
            log.warning("site %s: standby (another agent decides it; taken over when its token goes)", keys.site)
        else:
            session.announce(keys.alive("cpo_agent"))
            if leadership is not None:
                leadership.decide_unleased(keys.site)
        setpoints_size = 24 * controller.n_chargers + 256
        session.warm_when_alive(keys.setpoints, token=keys.alive(steered), size=setpoints_size, stop=stop)


def holder_name(settings: AgentSettings) -> str:
    """This agent's name as a lease holder and its spool's folder: CPO_AGENT_INSTANCE, else <hostname>:<http_port>."""
    return settings.instance or f"{socket.gethostname()}:{settings.http_port}"


def open_leadership(settings: AgentSettings, session: ZenohSession, controllers: list[Controller]) -> Leadership | None:
    """The sites' decider leases in the records database (None: records off; liveliness tokens alone then)."""
    if settings.database_url is None:
        return None
    holder = holder_name(settings)

    def on_change(controller: Controller, deciding: bool) -> None:
        key = controller.keys.alive("cpo_agent")
        session.withdraw(key)  # one token per decider, whatever happened before
        if deciding:
            session.announce(key)

    leases = Leases(connect(settings.database_url), holder, settings.lease_ttl_s)
    return Leadership(leases, controllers, on_change=on_change)


def watch_charger_links(
    session: ZenohSession,
    fleet: SiteFleet,
    steered: str,
    stop: threading.Event,
    leadership: Leadership | None = None,
) -> None:
    """Poll, about twice a second, the liveliness token of the service that reaches each site's chargers (the
    CSMS on the OCPP path, the simulator on the direct one; a token gone is that site's ``chargers_unreachable``)
    and, for the sites this agent is the standby of, the deciding agent's token (gone: take the site over). An
    agent of many sites asks once per kind of token for every site (``alive/*/<service>``), so the polling does
    not grow with the sites."""
    missing: Counter[str] = Counter()
    controllers = list(fleet.controllers.values())
    many = len(controllers) > 1

    def alive_of(service: str, standby_only: bool = False) -> dict[str, bool]:
        wanted = [c for c in controllers if not (standby_only and c.active)]
        if not wanted:
            return {}
        if many:
            present = session.alive_keys(alive_at_every_site(service), timeout_s=0.5)
            return {c.keys.site: c.keys.alive(service) in present for c in wanted}
        return {c.keys.site: session.alive(c.keys.alive(service), timeout_s=0.5) for c in wanted}

    while not stop.is_set():
        try:
            links = alive_of(steered)
            agents = alive_of("cpo_agent", standby_only=True)
        except Exception:  # a session closing at shutdown: nothing to report
            return
        for controller in controllers:
            keys = controller.keys
            controller.set_charger_link(links[keys.site])
            if not links[keys.site]:
                fleet.touch(controller)  # a step can be decided at 0 kW without any new input
            if controller.active or keys.site not in agents:
                continue
            missing[keys.site] = 0 if agents[keys.site] else missing[keys.site] + 1
            if missing[keys.site] < TAKEOVER_POLLS:
                continue
            if leadership is not None:  # the lease decides: of two standbys one takes it, with a new epoch
                leadership.holder_gone(keys.site)
                continue
            try:
                session.announce(keys.alive("cpo_agent"))
            except Exception:
                return
            controller.take_over()
            log.warning("site %s: its deciding agent is gone; this agent takes it over", keys.site)
        stop.wait(0.5)


def main() -> None:
    """``python -m cpo_agent.service``: a policy that does not fit, or a wrong DSO topology, ends it (exit 2)."""
    run_service(
        AgentSettings,
        "cpo_agent",
        run,
        fatal=(registry.PolicyError, MessageError, PlainBeyondLoopback),
        command="python -m cpo_agent.service",
    )
