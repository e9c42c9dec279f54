"""The operator's records: /sessions, /sessions/{transaction_id}, /sessions.csv (charge detail records),
/decisions. 404 while records are off, 503 while the database is away."""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Iterable, Iterator
from datetime import datetime
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query
from fastapi.responses import StreamingResponse

from services.records.queries import AmbiguousTransaction, BadCursor, Page

from ..auth import DSO, OPERATOR
from ..deps import RecordsDep, SinceDep, UntilDep, query
from ..models import DecisionList, SessionDetail, SessionList

router = APIRouter()
PAGE, MAX_PAGE = 1000, 10_000
"""Rows per page of /sessions and /decisions by default, and at most (a day of 50 sites is 4 800 decisions)."""
CSV_PAGE = 1000
"""Sessions per query of the streamed /sessions.csv."""
AWAY: dict[int | str, dict[str, Any]] = {404: {"description": "Records off."}, 503: {"description": "Database away."}}
CDR_COLUMNS = (
    "id", "start_date_time", "end_date_time", "session_id", "cdr_token_uid", "cdr_location_evse_uid",
    "cdr_location_connector_id", "total_energy", "total_energy_discharged", "total_time", "stop_reason",
    "last_updated",
)  # fmt: skip
"""``/sessions.csv``: one charge detail record per ended session, OCPI 2.2.1 CDR field names (flattened with _;
``total_energy`` kWh charged, ``total_time`` hours), plus the V2G energy fed back (``total_energy_discharged``)."""


def cdr_rows(sessions: Iterable[dict[str, Any]], *, header: bool = True) -> str:
    """Charge detail records of ended sessions as CSV (``header``: the column names first)."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    if header:
        writer.writerow(CDR_COLUMNS)
    for s in sessions:
        start, end = datetime.fromisoformat(s["started_at"]), datetime.fromisoformat(s["ended_at"])
        writer.writerow([
            s["transaction_id"], s["started_at"], s["ended_at"], s["transaction_id"], s["id_token"] or "",
            s["charge_point_id"], s["evse_id"], f"{s['energy_charged_kwh']:.6f}", f"{s['energy_discharged_kwh']:.6f}",
            f"{(end - start).total_seconds() / 3600.0:.4f}", s.get("stop_reason") or "", s["ended_at"],
        ])  # fmt: skip
    return out.getvalue()


LimitDep = Annotated[int, Query(ge=1, le=MAX_PAGE, description=f"Rows per page (at most {MAX_PAGE}).")]
CursorDep = Annotated[
    str | None, Query(max_length=512, description="The previous page's next_cursor (the same filters).")
]


def paged(run: Callable[[], Page]) -> Page:
    """A page of records; a cursor this API did not give out is a 422."""
    try:
        return query(run)
    except BadCursor as error:
        raise HTTPException(status_code=422, detail=str(error)) from None


@router.get("/sessions", responses=AWAY, dependencies=[OPERATOR])
def sessions(
    records: RecordsDep,
    since: SinceDep,
    until: UntilDep,
    charge_point: str | None = Query(default=None, description="Only this charge point's sessions."),
    site: str | None = Query(default=None, description="Only the sessions at this site's charge points."),
    limit: LimitDep = PAGE,
    cursor: CursorDep = None,
    newest_first: bool = Query(default=False, description="Newest first (the dashboard's latest sessions)."),
) -> SessionList:
    """Sessions that overlap the window, oldest first, a page at a time (follow next_cursor)."""
    page = paged(lambda: records.sessions_page(since=since, until=until, charge_point=charge_point, site=site,
                                               limit=limit, cursor=cursor, newest_first=newest_first))  # fmt: skip
    return SessionList.model_validate({"sessions": page.rows, "next_cursor": page.next_cursor})


@router.get(
    "/sessions.csv",
    response_class=StreamingResponse,
    responses={200: {"content": {"text/csv": {}}}, **AWAY},
    dependencies=[OPERATOR],
)
def sessions_csv(
    records: RecordsDep,
    since: SinceDep,
    until: UntilDep,
    site: str | None = Query(default=None, description="Only the sessions at this site's charge points."),
) -> StreamingResponse:
    """Every ended session in the window, streamed a page at a time (one query per CSV_PAGE rows, no offset):
    the agent holds one page, not the whole file."""

    def fetch(cursor: str | None) -> Page:
        return records.sessions_page(since=since, until=until, site=site, ended_only=True, details=True,
                                     limit=CSV_PAGE, cursor=cursor)  # fmt: skip

    first = query(lambda: fetch(None))  # the database away: a 503 before anything is sent
    headers = {"Content-Disposition": 'attachment; filename="cdrs.csv"'}
    return StreamingResponse(cdr_pages(first, fetch), media_type="text/csv", headers=headers)


def cdr_pages(first: Page, fetch: Callable[[str | None], Page]) -> Iterator[str]:
    """The CSV of ``first`` and every page after it, one page in memory at a time."""
    yield cdr_rows(first.rows, header=True)
    cursor = first.next_cursor
    while cursor is not None:
        page = fetch(cursor)
        yield cdr_rows(page.rows, header=False)
        cursor = page.next_cursor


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
    limit: LimitDep = PAGE,
    cursor: CursorDep = None,
) -> DecisionList:
    """Decisions in the window of simulated time, oldest first, a page at a time (follow next_cursor)."""
    page = paged(lambda: records.decisions_page(since=since, until=until, site=site, limit=limit, cursor=cursor))
    return DecisionList.model_validate({"decisions": page.rows, "next_cursor": page.next_cursor})
