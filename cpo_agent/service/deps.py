"""What the agent's routes depend on, as FastAPI dependencies (the FastAPI template's ``deps.py``): the sites this
agent decides, the site a request names, the records and their writer, the policy it runs."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Query, Request
from prometheus_client import CollectorRegistry
from sqlalchemy.exc import InterfaceError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout

from services.records import Records, RecordWriter

from .controller import Controller
from .models import PolicyInfo
from .sites import SiteFleet

log = logging.getLogger("cpo_agent.api")
T = TypeVar("T")
EARLIEST, LATEST = datetime(1970, 1, 1, tzinfo=UTC), datetime(9000, 1, 1, tzinfo=UTC)
"""The times a records query may name (beyond them a database's date type overflows: a 422, not a 503)."""
DATABASE_AWAY = (OperationalError, InterfaceError, PoolTimeout)
"""The errors that mean the database cannot be reached or is locked now (any other is a bug: a 500, logged)."""


@dataclass(frozen=True)
class Api:
    """Everything the routes read, set once on ``app.state.api``."""

    fleet: SiteFleet
    policy: PolicyInfo
    metrics: CollectorRegistry
    records: Records | None = None
    writer: RecordWriter | None = None


def api(request: Request) -> Api:
    context: Api = request.app.state.api
    return context


ApiDep = Annotated[Api, Depends(api)]
SITE_QUERY = Query(default=None, description="The site (default: the agent's first; 404 for one not decided here).")
NOT_HERE: dict[int | str, dict[str, Any]] = {404: {"description": "A site not decided here."}}


def site_controller(context: ApiDep, site: str | None = SITE_QUERY) -> Controller:
    """The controller of ``?site=`` (default: the first configured site; 404 for a site not decided here)."""
    return pick(context.fleet, site)


def pick(fleet: SiteFleet, site: str | None) -> Controller:
    if site is None:
        return fleet.first
    controller = fleet.controllers.get(site)
    if controller is None:
        decided = ", ".join(fleet.controllers)
        raise HTTPException(status_code=404, detail=f"site {site!r} is not decided here (this agent: {decided})")
    return controller


SiteDep = Annotated[Controller, Depends(site_controller)]


def records(context: ApiDep) -> Records:
    """The records, or 404 when they are off."""
    if context.records is None:
        raise HTTPException(status_code=404, detail="records are off: start the agent with CPO_AGENT_DATABASE_URL")
    return context.records


RecordsDep = Annotated[Records, Depends(records)]


def query(run: Callable[[], T]) -> T:
    """A records query; 503 when the database is away (said without the driver's text), anything else raises."""
    try:
        return run()
    except DATABASE_AWAY as error:
        log.warning("records query failed: %s", type(error).__name__)
        raise HTTPException(status_code=503, detail=f"records database unavailable: {type(error).__name__}") from None


def moment(value: datetime | None, name: str) -> datetime | None:
    """A query time within `EARLIEST`..`LATEST` (naive: UTC), else 422."""
    if value is None:
        return None
    aware = value.replace(tzinfo=UTC) if value.tzinfo is None else value
    if not EARLIEST <= aware <= LATEST:
        raise HTTPException(status_code=422, detail=f"{name} must lie between 1970 and 9000, got {value.isoformat()}")
    return aware


SINCE_QUERY = Query(default=None, description="From this time (ISO 8601; sessions ending after it).")
UNTIL_QUERY = Query(default=None, description="Before this time (ISO 8601; sessions starting before it).")


def since_param(since: datetime | None = SINCE_QUERY) -> datetime | None:
    return moment(since, "since")


def until_param(until: datetime | None = UNTIL_QUERY) -> datetime | None:
    return moment(until, "until")


SinceDep = Annotated[datetime | None, Depends(since_param)]
UntilDep = Annotated[datetime | None, Depends(until_param)]

__all__ = ["NOT_HERE", "Api", "ApiDep", "RecordsDep", "SinceDep", "SiteDep", "UntilDep", "pick", "query"]
