"""How the agent is doing: /health, /status (and /sites/{site}/status), /sites, /metrics."""

from __future__ import annotations

import time
from dataclasses import asdict

from fastapi import APIRouter, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from services.records import RecordWriter

from ..auth import SCRAPER, VIEWER
from ..controller import Controller
from ..deps import NOT_HERE, ApiDep, SiteDep, pick
from ..models import Health, RecordsState, SiteSummary, Status

router = APIRouter()


def records_state(writer: RecordWriter) -> RecordsState:
    counts = writer.counts
    return RecordsState(healthy=writer.healthy, written=counts.written, queued=writer.queued, lost=counts.lost,
                        write_errors=counts.write_errors, error=writer.error)  # fmt: skip


@router.get("/metrics", include_in_schema=False, dependencies=[SCRAPER])
def prometheus(context: ApiDep) -> Response:
    return Response(generate_latest(context.metrics), media_type=CONTENT_TYPE_LATEST)


@router.get("/health")
def health(context: ApiDep) -> Health:
    reasons, writer = [], context.writer
    if any(c.live().chargers_unreachable for c in context.fleet.controllers.values()):
        reasons.append("chargers_unreachable")
    if writer is not None and not writer.reachable:
        reasons.append("records_unavailable")
    elif writer is not None and not writer.healthy:
        reasons.append("records_writer_errors")  # the database answers; a write broke in the last minute
    return Health(status="degraded" if reasons else "ok", reasons=reasons)


def status_of(controller: Controller, context: ApiDep) -> Status:
    state = None if context.writer is None else records_state(context.writer)
    return Status(site=controller.keys.site, feeder=controller.feeder.name, policy=context.policy, records=state,
                  **controller.status(time.monotonic()).model_dump())  # fmt: skip


@router.get("/status", responses=NOT_HERE, dependencies=[VIEWER])
def status(controller: SiteDep, context: ApiDep) -> Status:
    return status_of(controller, context)


@router.get("/sites/{site}/status", responses=NOT_HERE, dependencies=[VIEWER])
def site_status(site: str, context: ApiDep) -> Status:
    return status_of(pick(context.fleet, site), context)


@router.get("/sites", dependencies=[VIEWER])
def all_sites(context: ApiDep) -> list[SiteSummary]:
    """Every site this agent decides, as the fleet overview lists them."""
    return [site_summary(controller) for controller in context.fleet.controllers.values()]


def site_summary(controller: Controller) -> SiteSummary:
    state, measured = controller.status(time.monotonic()), controller.last_measured()
    return SiteSummary(site=controller.keys.site, feeder=controller.feeder.name, chargers=controller.n_chargers,
                       policy=controller.policy_name, mode=state.mode, role=state.role, step=state.step,
                       **asdict(measured))  # fmt: skip
