"""The DSO's OpenADR 3 limits as the agent applies them: ``/dso/limits`` (what is in force now at each site and
the VEN's state), ``/dso/compliance`` (per decided step: the limit, the setpoints before and after it, the measured
import and margin, how long a change took to reach the setpoints; from the system of record when it is on), and
``POST /openadr/notifications``, the VTN's webhook (its bearer token is the one the VEN gave in its subscription,
not an API token). 404 while the DSO speaks zenoh."""

from __future__ import annotations

import hmac
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request

from ..auth import DSO
from ..deps import ApiDep, SinceDep, UntilDep, pick, query
from ..dso import held_to, tolerance_kw
from ..ven import Ven

router = APIRouter()


def ven_of(context: ApiDep) -> Ven:
    ven = next((c.ven for c in context.fleet.controllers.values() if c.ven is not None), None)
    if ven is None:
        raise HTTPException(404, "the DSO speaks zenoh here (CPO_AGENT_DSO_INTERFACE=openadr3 for OpenADR 3 limits)")
    return ven


@router.get("/dso/limits", dependencies=[DSO])
def limits(context: ApiDep) -> dict[str, Any]:
    """The limit in force at each site's grid connection (the last decided step's), and the VEN's state."""
    ven = ven_of(context)
    sites = {}
    for site, controller in context.fleet.controllers.items():
        with controller.lock:
            sites[site] = {"connection": ven.credentials.connections.get(site), **controller.dso.summary()}
    return {"ven": ven.status(), "sites": sites}


@router.get("/dso/compliance", dependencies=[DSO])
def compliance(
    context: ApiDep, since: SinceDep, until: UntilDep,
    site: Annotated[str | None, Query(description="One site (default: every site).")] = None,
) -> dict[str, Any]:  # fmt: skip
    """Per site and decided step: the limit signalled, the setpoints' net import before and after it, the
    measured import and the margin left, and for a new limit the seconds it took to reach the setpoints."""
    ven_of(context)
    if site is not None:
        pick(context.fleet, site)
    records = context.records
    if records is not None:
        rows = query(lambda: records.dso_limits(site=site, since=since, until=until))
        for row in rows:  # a step whose limit changed mid-step is held to the larger (`dso.held_to`)
            measured, limit = row.get("measured_kw"), held_to(row["import_limit_kw"], row["import_limit_before_kw"])
            row["margin_kw"] = None if measured is None or limit is None else round(limit - measured, 6)
        source = "records"
    else:
        rows = []
        for name, controller in context.fleet.controllers.items():
            if site is None or name == site:
                with controller.lock:
                    rows += [{"site": name, **s.row()} for s in controller.dso.steps]
        source = "memory (records off: the last 2000 steps per site)"
    # Over the limit beyond what the profiles' rounding allows a site of its size (`dso.tolerance_kw`).
    tolerance = {name: tolerance_kw(c.n_chargers) for name, c in context.fleet.controllers.items()}
    exceeded = sum(1 for r in rows if r.get("margin_kw") is not None and r["margin_kw"] < -tolerance.get(r["site"], 0))
    return {"source": source, "steps": len(rows), "exceeded_steps": exceeded, "rows": rows}


@router.post("/openadr/notifications", status_code=204)
async def notification(request: Request, context: ApiDep) -> None:
    """The VTN's notification of a new, changed or deleted event: the VEN polls at once (so that what it applies
    is what the VTN serves, checked)."""
    ven = ven_of(context)
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(token.strip(), ven.callback_token):
        raise HTTPException(401, "not the VTN this VEN subscribed with")
    ven.notified()
