"""The operator's records: /sessions, /sessions/{transaction_id}, /sessions.csv (charge detail records),
/decisions. 404 while records are off, 503 while the database is away."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable
from datetime import datetime
from typing import Any

from fastapi import APIRouter, HTTPException, Query, Response

from services.records.queries import AmbiguousTransaction

from ..auth import DSO, OPERATOR
from ..deps import RecordsDep, SinceDep, UntilDep, query
from ..models import DecisionList, SessionDetail, SessionList

router = APIRouter()
AWAY: dict[int | str, dict[str, Any]] = {404: {"description": "Records off."}, 503: {"description": "Database away."}}
CDR_COLUMNS = (
    "id", "start_date_time", "end_date_time", "session_id", "cdr_token_uid", "cdr_location_evse_uid",
    "cdr_location_connector_id", "total_energy", "total_energy_discharged", "total_time", "stop_reason",
    "last_updated",
)  # fmt: skip
"""``/sessions.csv``: one charge detail record per ended session, OCPI 2.2.1 CDR field names (flattened with _;
``total_energy`` kWh charged, ``total_time`` hours), plus the V2G energy fed back (``total_energy_discharged``)."""


def cdr_rows(sessions: Iterable[dict[str, Any]]) -> str:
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


@router.get("/sessions", responses=AWAY, dependencies=[OPERATOR])
def sessions(
    records: RecordsDep,
    since: SinceDep,
    until: UntilDep,
    charge_point: str | None = Query(default=None, description="Only this charge point's sessions."),
) -> SessionList:
    found = query(lambda: records.sessions(since=since, until=until, charge_point=charge_point))
    return SessionList.model_validate({"sessions": found})


@router.get(
    "/sessions.csv",
    response_class=Response,
    responses={200: {"content": {"text/csv": {}}}, **AWAY},
    dependencies=[OPERATOR],
)
def sessions_csv(records: RecordsDep, since: SinceDep, until: UntilDep) -> Response:
    """Every ended session in the window, in one query."""
    ended = query(lambda: records.sessions(since=since, until=until, ended_only=True, details=True))
    headers = {"Content-Disposition": 'attachment; filename="cdrs.csv"'}
    return Response(cdr_rows(ended), media_type="text/csv", headers=headers)


@router.get(
    "/sessions/{transaction_id}",
    dependencies=[OPERATOR],
    responses={
        404: {"description": "No such session, or records off."},
        409: {"description": "Several charge points have a transaction of this id: name one with ?charge_point=."},
    },
)
def session(
    transaction_id: str,
    records: RecordsDep,
    charge_point: str | None = Query(default=None, description="Whose transaction (ids are unique per station)."),
) -> SessionDetail:
    try:
        found = query(lambda: records.session(transaction_id, charge_point=charge_point))
    except AmbiguousTransaction as error:
        raise HTTPException(status_code=409, detail=str(error)) from None
    if found is None:
        raise HTTPException(status_code=404, detail=f"no session with transaction id {transaction_id!r}")
    return SessionDetail.model_validate(found)


@router.get("/decisions", responses=AWAY, dependencies=[DSO])
def decisions(
    records: RecordsDep,
    since: SinceDep,
    until: UntilDep,
    site: str | None = Query(default=None, description="Only this site's decisions (default: every site's)."),
) -> DecisionList:
    found = query(lambda: records.decisions(since=since, until=until, site=site))
    return DecisionList.model_validate({"decisions": found})
