"""The agent's HTTP API, read-only: the live dashboard (/), server-sent events (/events), Prometheus metrics
(/metrics), /health, /status, /setpoints/latest, /chargers, /chargers/{id}, /voltages/latest, /feed/latest.
OpenAPI docs at /docs with Swagger UI's assets served from the installed fastapi-offline package (no CDN)."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import plotly
from fastapi import APIRouter, FastAPI, HTTPException, Request
from fastapi.responses import FileResponse, HTMLResponse, Response, StreamingResponse
from fastapi.templating import Jinja2Templates
from fastapi_offline import FastAPIOffline
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.schemas import Setpoints

from .controller import Controller
from .metrics import registry_for
from .models import ChargerState, FeedLatest, Health, PolicyInfo, Status, VoltagesLatest

TEMPLATES = Jinja2Templates(directory=str(Path(__file__).parent / "templates"))
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
"""The chart library of the dashboard, from the plotly package (served at /static/plotly.min.js)."""
EVENT_INTERVAL_S = 0.5


def snapshot(controller: Controller) -> dict[str, Any]:
    """What the dashboard shows, as one JSON-able document."""
    status = controller.status(time.monotonic())
    with controller.lock:
        voltages = controller.last_voltages
        history = [dict(record) for record in controller.history]
    return {
        "step": status["step"],
        "mode": status["mode"],
        "decisions": status["decisions"],
        "rejected": status["rejected"],
        "rejected_total": status["rejected_total"],
        "topology_change": status["topology_change"],
        "voltages": None
        if voltages is None
        else {"step": voltages.step, "vm_pu": [round(float(v), 5) for v in voltages.vm_pu]},
        "history": history,
    }


def build_app(controller: Controller, policy_info: dict[str, Any]) -> FastAPI:
    """The agent's HTTP app over its controller."""
    app = FastAPIOffline(title="CPO agent", description="PI-TD3 setpoints for a V2G charging site", version="1")
    router = APIRouter()
    policy = PolicyInfo(**policy_info)
    metrics = registry_for(controller)

    @router.get("/", response_class=HTMLResponse, include_in_schema=False)
    def dashboard(request: Request) -> HTMLResponse:
        context = {"site": controller.keys.site, "feeder": controller.feeder.name, "policy": policy.name}
        return TEMPLATES.TemplateResponse(request, "dashboard.html", context)

    @router.get("/static/plotly.min.js", include_in_schema=False)
    def chart_library() -> FileResponse:
        return FileResponse(PLOTLY_JS, media_type="text/javascript")

    @router.get("/events", include_in_schema=False)
    async def events(request: Request) -> StreamingResponse:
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
        if controller.charger_link is False:
            return Health(status="degraded", reasons=["chargers_unreachable"])
        return Health(status="ok")

    @router.get("/status")
    def status() -> Status:
        now = time.monotonic()
        return Status(site=controller.keys.site, feeder=controller.feeder.name, policy=policy, **controller.status(now))

    @router.get("/setpoints/latest", responses={404: {"description": "No setpoints decided yet."}})
    def latest_setpoints() -> Setpoints:
        with controller.lock:
            latest = controller.latest
        if latest is None:
            raise HTTPException(status_code=404, detail="no setpoints decided yet: the first step has not arrived")
        return latest

    def charger_states() -> list[ChargerState]:
        with controller.lock:
            fleet, latest = controller.last_fleet, controller.latest
        if fleet is None:
            raise HTTPException(status_code=404, detail="no fleet telemetry received yet from the simulator")
        power = dict(zip(latest.charger_ids, latest.power_kw, strict=True)) if latest is not None else {}
        return [
            ChargerState(
                id=int(cid),
                bus=int(fleet.charger_bus[k]),
                present=bool(fleet.present[k]),
                energy_kwh=float(fleet.energy_kwh[k]),
                steps_left=int(fleet.steps_left[k]),
                last_setpoint_kw=power.get(int(cid)),
                mode=latest.mode if latest is not None else None,
                step=fleet.step,
            )
            for k, cid in enumerate(fleet.charger_ids.tolist())
        ]

    @router.get("/chargers", responses={404: {"description": "No fleet telemetry yet."}})
    def chargers() -> list[ChargerState]:
        return charger_states()

    @router.get("/chargers/{charger_id}", responses={404: {"description": "Unknown charger, or no telemetry yet."}})
    def charger(charger_id: int) -> ChargerState:
        for state in charger_states():
            if state.id == charger_id:
                return state
        raise HTTPException(
            status_code=404, detail=f"charger {charger_id} is not at this site (ids 0..{controller.n_chargers - 1})"
        )

    @router.get("/voltages/latest", responses={404: {"description": "No voltages measured yet."}})
    def latest_voltages() -> VoltagesLatest:
        with controller.lock:
            voltages = controller.last_voltages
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
    def latest_feed() -> FeedLatest:
        with controller.lock:
            feed = controller.last_feed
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
