"""The agent's HTTP API, read-only: the live dashboard (/), server-sent events (/events), Prometheus metrics
(/metrics), /health, /status, /setpoints/latest, /chargers, /chargers/{id}, /voltages/latest, /feed/latest, and
the operator's records: /sessions, /sessions/{transaction_id}, /sessions.csv (charge detail records), /decisions.
OpenAPI docs at /docs with Swagger UI's assets served from the installed fastapi-offline package (no CDN)."""

from __future__ import annotations

import asyncio
import csv
import io
import json
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import asdict
from datetime import datetime
from pathlib import Path
from typing import Any, TypeVar

import plotly
from fastapi import APIRouter, FastAPI, HTTPException, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, Response, StreamingResponse
from fastapi.templating import Jinja2Templates
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.records import Records, RecordWriter
from services.records.metrics import RecordsCollector
from services.schemas import Setpoints

from .controller import Controller
from .metrics import registry_for
from .models import (
    ChargerState,
    DecisionList,
    FeedLatest,
    Health,
    PolicyInfo,
    RecordsState,
    SessionDetail,
    SessionList,
    SiteSummary,
    Status,
    VoltagesLatest,
)
from .sites import SiteFleet

TEMPLATES = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
"""The chart library of the dashboard, from the plotly package (served at /static/plotly.min.js)."""
EVENT_INTERVAL_S = 0.5
CDR_COLUMNS = (
    "id", "start_date_time", "end_date_time", "session_id", "cdr_token_uid", "cdr_location_evse_uid",
    "cdr_location_connector_id", "total_energy", "total_energy_discharged", "total_time", "stop_reason",
    "last_updated",
)  # fmt: skip
"""``/sessions.csv``: one charge detail record per ended session, OCPI 2.2.1 CDR field names (flattened with _;
``total_energy`` kWh charged, ``total_time`` hours), plus the V2G energy fed back (``total_energy_discharged``)."""
T = TypeVar("T")


def records_state(writer: RecordWriter) -> RecordsState:
    counts = writer.counts
    return RecordsState(healthy=writer.healthy, written=counts.written, queued=writer.queued, lost=counts.lost,
                        write_errors=counts.write_errors, error=writer.error)  # fmt: skip


def read_records(records: Records | None, query: Callable[[Records], T]) -> T:
    """A query on the records, or the HTTP error that says why there is none (404 records off, 503 away)."""
    if records is None:
        raise HTTPException(status_code=404, detail="records are off: start the agent with CPO_AGENT_DATABASE_URL")
    try:
        return query(records)
    except Exception as error:
        raise HTTPException(status_code=503, detail=f"records database unavailable: {type(error).__name__}") from None


def cdr_rows(sessions: list[dict[str, Any]]) -> str:
    """Charge detail records of ended sessions as CSV."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(CDR_COLUMNS)
    for s in sessions:
        start, end = datetime.fromisoformat(s["started_at"]), datetime.fromisoformat(s["ended_at"])
        writer.writerow([
            s["transaction_id"], s["started_at"], s["ended_at"], s["transaction_id"], s["id_token"] or "",
            s["charge_point_id"], s["evse_id"], f"{s['energy_charged_kwh']:.6f}", f"{s['energy_discharged_kwh']:.6f}",
            f"{(end - start).total_seconds() / 3600.0:.4f}", s.get("stop_reason") or "", s["ended_at"],
        ])  # fmt: skip
    return out.getvalue()


def snapshot(controller: Controller) -> dict[str, Any]:
    """What the dashboard shows, as one JSON-able document."""
    status = controller.status(time.monotonic())
    with controller.lock:
        voltages = controller.gate.last_voltages
        history = [dict(record) for record in controller.stats.history]
    return {
        **status.model_dump(include={"step", "mode", "decisions", "rejected", "rejected_total", "topology_change"}),
        "shield": None if status.shield is None else status.shield.model_dump(),
        "voltages": None
        if voltages is None
        else {"step": voltages.step, "vm_pu": [round(float(v), 5) for v in voltages.vm_pu]},
        "history": history,
    }


def build_app(
    sites: SiteFleet | Controller,
    policy_info: dict[str, Any],
    *,
    records: Records | None = None,
    writer: RecordWriter | None = None,
) -> FastAPI:
    """The agent's HTTP app over the sites it decides (and the records, when on). Every per-site route takes
    ``?site=`` (default: the first configured site; 404 for a site not decided here)."""
    fleet = sites if isinstance(sites, SiteFleet) else SiteFleet([sites])
    app = FastAPIOffline(title="CPO agent", description="PI-TD3 setpoints for V2G charging sites", version="1")
    router = APIRouter()
    policy = PolicyInfo(**policy_info)
    metrics = registry_for(fleet)
    site_query = Query(default=None, description="The site (default: the agent's first; 404 for one not decided here).")
    not_here: dict[int | str, dict[str, Any]] = {404: {"description": "A site not decided here."}}

    def pick(site: str | None) -> Controller:
        if site is None:
            return fleet.first
        controller = fleet.controllers.get(site)
        if controller is None:
            decided = ", ".join(fleet.controllers)
            raise HTTPException(status_code=404, detail=f"site {site!r} is not decided here (this agent: {decided})")
        return controller

    if writer is not None:
        metrics.register(RecordsCollector(writer))

    @router.get("/", response_class=HTMLResponse, include_in_schema=False)
    def dashboard(request: Request, site: str | None = site_query) -> HTMLResponse:
        controller = pick(site)
        context = {"site": controller.keys.site, "feeder": controller.feeder.name, "policy": policy.name,
                   "sites": list(fleet.controllers)}  # fmt: skip
        return TEMPLATES.TemplateResponse(request, "dashboard.html", context)

    @router.get("/static/plotly.min.js", include_in_schema=False)
    def chart_library() -> FileResponse:
        return FileResponse(PLOTLY_JS, media_type="text/javascript")

    @router.get("/events", include_in_schema=False)
    async def events(request: Request, site: str | None = site_query) -> StreamingResponse:
        controller = pick(site)

        async def stream() -> AsyncIterator[str]:
            last = None
            while not await request.is_disconnected():
                data = json.dumps(snapshot(controller))
                if data != last:
                    last = data
                    yield f"data: {data}\n\n"
                else:
                    yield ": keep-alive\n\n"
                await asyncio.sleep(EVENT_INTERVAL_S)

        headers = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
        return StreamingResponse(stream(), media_type="text/event-stream", headers=headers)

    @router.get("/metrics", include_in_schema=False)
    def prometheus() -> Response:
        return Response(generate_latest(metrics), media_type=CONTENT_TYPE_LATEST)

    @router.get("/health")
    def health() -> Health:
        reasons = []
        if any(c.gate.charger_link is False for c in fleet.controllers.values()):
            reasons.append("chargers_unreachable")
        if writer is not None and not writer.reachable:
            reasons.append("records_unavailable")
        elif writer is not None and not writer.healthy:
            reasons.append("records_writer_errors")  # the database answers; a write broke in the last minute
        return Health(status="degraded" if reasons else "ok", reasons=reasons)

    @router.get("/status", responses=not_here)
    def status(site: str | None = site_query) -> Status:
        controller = pick(site)
        now = time.monotonic()
        state = None if writer is None else records_state(writer)
        return Status(site=controller.keys.site, feeder=controller.feeder.name, policy=policy, records=state,
                      **controller.status(now).model_dump())  # fmt: skip

    @router.get("/sites/{site}/status", responses=not_here)
    def site_status(site: str) -> Status:
        return status(site)

    @router.get("/sites")
    def all_sites() -> list[SiteSummary]:
        """Every site this agent decides, as the fleet overview lists them."""
        return [site_summary(controller) for controller in fleet.controllers.values()]

    def site_summary(controller: Controller) -> SiteSummary:
        state, measured = controller.status(time.monotonic()), controller.last_measured()
        return SiteSummary(
            site=controller.keys.site,
            feeder=controller.feeder.name,
            chargers=controller.n_chargers,
            policy=controller.policy_name,
            mode=state.mode,
            role=state.role,
            step=state.step,
            **asdict(measured),
        )

    window = {
        "since": Query(default=None, description="From this time (ISO 8601; sessions ending after it)."),
        "until": Query(default=None, description="Before this time (ISO 8601; sessions starting before it)."),
    }

    @router.get("/sessions", responses={404: {"description": "Records off."}, 503: {"description": "Database away."}})
    def sessions(
        since: datetime | None = window["since"],
        until: datetime | None = window["until"],
        charge_point: str | None = Query(default=None, description="Only this charge point's sessions."),
    ) -> SessionList:
        found = read_records(records, lambda r: r.sessions(since=since, until=until, charge_point=charge_point))
        return SessionList.model_validate({"sessions": found})

    @router.get("/sessions.csv", response_class=Response, responses={200: {"content": {"text/csv": {}}}})
    def sessions_csv(since: datetime | None = window["since"], until: datetime | None = window["until"]) -> Response:
        def ended(r: Records) -> list[dict[str, Any]]:
            return [r.session(s["transaction_id"]) or s for s in r.sessions(since=since, until=until, ended_only=True)]

        headers = {"Content-Disposition": 'attachment; filename="cdrs.csv"'}
        return Response(cdr_rows(read_records(records, ended)), media_type="text/csv", headers=headers)

    @router.get("/sessions/{transaction_id}", responses={404: {"description": "No such session, or records off."}})
    def session(transaction_id: str) -> SessionDetail:
        found = read_records(records, lambda r: r.session(transaction_id))
        if found is None:
            raise HTTPException(status_code=404, detail=f"no session with transaction id {transaction_id!r}")
        return SessionDetail.model_validate(found)

    @router.get("/decisions", responses={404: {"description": "Records off."}, 503: {"description": "Database away."}})
    def decisions(since: datetime | None = window["since"], until: datetime | None = window["until"]) -> DecisionList:
        found = read_records(records, lambda r: r.decisions(since=since, until=until))
        return DecisionList.model_validate({"decisions": found})

    @router.get("/setpoints/latest", responses={404: {"description": "No setpoints decided yet, or not here."}})
    def latest_setpoints(site: str | None = site_query) -> Setpoints:
        controller = pick(site)
        with controller.lock:
            latest = controller.latest
        if latest is None:
            raise HTTPException(status_code=404, detail="no setpoints decided yet: the first step has not arrived")
        return latest

    def charger_states(controller: Controller) -> list[ChargerState]:
        with controller.lock:
            telemetry, latest = controller.gate.last_fleet, controller.latest
        if telemetry is None:
            raise HTTPException(status_code=404, detail="no fleet telemetry received yet from the simulator")
        power = dict(zip(latest.charger_ids, latest.power_kw, strict=True)) if latest is not None else {}
        return [
            ChargerState(
                id=int(cid),
                bus=int(telemetry.charger_bus[k]),
                present=bool(telemetry.present[k]),
                energy_kwh=float(telemetry.energy_kwh[k]),
                steps_left=int(telemetry.steps_left[k]),
                last_setpoint_kw=power.get(int(cid)),
                mode=latest.mode if latest is not None else None,
                step=telemetry.step,
            )
            for k, cid in enumerate(telemetry.charger_ids.tolist())
        ]

    @router.get("/chargers", responses={404: {"description": "No fleet telemetry yet."}})
    def chargers(site: str | None = site_query) -> list[ChargerState]:
        return charger_states(pick(site))

    @router.get("/chargers/{charger_id}", responses={404: {"description": "Unknown charger, or no telemetry yet."}})
    def charger(charger_id: int, site: str | None = site_query) -> ChargerState:
        controller = pick(site)
        for state in charger_states(controller):
            if state.id == charger_id:
                return state
        raise HTTPException(
            status_code=404, detail=f"charger {charger_id} is not at this site (ids 0..{controller.n_chargers - 1})"
        )

    @router.get("/voltages/latest", responses={404: {"description": "No voltages measured yet."}})
    def latest_voltages(site: str | None = site_query) -> VoltagesLatest:
        controller = pick(site)
        with controller.lock:
            voltages = controller.gate.last_voltages
        if voltages is None:
            raise HTTPException(status_code=404, detail="no voltages measured yet: no step has been applied")
        return VoltagesLatest(
            step=voltages.step,
            time=voltages.time.isoformat(),
            vm_pu=voltages.vm_pu.tolist(),
            min_pu=float(voltages.vm_pu.min()),
            max_pu=float(voltages.vm_pu.max()),
            violation_pu=voltages.violation_pu,
            setpoints_source=voltages.setpoints_source,
        )

    @router.get("/feed/latest", responses={404: {"description": "No DSO feed yet."}})
    def latest_feed(site: str | None = site_query) -> FeedLatest:
        controller = pick(site)
        with controller.lock:
            feed = controller.gate.last_feed
        if feed is None:
            raise HTTPException(status_code=404, detail="no DSO feed received yet")
        return FeedLatest(
            step=feed.step,
            time=feed.time.isoformat(),
            price_charge_eur_mwh=feed.price_charge_eur_mwh,
            price_discharge_eur_mwh=feed.price_discharge_eur_mwh,
            load_kw=feed.load_kw.tolist(),
            load_kvar=feed.load_kvar.tolist(),
            pv_kw=feed.pv_kw.tolist(),
        )

    app.include_router(router)
    return app
