"""The live dashboard (/), its chart library and its server-sent events (/events)."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs

import plotly
from fastapi import APIRouter, Request
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response, StreamingResponse
from fastapi.templating import Jinja2Templates

from ..auth import COOKIE, VIEWER
from ..controller import Controller
from ..deps import ApiDep, SiteDep

TEMPLATES = Jinja2Templates(directory=str(Path(__file__).parent.parent / "templates"))
PLOTLY_JS = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
"""The chart library of the dashboard, from the plotly package (served at /static/plotly.min.js)."""
EVENT_INTERVAL_S = 0.5

router = APIRouter(include_in_schema=False)


def snapshot(controller: Controller) -> dict[str, Any]:
    """What the dashboard shows, as one JSON-able document."""
    status, live = controller.status(time.monotonic()), controller.live()
    voltages = live.voltages
    return {
        **status.model_dump(include={"step", "mode", "decisions", "rejected", "rejected_total", "topology_change"}),
        "shield": None if status.shield is None else status.shield.model_dump(),
        "voltages": None
        if voltages is None
        else {"step": voltages.step, "vm_pu": [round(float(v), 5) for v in voltages.vm_pu]},
        "history": live.history,
        "dso": dso_panel(controller),
    }


def dso_panel(controller: Controller) -> dict[str, Any] | None:
    """The DSO's limits at the site's grid connection (OpenADR 3): the one in force, and per step the limit, the
    setpoints' net import and the measured one (the compliance ledger's last day); None with the zenoh feed."""
    if controller.ven is None:
        return None
    with controller.lock:
        summary = controller.dso.summary()
        steps = [
            {
                "step": s.step,
                "limit_kw": s.binding.import_kw,
                "setpoints_kw": round(s.setpoints_kw, 3),
                "measured_kw": s.measured_kw,
                "source": s.in_force.source,
            }
            for s in list(controller.dso.steps)[-96:]
        ]
    return {**summary, "ven": controller.ven.status(), "steps": steps}


@router.get("/", response_class=HTMLResponse)
def dashboard(request: Request, controller: SiteDep, context: ApiDep) -> HTMLResponse:
    """The dashboard for a logged-in browser (its cookie), else the login form."""
    if request.app.state.access.grant_of(request) is None:
        return TEMPLATES.TemplateResponse(request, "login.html", {"failed": False}, status_code=401)
    page = {"site": controller.keys.site, "feeder": controller.feeder.name, "policy": context.policy.name,
            "sites": list(context.fleet.controllers)}  # fmt: skip
    return TEMPLATES.TemplateResponse(request, "dashboard.html", page)


@router.post("/login", response_model=None)
async def login(request: Request) -> Response:
    """A token from the login form: valid, it goes into an HttpOnly, SameSite=Strict cookie and the browser to
    the dashboard; invalid, the form again (401)."""
    form = (await request.body()).decode("utf-8", "replace")
    token = parse_qs(form).get("token", [""])[0].strip()
    access = request.app.state.access
    if access.tokens is not None and access.tokens.grant(token) is None:
        return TEMPLATES.TemplateResponse(request, "login.html", {"failed": True}, status_code=401)
    answer = RedirectResponse("/", status_code=303)
    answer.set_cookie(COOKIE, token, httponly=True, samesite="strict", secure=request.url.scheme == "https")
    return answer


@router.post("/logout", response_model=None)
def logout() -> Response:
    answer = RedirectResponse("/", status_code=303)
    answer.delete_cookie(COOKIE)
    return answer


@router.get("/static/plotly.min.js")
def chart_library() -> FileResponse:
    return FileResponse(PLOTLY_JS, media_type="text/javascript")


@router.get("/events", dependencies=[VIEWER])
async def events(request: Request, controller: SiteDep) -> StreamingResponse:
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
