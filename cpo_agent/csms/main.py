"""The CSMS gateway loop: charge points on OCPP, the rest of the stack on zenoh.

Each step: on the simulated clock, publish the fleet telemetry built from what the charge points reported
(`keys.csms_fleet`) and the power each last reported (`keys.csms_metered`); on the agent's setpoints for that
step, send every running transaction its SetChargingProfile and wait for the answers.
"""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import sys
import threading
import time
import traceback
from collections import Counter, deque
from pathlib import Path
from typing import Any

from services import codec
from services.certs import CSMS_SERVER
from services.charge_points import load_registry
from services.fencing import DeciderFence
from services.id_tokens import IdTokenList
from services.keys import CONTROL_MESSAGE_BYTES, Keys, payload_limit_bytes
from services.lifecycle import require_free_port, run_service, serve_metrics
from services.records import Records, RecordWriter, connect, ensure_schema
from services.schemas import Clock, Setpoints
from services.streams import RESYNC_STEPS, StepWindow
from services.zenoh_session import Received, TlsFiles, ZenohSession
from simulator.physics import feeders
from simulator.physics.fleet import EVParameters, charger_buses

from .config import CsmsSettings, CsmsSite
from .gateway import Gateway, SimulatedClock, TransactionNumbers
from .ledger import Ledger
from .limits import LogLimiter
from .metrics import SiteMetrics, registry_for
from .server import GatewaySet, server_tls, start_server

log = logging.getLogger("csms")


def open_records(settings: CsmsSettings) -> RecordWriter | None:
    """The records writer (None: CSMS_DATABASE_URL unset, records off), the database migrated to the newest
    revision. A database that cannot be reached at start is retried by the writer: the CSMS serves anyway."""
    if settings.database_url is None:
        return None
    engine = connect(settings.database_url)
    try:
        ensure_schema(engine)
    except Exception as error:  # unreachable or locked now: the writer queues and retries; steering goes on
        log.error("records database %s not ready (%s): facts are queued until it is", engine.url, error)
    return RecordWriter(engine, service="csms")


def csms_sites(settings: CsmsSettings) -> list[CsmsSite]:
    """The sites this CSMS serves: ``CSMS_SITES``, or else the one site of its site settings; `FileNotFoundError`
    when a registry or idToken allow-list is missing."""
    if settings.sites:
        for site in settings.sites:
            for path in (site.registry, site.id_tokens):
                if not path.is_file():
                    raise FileNotFoundError(f"site {site.site}: {path} is missing (python -m services.charge_points)")
        return list(settings.sites)
    if settings.registry is None or not settings.registry.is_file():
        raise FileNotFoundError(
            f"no charge point registry at {settings.registry}: set CSMS_REGISTRY to the registry.json of "
            "python -m services.charge_points (the launcher writes <out>/charge_points/)"
        )
    if settings.id_tokens is None or not settings.id_tokens.is_file():
        raise FileNotFoundError(
            f"no idToken allow-list at {settings.id_tokens}: set CSMS_ID_TOKENS to an id_tokens.json of "
            "python -m services.id_tokens (python -m services.charge_points writes one with a token per port)"
        )
    own = settings.own_site() | {"registry": settings.registry, "id_tokens": settings.id_tokens}
    return [CsmsSite(**own, clock_start=settings.clock_start)]


def build_gateway(
    settings: CsmsSettings,
    records: RecordWriter | None = None,
    *,
    site: CsmsSite | None = None,
    transaction_numbers: TransactionNumbers | None = None,
) -> Gateway:
    """The gateway of one site (default: the configured one); `FileNotFoundError` when its registry is missing.
    With records, the open transactions of the last run are read back (`Gateway.restore`: each gateway takes
    those of its own charge points)."""
    site = site or csms_sites(settings)[0]
    grid = feeders.load(site.feeder)
    gateway = Gateway(
        load_registry(site.registry),
        site=site.site,
        charger_bus=charger_buses(grid, site.chargers),
        ev=EVParameters(),
        clock=SimulatedClock(site.clock_start, step_seconds=settings.step_seconds),
        profile_timeout_s=settings.profile_timeout_s,
        heartbeat_interval_s=settings.heartbeat_interval_s,
        rate_limit_frames_per_s=settings.rate_limit_frames_per_s,
        rate_limit_burst=settings.rate_limit_burst,
        id_tokens=IdTokenList(site.id_tokens),
        ocpp16_discharge=settings.ocpp16_discharge,
        ledger=Ledger(records, site=site.site),
        transaction_numbers=transaction_numbers,
    )
    if records is not None:
        try:
            restored = gateway.restore(Records(records.engine).open_transactions())
        except Exception as error:
            log.error("open transactions not read back (%s): sessions start again when stations report", error)
        else:
            if restored:
                log.info("site %s: %d open transactions read back from the records", site.site, restored)
    return gateway


def records_summary(records: RecordWriter) -> dict[str, Any]:
    """What the writer did, once closed (written, lost, failed batches, the database's last error)."""
    records.close()
    counts = records.counts
    return {"written": counts.written, "lost": counts.lost, "write_errors": counts.write_errors,
            "invalid": counts.invalid, "unexpected_errors": counts.unexpected_errors,
            "queued": records.queued, "error": records.error, "by_table": dict(counts.by_table)}  # fmt: skip


def traceback_line() -> str:
    """The current exception as one line: its type, message and where it was raised."""
    kind, error, trace = sys.exc_info()
    where = traceback.extract_tb(trace)[-1] if trace is not None else None
    place = f" at {Path(where.filename).name}:{where.lineno}" if where is not None else ""
    return f"{kind.__name__ if kind else 'error'}: {error}{place}"


def url(settings: CsmsSettings) -> str:
    """Where charge points connect (append their id)."""
    return f"{'ws' if settings.insecure else 'wss'}://{settings.csms_host}:{settings.csms_port}/ocpp"


class Bridge:
    """The zenoh side: clock and setpoints in, fleet telemetry and metered power out."""

    def __init__(self, gateway: Gateway, session: ZenohSession, keys: Keys) -> None:
        self.gateway, self.session, self.keys = gateway, session, keys
        self._in_order = asyncio.Lock()
        self.window = StepWindow(resync_after=RESYNC_STEPS)  # the simulated clock may return steps ahead
        self.errors = LogLimiter(log)
        self.rejected: Counter[str] = Counter()
        self.steer_seconds: deque[float] = deque(maxlen=100_000)
        self.late_setpoints = 0
        self.fence = DeciderFence()
        """One decider per site: setpoints of an agent whose lease was taken over are refused (stale_decider)."""
        self.steps: deque[dict[str, Any]] = deque(maxlen=10_000)
        """Per steered step: profiles sent and accepted, steering time, setpoints published -> all answered."""
        """Setpoints of a step the site had already left (it does not wait when no EV is connected)."""

    async def handle_in_order(self, received: Received) -> None:
        """`handle`, after every earlier message of this site (a CSMS of many sites steers them side by side)."""
        async with self._in_order:
            await self.handle(received)

    async def handle(self, received: Received) -> None:
        try:
            if received.key == self.keys.clock:
                self.on_clock(codec.decode(received.payload, Clock))
            elif received.key == self.keys.setpoints:
                await self.on_setpoints(codec.decode(received.payload, Setpoints))
        except codec.MessageError as exc:
            self.rejected[exc.reason] += 1
            log.warning("rejected message on %s: %s", received.key, exc)
        except Exception:
            # Whatever a charge point left behind, one step's failure must not end the gateway: counted, logged
            # (at most once per 10 s), and the next step is served as usual.
            self.rejected["internal_error"] += 1
            self.errors.warning(("bridge", received.key), "step on %s failed: %s", received.key, traceback_line())

    def on_clock(self, clock: Clock) -> None:
        reason = self.window.check(clock.epoch, clock.step)
        if reason is None and clock.site != self.gateway.site:
            reason = "wrong_site"
        if reason is not None:
            raise codec.MessageError(reason, f"clock step {clock.step} of {clock.epoch}")
        if self.gateway.last_clock is None:
            # The charge points have booted by the first step: move what exists now out of the collector's reach.
            # Full collections over thousands of long-lived objects (connections, TLS, sessions) were the steps'
            # tail: measured with 150 charge points in one process, p99 of steering 97 -> 62 ms.
            gc.freeze()
        self.gateway.on_clock(clock)
        self.session.publish(self.keys.csms_fleet, codec.encode(self.gateway.telemetry(clock)))
        self.session.publish(self.keys.csms_metered, codec.encode(self.gateway.metered(clock)))

    async def on_setpoints(self, setpoints: Setpoints) -> None:
        clock = self.gateway.last_clock
        if setpoints.site != self.gateway.site:
            raise codec.MessageError("wrong_site", f"setpoints for site {setpoints.site!r}")
        if not self.fence.admits(setpoints.decider):
            raise codec.MessageError(
                "stale_decider", f"setpoints of lease epoch {setpoints.decider}; epoch {self.fence.highest} decides"
            )
        if clock is not None and setpoints.epoch == clock.epoch and setpoints.step < clock.step:
            # The site moved on without waiting (no EV was connected at that step): nothing left to steer.
            self.late_setpoints += 1
            log.debug("setpoints of step %d arrived after the clock moved to %d", setpoints.step, clock.step)
            return
        if clock is None or (setpoints.epoch, setpoints.step) != (clock.epoch, clock.step):
            at = "no clock yet" if clock is None else f"the clock is at step {clock.step}"
            raise codec.MessageError("stale_step", f"setpoints of step {setpoints.step}; {at}")
        report = await self.gateway.steer(setpoints)
        self.steer_seconds.append(report.seconds)
        answered_ns = time.time_ns()
        self.steps.append(
            {
                "step": report.step,
                "profiles": report.sent,
                "accepted": report.accepted,
                "steer_ms": report.seconds * 1000.0,
                "published_to_answered_ms": (answered_ns - setpoints.published_ns) / 1e6
                if setpoints.published_ns
                else None,
            }
        )
        log.debug(
            "step %d: %d/%d profiles accepted in %.1f ms",
            report.step,
            report.accepted,
            report.sent,
            report.seconds * 1000,
        )


async def serve(settings: CsmsSettings, stop: threading.Event) -> dict[str, Any]:
    records = open_records(settings)
    try:
        return await serve_with(settings, stop, records)
    finally:
        if records is not None:
            records.close()


async def serve_with(settings: CsmsSettings, stop: threading.Event, records: RecordWriter | None) -> dict[str, Any]:
    sites = csms_sites(settings)
    numbers = TransactionNumbers()  # one sequence of OCPP 1.6 transaction ids for every site
    gateways = [build_gateway(settings, records, site=site, transaction_numbers=numbers) for site in sites]
    tls = None
    if not settings.insecure:
        settings.tls()  # the zenoh identity's files: FileNotFoundError names a missing one (or CSMS_CERTS)
        assert settings.certs is not None
        wss = TlsFiles.of(settings.certs, CSMS_SERVER)  # the wss:// server's own certificate, under the OCPP CA
        tls = server_tls(wss.certificate, wss.key)
    require_free_port(settings.csms_host, settings.csms_port, setting="CSMS_CSMS_PORT (launcher: --csms-port)")
    front = gateways[0] if len(gateways) == 1 else GatewaySet(gateways)
    with settings.open_session() as session:
        bridges = [Bridge(gateway, session, site.keys) for site, gateway in zip(sites, gateways, strict=True)]
        by_key = {key: bridge for bridge in bridges for key in (bridge.keys.clock, bridge.keys.setpoints)}
        setting = "CSMS_METRICS_PORT (launcher: --csms-metrics-port)"
        metrics = serve_metrics(
            registry_for(
                [SiteMetrics(b.gateway.site, b.gateway, b.steer_seconds, b.rejected) for b in bridges],
                records,
                unplaced=front.counts if isinstance(front, GatewaySet) else None,
            ),
            host=settings.metrics_host,
            port=settings.metrics_port,
            setting=setting,
        )  # fmt: skip
        for site, bridge in zip(sites, bridges, strict=True):
            session.subscribe(bridge.keys.clock, max_bytes=CONTROL_MESSAGE_BYTES)
            session.subscribe(
                bridge.keys.setpoints, max_bytes=payload_limit_bytes(feeders.load(site.feeder).n_buses, site.chargers)
            )
            session.declare(bridge.keys.csms_fleet, bridge.keys.csms_metered)
        server = await start_server(
            front, host=settings.csms_host, port=settings.csms_port, tls=tls, max_frame_bytes=settings.max_frame_bytes
        )
        for bridge in bridges:
            session.announce(bridge.keys.alive("csms"))
        gc.freeze()  # the imports and the server: long-lived (see Bridge.on_clock)
        ports = sum(len(g.ports) for g in gateways)
        log.info(
            "CSMS listening at %s/<charge point id> for %d charge points of %d sites", url(settings), ports, len(sites)
        )
        running: set[asyncio.Task[None]] = set()
        try:
            while not stop.is_set():
                received = await asyncio.to_thread(session.next, timeout_s=0.2)
                to = by_key.get(received.key) if received is not None else None
                if received is None or to is None:
                    continue
                if len(bridges) == 1:
                    await to.handle(received)
                else:  # the sites steer side by side; each site's messages in order (Bridge.handle_in_order)
                    task = asyncio.create_task(to.handle_in_order(received))
                    running.add(task)
                    task.add_done_callback(running.discard)
        finally:
            server.close()
            await server.wait_closed()
            if metrics is not None:
                metrics.shutdown()
        for bridge in bridges:
            bridge.rejected.update(session.dropped.get(bridge.keys.setpoints, Counter()))
    per_site = {bridge.gateway.site: site_summary(bridge) for bridge in bridges}
    summary = (
        per_site[sites[0].site] if len(sites) == 1 else {"sites": per_site, "refused": dict(front.counts.refused)}
    ) | {"records": None if records is None else records_summary(records)}
    log.info("stopped; %s", summary)
    if settings.summary_dir is not None:
        settings.summary_dir.mkdir(parents=True, exist_ok=True)
        steps = {bridge.gateway.site: list(bridge.steps) for bridge in bridges}
        payload = summary | {"steps": steps[sites[0].site] if len(sites) == 1 else steps}
        (settings.summary_dir / "csms_summary.json").write_text(json.dumps(payload, indent=1))
    return summary


def site_summary(bridge: Bridge) -> dict[str, Any]:
    """What one site's gateway refused and counted."""
    gateway = bridge.gateway
    return {
        "rejected": dict(bridge.rejected),
        "late_setpoints": bridge.late_setpoints,
        "refused": dict(gateway.counts.refused),
        "profile_failures": {f"{cp}:{r}": n for (cp, r), n in gateway.counts.profile_failures.items()},
        "clipped": {f"{cp}:{r}": n for (cp, r), n in gateway.counts.clipped.items()},
        "limited": {f"{cp}:{r}": n for (cp, r), n in gateway.counts.limited.items()},
        "refused_frames": {f"{cp}:{r}": n for (cp, r), n in gateway.counts.rejected.items()},
        "closed": {f"{cp}:{r}": n for (cp, r), n in gateway.counts.closed.items()},
        "late_profiles": dict(gateway.counts.late_profiles),
    }


def run(settings: CsmsSettings, stop: threading.Event) -> dict[str, Any]:
    """Serve until ``stop``; returns what was refused and counted."""
    return asyncio.run(serve(settings, stop))


def main() -> None:
    """``python -m cpo_agent.csms``."""
    run_service(CsmsSettings, "csms", run, fatal=(ValueError,), command="python -m cpo_agent.csms")
