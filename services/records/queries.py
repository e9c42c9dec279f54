"""Read-only queries over the records (the agent's ``/sessions``, ``/sessions.csv`` and ``/decisions``; the open
transactions a restarted CSMS reads back)."""

from __future__ import annotations

import base64
import binascii
import json
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import ColumnElement, Engine, RowMapping, Select, Table, and_, or_, select, true, tuple_

from .engine import utc
from .schema import TABLES

SESSION_FIELDS = (
    "transaction_id", "charge_point_id", "site", "evse_id", "id_token", "started_at", "ended_at",
    "energy_charged_kwh", "energy_discharged_kwh", "soc_start", "soc_end", "status",
)  # fmt: skip
"""The fields of one session in ``GET /sessions`` (a public interface: keep the names)."""


def _iso(moment: datetime | None) -> str | None:
    moment = utc(moment)
    return None if moment is None else moment.isoformat()


def _plain(row: Any) -> dict[str, Any]:
    """A row as JSON-able values (times in ISO 8601, UTC)."""
    return {k: (_iso(v) if isinstance(v, datetime) else v) for k, v in row.items()}


def _session(row: Any, *, extra: bool = False) -> dict[str, Any]:
    record = {
        "transaction_id": row["transaction_id"],
        "charge_point_id": row["charge_point_id"],
        "site": row["site"],
        "evse_id": row["evse_id"],
        "id_token": row["id_token"],
        "started_at": _iso(row["started_at"]),
        "ended_at": _iso(row["ended_at"]),
        "energy_charged_kwh": round(float(row["energy_charged_kwh"]), 6),
        "energy_discharged_kwh": round(float(row["energy_discharged_kwh"]), 6),
        "soc_start": row["soc_start"],
        "soc_end": row["soc_end"],
        "status": "ended" if row["ended_at"] is not None else ("active" if row["authorized"] else "not_authorized"),
    }
    if extra:
        record |= {
            "stop_reason": row["stop_reason"],
            "requested_energy_kwh": row["requested_energy_kwh"],
            "departure_at": _iso(row["departure_at"]),
            "authorized": bool(row["authorized"]),
            "bidirectional": bool(row["bidirectional"]),
        }
    return record


class BadCursor(ValueError):
    """A page cursor this API did not give out (or of another list)."""


def encode_cursor(values: Sequence[Any]) -> str:
    """The opaque cursor after a row: its sort key as URL-safe base64 of JSON (times in ISO 8601)."""
    plain = [_iso(v) if isinstance(v, datetime) else v for v in values]
    return base64.urlsafe_b64encode(json.dumps(plain, separators=(",", ":")).encode()).decode().rstrip("=")


def decode_cursor(cursor: str, kinds: Sequence[type]) -> list[Any]:
    """The sort key a cursor holds, checked against ``kinds`` (`BadCursor` otherwise, without echoing it)."""
    refused = BadCursor("not a cursor of this list (give the next_cursor of the previous page)")
    try:
        values = json.loads(base64.urlsafe_b64decode(cursor + "=" * (-len(cursor) % 4)))
        if not isinstance(values, list) or len(values) != len(kinds):
            raise refused
        key: list[Any] = []
        for value, kind in zip(values, kinds, strict=True):
            if kind is datetime and isinstance(value, str):
                key.append(datetime.fromisoformat(value))
            elif kind is not datetime and isinstance(value, kind):
                key.append(value)
            else:
                raise refused
        return key
    except BadCursor:
        raise
    except (ValueError, binascii.Error) as error:  # not base64, not JSON, not a time
        raise refused from error


@dataclass(frozen=True)
class Page:
    """One page of a list: its rows and the cursor of the next page (None: this was the last)."""

    rows: list[dict[str, Any]]
    next_cursor: str | None


SESSION_ORDER = ("started_at", "transaction_id", "charge_point_id")
"""Sessions are listed by start, then transaction id and station (unique: the primary key is in it)."""
SESSION_CURSOR = (datetime, str, str)
DECISION_ORDER = ("time", "epoch", "step")
DECISION_CURSOR = (datetime, str, int)


class AmbiguousTransaction(LookupError):
    """Several charge points recorded a transaction of this id (OCPP 2.x ids are unique per station only)."""

    def __init__(self, transaction_id: str) -> None:
        super().__init__(f"several charge points have a transaction {transaction_id!r}: name one (?charge_point=)")
        self.transaction_id = transaction_id


class Records:
    """Read-only queries over the records (the agent's ``/sessions`` and ``/decisions``)."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def _at(self, moment: datetime | None) -> datetime | None:
        """A query's time as stored: UTC (naive taken as UTC), without zone on SQLite."""
        if moment is None:
            return None
        moment = moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)
        return moment.replace(tzinfo=None) if self.engine.dialect.name == "sqlite" else moment

    def sessions(
        self,
        *,
        since: datetime | None = None,
        until: datetime | None = None,
        charge_point: str | None = None,
        site: str | None = None,
        ended_only: bool = False,
        details: bool = False,
    ) -> list[dict[str, Any]]:
        """Sessions that overlap [since, until), oldest first (``details``: with stop reason, requested energy,
        departure, authorization and direction, as `session` gives them, in the same one query)."""
        return self.sessions_page(
            since=since, until=until, charge_point=charge_point, site=site, ended_only=ended_only, details=details
        ).rows

    def sessions_page(
        self,
        *,
        since: datetime | None = None,
        until: datetime | None = None,
        charge_point: str | None = None,
        site: str | None = None,
        ended_only: bool = False,
        details: bool = False,
        limit: int | None = None,
        cursor: str | None = None,
        newest_first: bool = False,
    ) -> Page:
        """`sessions`, at most ``limit`` of them after ``cursor`` (a page's ``next_cursor``; `BadCursor`), oldest
        first or ``newest_first``."""
        since, until = self._at(since), self._at(until)
        t = TABLES["transactions"]
        query = select(t)
        if since is not None:
            query = query.where(or_(t.c.ended_at.is_(None), t.c.ended_at >= since))
        if until is not None:
            query = query.where(t.c.started_at < until)
        if charge_point is not None:
            query = query.where(t.c.charge_point_id == charge_point)
        if site is not None:
            query = query.where(t.c.site == site)
        if ended_only:
            query = query.where(t.c.ended_at.is_not(None))
        rows = self._page(query, t, SESSION_ORDER, SESSION_CURSOR, limit, cursor, descending=newest_first)
        return Page([_session(row, extra=details) for row in rows[:limit]], self._next(rows, SESSION_ORDER, limit))

    def _page(
        self, query: Select[Any], table: Table, order: Sequence[str], kinds: Sequence[type], limit: int | None,
        cursor: str | None, *, descending: bool = False,
    ) -> list[RowMapping]:  # fmt: skip
        """Rows of ``query`` in ``order`` (or its reverse) after ``cursor`` (keyset: no offset to skip), one more
        than ``limit``."""
        columns = [table.c[name] for name in order]
        if cursor is not None:
            after = decode_cursor(cursor, kinds)
            after = [self._at(v) if isinstance(v, datetime) else v for v in after]
            key, bound = tuple_(*columns), tuple_(*after)
            query = query.where(key < bound if descending else key > bound)
        query = query.order_by(*(c.desc() for c in columns) if descending else columns)
        if limit is not None:
            query = query.limit(limit + 1)
        with self.engine.connect() as connection:
            return list(connection.execute(query).mappings())

    @staticmethod
    def _next(rows: list[RowMapping], order: Sequence[str], limit: int | None) -> str | None:
        if limit is None or len(rows) <= limit:
            return None
        return encode_cursor([rows[limit - 1][name] for name in order])

    def session(self, transaction_id: str, *, charge_point: str | None = None) -> dict[str, Any] | None:
        """One session with its meter values and the profiles it was sent (None: no such transaction). A
        transaction is its charge point's: `AmbiguousTransaction` when several charge points recorded this id and
        ``charge_point`` does not say whose."""
        t, m, p = TABLES["transactions"], TABLES["meter_values"], TABLES["charging_profiles"]
        query = select(t).where(t.c.transaction_id == transaction_id)
        if charge_point is not None:
            query = query.where(t.c.charge_point_id == charge_point)
        with self.engine.connect() as connection:
            rows = connection.execute(query.limit(2)).all()
            if not rows:
                return None
            if len(rows) > 1:
                raise AmbiguousTransaction(transaction_id)
            row = rows[0]
            cp = row.charge_point_id
            meters = connection.execute(
                select(m)
                .where(m.c.transaction_id == transaction_id, m.c.charge_point_id == cp)
                .order_by(m.c.measured_at)
            ).all()
            profiles = connection.execute(
                select(p)
                .where(p.c.transaction_id == transaction_id, p.c.charge_point_id == cp)
                .order_by(p.c.step, p.c.id)
            ).all()
        return _session(row._mapping, extra=True) | {
            "meter_values": [
                {
                    "measured_at": _iso(r.measured_at),
                    "energy_import_wh": r.energy_import_wh,
                    "energy_export_wh": r.energy_export_wh,
                    "power_kw": r.power_kw,
                    "soc_pct": r.soc_pct,
                }
                for r in meters
            ],
            "profiles": [
                {
                    "epoch": r.epoch,
                    "step": r.step,
                    "limit_kw": r.limit_kw,
                    "status": r.status,
                    "sent_at": _iso(r.sent_at),
                }
                for r in profiles
            ],
        }

    def decisions(
        self, *, since: datetime | None = None, until: datetime | None = None, epoch: str | None = None,
        site: str | None = None,
    ) -> list[dict[str, Any]]:  # fmt: skip
        """Decisions in [since, until) of simulated time (of one replay, of one site), oldest first."""
        return self.decisions_page(since=since, until=until, epoch=epoch, site=site).rows

    def decisions_page(
        self, *, since: datetime | None = None, until: datetime | None = None, epoch: str | None = None,
        site: str | None = None, limit: int | None = None, cursor: str | None = None,
    ) -> Page:  # fmt: skip
        """`decisions`, at most ``limit`` of them after ``cursor`` (a page's ``next_cursor``; `BadCursor`)."""
        since, until = self._at(since), self._at(until)
        d = TABLES["decisions"]
        conditions: list[ColumnElement[bool]] = [true()] if epoch is None else [d.c.epoch == epoch]
        if site is not None:
            conditions.append(d.c.site == site)
        if since is not None:
            conditions.append(d.c.time >= since)
        if until is not None:
            conditions.append(d.c.time < until)
        rows = self._page(select(d).where(and_(*conditions)), d, DECISION_ORDER, DECISION_CURSOR, limit, cursor)
        return Page([_plain(row) for row in rows[:limit]], self._next(rows, DECISION_ORDER, limit))

    def dso_limits(
        self, *, site: str | None = None, since: datetime | None = None, until: datetime | None = None,
        limit: int = 10_000,
    ) -> list[dict[str, Any]]:  # fmt: skip
        """The compliance ledger (the DSO's limit per decided step), oldest first, at most ``limit`` rows."""
        since, until = self._at(since), self._at(until)
        table = TABLES["dso_limits"]
        conditions: list[ColumnElement[bool]] = [true()] if site is None else [table.c.site == site]
        if since is not None:
            conditions.append(table.c.time >= since)
        if until is not None:
            conditions.append(table.c.time < until)
        query = select(table).where(and_(*conditions)).order_by(table.c.time, table.c.site, table.c.step).limit(limit)
        with self.engine.connect() as connection:
            return [_plain(row) for row in connection.execute(query).mappings()]

    def last_decision(self, *, site: str | None = None) -> dict[str, Any] | None:
        """The latest recorded decision (of one site; where an agent that restarts picks up)."""
        d = TABLES["decisions"]
        query = select(d).order_by(d.c.time.desc(), d.c.step.desc()).limit(1)
        if site is not None:
            query = query.where(d.c.site == site)
        with self.engine.connect() as connection:
            row = connection.execute(query).first()
        return (
            None if row is None else {k: (_iso(v) if isinstance(v, datetime) else v) for k, v in row._mapping.items()}
        )

    def open_transactions(self) -> list[dict[str, Any]]:
        """Every transaction not ended, whole rows (what the CSMS reads back at start)."""
        t = TABLES["transactions"]
        with self.engine.connect() as connection:
            rows = connection.execute(select(t).where(t.c.ended_at.is_(None))).all()
        return [{k: (utc(v) if isinstance(v, datetime) else v) for k, v in r._mapping.items()} for r in rows]

    def max_numeric_transaction(self) -> int:
        """The largest OCPP 1.6 (numeric) transaction id recorded, 0 without one."""
        t = TABLES["transactions"]
        with self.engine.connect() as connection:
            ids = connection.execute(select(t.c.transaction_id)).scalars().all()
        return max((int(i) for i in ids if i.isdigit()), default=0)


__all__ = ["SESSION_FIELDS", "AmbiguousTransaction", "BadCursor", "Page", "Records", "decode_cursor", "encode_cursor"]
