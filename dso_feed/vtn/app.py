"""The VTN's REST resources (OpenADR 3.0.1): ``/auth/token`` (OAuth2 client credentials), ``/programs``,
``/events``, ``/vens``, ``/reports``, ``/subscriptions``. Who may do what (`dso_feed.vtn.clients`): a business-logic
client writes programs, events and VENs and reads everything; a VEN reads the programs, the events that target its
grid connections (its VEN object's ``POWER_SERVICE_LOCATION`` targets) and its own VEN, writes its own reports and
subscriptions, and nothing else. Every program and event written is checked against GAC 2.2 first; a subscriber is
notified (webhook) of every event created, changed or deleted that it may read."""

from __future__ import annotations

import base64
import json
import logging
import threading
import urllib.request
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any
from urllib.parse import parse_qs

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request

from services.openadr import gac

from .clients import Client, Clients
from .problems import install
from .store import Store

log = logging.getLogger("dso_feed.vtn")


@dataclass
class Vtn:
    store: Store
    clients: Clients
    check_two_days: bool = True


def vtn_of(request: Request) -> Vtn:
    vtn: Vtn = request.app.state.vtn
    return vtn


VtnDep = Annotated[Vtn, Depends(vtn_of)]


def caller(request: Request, vtn: VtnDep) -> Client:
    """The client behind the request's bearer token: 401 without a valid one (missing, unknown, expired)."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    found = vtn.clients.client_of(token.strip()) if scheme.lower() == "bearer" and token else None
    if found is None:
        raise HTTPException(401, "a valid bearer token is needed (POST /auth/token, client credentials)")
    return found


CallerDep = Annotated[Client, Depends(caller)]


def business(who: CallerDep) -> Client:
    if who.role != "bl":
        raise HTTPException(403, "only the DSO's business-logic client may write this")
    return who


BusinessDep = Annotated[Client, Depends(business)]
router = APIRouter()


@router.get("/auth/server")
def auth_server(request: Request) -> dict[str, Any]:
    """Where the token endpoint is (OpenADR 3.0.1 ``GET /auth/server``: clients discover it here)."""
    return {"tokenURL": str(request.url_for("token"))}


@router.post("/auth/token")
async def token(request: Request, vtn: VtnDep) -> dict[str, Any]:
    """OAuth2 client credentials (RFC 6749 4.4): an ``application/x-www-form-urlencoded`` body with
    ``grant_type=client_credentials`` and the client's id and secret as form fields or HTTP Basic."""
    form = {k: v[0] for k, v in parse_qs((await request.body()).decode(errors="replace")).items()}
    client_id, client_secret = form.get("client_id", ""), form.get("client_secret", "")
    scheme, _, basic = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() == "basic":
        try:
            client_id, _, client_secret = base64.b64decode(basic).decode().partition(":")
        except ValueError:
            client_id = client_secret = ""
    if form.get("grant_type") != "client_credentials":
        raise HTTPException(400, {"detail": "grant_type must be client_credentials", "error": "unsupported_grant_type"})
    issued = vtn.clients.token_for(client_id, client_secret)
    if issued is None:
        raise HTTPException(401, {"detail": "unknown client or wrong secret", "error": "invalid_client"})
    return {"access_token": issued, "token_type": "Bearer", "expires_in": int(vtn.clients.token_ttl_s)}


def refused(problems: list[str]) -> HTTPException:
    return HTTPException(400, {"detail": "not Grid-Aware Charging 2.2 compliant", "problems": problems})


def connections_of(vtn: Vtn, who: Client) -> set[str]:
    """The grid connections a VEN client's VEN object names (its POWER_SERVICE_LOCATION targets)."""
    vens = vtn.store.all("ven", lambda v: v.get("venName") == who.ven_name)
    return {value for v in vens for t in v.get("targets") or [] if t.get("type") == gac.TARGET_TYPE
            for value in t.get("values") or []}  # fmt: skip


def readable_event(vtn: Vtn, who: Client) -> Callable[[dict[str, Any]], bool]:
    if who.role == "bl":
        return lambda _: True
    mine = connections_of(vtn, who)
    return lambda event: any(v in mine for t in event.get("targets") or [] for v in t.get("values") or [])


def page(found: list[dict[str, Any]], skip: int, limit: int) -> list[dict[str, Any]]:
    return found[skip : skip + limit]


Skip = Annotated[int, Query(ge=0)]
Limit = Annotated[int, Query(ge=1, le=1000)]


# -- programs ---------------------------------------------------------------------------------------------------
@router.get("/programs")
def programs(vtn: VtnDep, _: CallerDep, skip: Skip = 0, limit: Limit = 50) -> list[dict[str, Any]]:
    return page(vtn.store.all("program"), skip, limit)


@router.post("/programs", status_code=201)
def create_program(vtn: VtnDep, _: BusinessDep, body: dict[str, Any]) -> dict[str, Any]:
    problems = gac.program_problems(body)
    if problems:
        raise refused(problems)
    return vtn.store.create("program", body)


@router.get("/programs/{program_id}")
def program(program_id: str, vtn: VtnDep, _: CallerDep) -> dict[str, Any]:
    return found_or_404(vtn.store.get("program", program_id), "program", program_id)


@router.put("/programs/{program_id}")
def replace_program(program_id: str, vtn: VtnDep, _: BusinessDep, body: dict[str, Any]) -> dict[str, Any]:
    problems = gac.program_problems(body)
    if problems:
        raise refused(problems)
    return found_or_404(vtn.store.replace("program", program_id, body), "program", program_id)


@router.delete("/programs/{program_id}")
def delete_program(program_id: str, vtn: VtnDep, _: BusinessDep) -> dict[str, Any]:
    return found_or_404(vtn.store.remove("program", program_id), "program", program_id)


def found_or_404(found: dict[str, Any] | None, kind: str, object_id: str) -> dict[str, Any]:
    if found is None:
        raise HTTPException(404, f"no {kind} {object_id!r}")
    return found


# -- events -----------------------------------------------------------------------------------------------------
@router.get("/events")
def events(
    vtn: VtnDep,
    who: CallerDep,
    program_id: Annotated[str | None, Query(alias="programID")] = None,
    target_type: Annotated[str | None, Query(alias="targetType")] = None,
    target_values: Annotated[list[str] | None, Query(alias="targetValues")] = None,
    skip: Skip = 0,
    limit: Limit = 50,
) -> list[dict[str, Any]]:
    """The events the caller may read (a VEN: those that target its connections), filtered as asked."""
    readable = readable_event(vtn, who)

    def keep(event: dict[str, Any]) -> bool:
        targets = [t for t in event.get("targets") or [] if target_type is None or t.get("type") == target_type]
        named = not target_values or any(v in target_values for t in targets for v in t.get("values") or [])
        return readable(event) and (program_id is None or event.get("programID") == program_id) and named

    return page(vtn.store.all("event", keep), skip, limit)


def checked_event(vtn: Vtn, body: dict[str, Any]) -> dict[str, Any]:
    published = datetime.now(UTC) if vtn.check_two_days else None
    problems = gac.event_problems(body, published_at=published)
    if body.get("programID") and vtn.store.get("program", str(body["programID"])) is None:
        problems.append(f"programID: no program {body['programID']!r}")
    if problems:
        raise refused(problems)
    return body


@router.post("/events", status_code=201)
def create_event(vtn: VtnDep, _: BusinessDep, body: dict[str, Any]) -> dict[str, Any]:
    created = vtn.store.create("event", checked_event(vtn, body))
    notify(vtn, "POST", created)
    return created


@router.get("/events/{event_id}")
def event(event_id: str, vtn: VtnDep, who: CallerDep) -> dict[str, Any]:
    found = vtn.store.get("event", event_id)
    if found is None or not readable_event(vtn, who)(found):
        raise HTTPException(404, f"no event {event_id!r}")  # not another CPO's to know of
    return found


@router.put("/events/{event_id}")
def replace_event(event_id: str, vtn: VtnDep, _: BusinessDep, body: dict[str, Any]) -> dict[str, Any]:
    replaced = found_or_404(vtn.store.replace("event", event_id, checked_event(vtn, body)), "event", event_id)
    notify(vtn, "PUT", replaced)
    return replaced


@router.delete("/events/{event_id}")
def delete_event(event_id: str, vtn: VtnDep, _: BusinessDep) -> dict[str, Any]:
    removed = found_or_404(vtn.store.remove("event", event_id), "event", event_id)
    notify(vtn, "DELETE", removed)
    return removed


# -- VENs, reports, subscriptions ---------------------------------------------------------------------------------
@router.get("/vens")
def vens(vtn: VtnDep, who: CallerDep, skip: Skip = 0, limit: Limit = 50) -> list[dict[str, Any]]:
    return page(vtn.store.all("ven", lambda v: who.role == "bl" or v.get("venName") == who.ven_name), skip, limit)


@router.post("/vens", status_code=201)
def create_ven(vtn: VtnDep, _: BusinessDep, body: dict[str, Any]) -> dict[str, Any]:
    problems = gac.ven_problems(body)
    for k, target in enumerate(body.get("targets") or []):
        if not all(gac.gs1_check_digit_ok(str(v), 18) for v in target.get("values") or []):
            problems.append(f"targets[{k}].values: must be EAN18 grid-connection ids")
    if problems:
        raise refused(problems)
    return vtn.store.create("ven", body)


@router.get("/reports")
def reports(vtn: VtnDep, who: CallerDep, skip: Skip = 0, limit: Limit = 50) -> list[dict[str, Any]]:
    mine = (lambda r: True) if who.role == "bl" else (lambda r: r.get("clientName") == who.ven_name)
    return page(vtn.store.all("report", mine), skip, limit)


@router.post("/reports", status_code=201)
def create_report(vtn: VtnDep, who: CallerDep, body: dict[str, Any]) -> dict[str, Any]:
    if who.role != "ven":
        raise HTTPException(403, "reports come from VENs")
    if vtn.store.get("program", str(body.get("programID"))) is None:
        raise HTTPException(400, f"programID: no program {body.get('programID')!r}")
    return vtn.store.create("report", body | {"clientName": who.ven_name})


@router.get("/subscriptions")
def subscriptions(vtn: VtnDep, who: CallerDep, skip: Skip = 0, limit: Limit = 50) -> list[dict[str, Any]]:
    found = vtn.store.all("subscription", lambda s: who.role == "bl" or s.get("clientID") == who.client_id)
    return page(found, skip, limit)


@router.post("/subscriptions", status_code=201)
def create_subscription(vtn: VtnDep, who: CallerDep, body: dict[str, Any]) -> dict[str, Any]:
    if not body.get("objectOperations"):
        raise HTTPException(400, "objectOperations: at least one (objects, operations, callbackUrl)")
    return vtn.store.create("subscription", body | {"clientID": who.client_id, "clientName": who.ven_name or ""})


@router.delete("/subscriptions/{subscription_id}")
def delete_subscription(subscription_id: str, vtn: VtnDep, who: CallerDep) -> dict[str, Any]:
    found = vtn.store.get("subscription", subscription_id)
    if found is None or (who.role != "bl" and found.get("clientID") != who.client_id):
        raise HTTPException(404, f"no subscription {subscription_id!r}")
    return found_or_404(vtn.store.remove("subscription", subscription_id), "subscription", subscription_id)


def notify(vtn: Vtn, operation: str, event: dict[str, Any]) -> None:
    """Tell every subscriber that may read ``event`` of it, each from a thread of its own (a slow or absent
    callback holds up no request and no other subscriber)."""
    for subscription in vtn.store.all("subscription"):
        subscriber = Client(subscription["clientID"], "bl" if not subscription.get("clientName") else "ven",
                            subscription.get("clientName") or None)  # fmt: skip
        if not readable_event(vtn, subscriber)(event):
            continue
        for wanted in subscription.get("objectOperations") or []:
            if "EVENT" in wanted.get("objects", []) and operation in wanted.get("operations", []):
                body = {"objectType": "EVENT", "operation": operation, "object": event}
                threading.Thread(target=post_callback, args=(wanted, body), daemon=True).start()


def post_callback(wanted: dict[str, Any], body: dict[str, Any]) -> None:
    headers = {"Content-Type": "application/json"}
    if wanted.get("bearerToken"):
        headers["Authorization"] = f"Bearer {wanted['bearerToken']}"
    request = urllib.request.Request(str(wanted.get("callbackUrl")), data=json.dumps(body).encode(), headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=10):
            pass
    except Exception as error:  # the subscriber's problem: it polls as well
        log.warning("notification to a subscriber failed: %s", type(error).__name__)


def build_app(vtn: Vtn) -> FastAPI:
    app = FastAPI(title="DSO VTN", description="OpenADR 3.0.1, Grid-Aware Charging 2.2", version="3.0.1")
    app.state.vtn = vtn
    install(app)
    app.include_router(router)
    return app


__all__ = ["Vtn", "build_app"]
