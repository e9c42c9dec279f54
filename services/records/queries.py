"""Read-only queries over the records (the agent's ``/sessions``, ``/sessions.csv`` and ``/decisions``; the open
transactions a restarted CSMS reads back)."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import ColumnElement, Engine, and_, or_, select, true

from .engine import utc
from .schema import TABLES

SESSION_FIELDS = (
    "transaction_id", "charge_point_id", "evse_id", "id_token", "started_at", "ended_at", "energy_charged_kwh",
    "energy_discharged_kwh", "soc_start", "soc_end", "status",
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
        ended_only: bool = False,
        details: bool = False,
    ) -> list[dict[str, Any]]:
        """Sessions that overlap [since, until), oldest first (``details``: with stop reason, requested energy,
        departure, authorization and direction, as `session` gives them, in the same one query)."""
        since, until = self._at(since), self._at(until)
        t = TABLES["transactions"]
        query = select(t).order_by(t.c.started_at, t.c.transaction_id)
        if since is not None:
            query = query.where(or_(t.c.ended_at.is_(None), t.c.ended_at >= since))
        if until is not None:
            query = query.where(t.c.started_at < until)
        if charge_point is not None:
            query = query.where(t.c.charge_point_id == charge_point)
        if ended_only:
            query = query.where(t.c.ended_at.is_not(None))
        with self.engine.connect() as connection:
            return [_session(row._mapping, extra=details) for row in connection.execute(query)]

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
        since, until = self._at(since), self._at(until)
        d = TABLES["decisions"]
        conditions: list[ColumnElement[bool]] = [true()] if epoch is None else [d.c.epoch == epoch]
        if site is not None:
            conditions.append(d.c.site == site)
        if since is not None:
            conditions.append(d.c.time >= since)
        if until is not None:
            conditions.append(d.c.time < until)
        query = select(d).where(and_(*conditions)).order_by(d.c.time, d.c.epoch, d.c.step)
        with self.engine.connect() as connection:
            return [_plain(row._mapping) for row in connection.execute(query)]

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


__all__ = ["SESSION_FIELDS", "AmbiguousTransaction", "Records"]
