"""Open, migrate, write and read the records database.

`RecordWriter` is how a service writes: `submit` queues facts without blocking (the decision and steering paths
never wait for the database), a thread writes them in one transaction per batch (about once a step). A database
that is locked, full or unreachable does not stop the service: the facts stay queued, up to a bound, and are
written once it is back; beyond the bound the oldest are dropped and counted as lost — never silently.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import ColumnElement, Engine, and_, create_engine, event, or_, select, true
from sqlalchemy import update as sql_update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError, SQLAlchemyError

from .schema import ONCE, TABLES, UPDATE_PREFIX, UPSERT, fact_problems

log = logging.getLogger("records")
UNEXPECTED_HOLD_S = 60.0
"""How long an unexpected writer error keeps `RecordWriter.healthy` false [s]."""

MIGRATIONS = Path(__file__).parent / "migrations"
MAX_QUEUED_FACTS = 200_000
"""Facts held in memory while the database is away (about 3 days of a 150-charger site's meter values)."""


def sqlite_url(path: Path) -> str:
    """The URL of an SQLite file (the embedded default, ``<out>/records.sqlite``)."""
    return f"sqlite:///{path.resolve()}"


def connect(url: str, *, busy_timeout_s: float = 5.0) -> Engine:
    """An engine on ``url``: SQLite in WAL mode (readers never block the writer, several services share the file)
    with a busy timeout; PostgreSQL through psycopg (``postgresql+psycopg://user@host/db``)."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"timeout": busy_timeout_s, "check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _pragmas(connection: Any, _: Any) -> None:
            cursor = connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute(f"PRAGMA busy_timeout={round(busy_timeout_s * 1000)}")
            cursor.close()

        return engine
    if url.startswith("postgresql"):
        return create_engine(url, pool_pre_ping=True, connect_args={"connect_timeout": max(1, round(busy_timeout_s))})
    raise ValueError(f"records database URL {url!r}: use sqlite:///PATH or postgresql+psycopg://USER@HOST/DB")


def _alembic(engine: Engine) -> Config:
    config = _script_config()
    config.set_main_option("sqlalchemy.url", engine.url.render_as_string(hide_password=False))
    return config


def head_revision() -> str:
    """The newest migration's revision."""
    head = ScriptDirectory.from_config(_script_config()).get_current_head()
    assert head is not None
    return head


def _script_config() -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    return config


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (None: empty, never migrated)."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def migrate(engine: Engine, revision: str = "head") -> None:
    """Upgrade (or, with ``-1`` or an older revision, downgrade) the database to ``revision``."""
    config = _alembic(engine)
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        current = MigrationContext.configure(connection).get_current_revision()
        script = ScriptDirectory.from_config(config)
        if revision.startswith("-") or (
            revision != "head" and current is not None and _is_older(script, revision, current)
        ):
            command.downgrade(config, revision)
        else:
            command.upgrade(config, revision)


def _is_older(script: ScriptDirectory, revision: str, current: str) -> bool:
    return revision != current and any(r.revision == revision for r in script.iterate_revisions(current, "base"))


def ensure_schema(engine: Engine, *, attempts: int = 5) -> None:
    """Migrate to the newest revision unless the database is there already; two services starting at once on
    one SQLite file may race: the loser sees the winner's tables and tries again."""
    head = head_revision()
    for attempt in range(attempts):
        try:
            if current_revision(engine) == head:
                return
            migrate(engine)
            return
        except SQLAlchemyError:
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))


def utc(moment: datetime | None) -> datetime | None:
    """A stored time as UTC (SQLite gives naive datetimes back; they were written in UTC)."""
    if moment is None:
        return None
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)


Fact = tuple[str, dict[str, Any]]
"""(table name, row): a row for an upsert table may give only some columns beyond its key, as long as they hold
every column that cannot be empty (the database checks that before it sees the key exists); the table named
``UPDATE_PREFIX + name`` changes columns of a row that exists (`RecordWriter.update`)."""


@dataclass
class WriterCounts:
    """What the writer did, for /metrics and the service's summary."""

    written: int = 0
    """Facts written."""
    lost: int = 0
    """Facts dropped because the queue was full while the database was away."""
    write_errors: int = 0
    """Batches that failed (each retried)."""
    batches: int = 0
    invalid: int = 0
    """Facts refused as such, at `RecordWriter.submit` (`schema.fact_problems`) or by the database (a constraint,
    a value): dropped, counted and logged without their values, so that one bad fact never holds up the others."""
    invalid_by_table: dict[str, int] = field(default_factory=dict)
    unexpected_errors: int = 0
    """Errors of the writer that were neither the database away nor a fact it refused (a driver that raised on a
    value): counted, logged, the facts that raised dropped alone, and the writer goes on."""
    by_table: dict[str, int] = field(default_factory=dict)


class RecordWriter:
    """Queues facts and writes them from its own thread, one transaction per batch."""

    def __init__(
        self,
        engine: Engine,
        *,
        service: str,
        max_queued: int = MAX_QUEUED_FACTS,
        flush_interval_s: float = 0.5,
        retry_s: float = 1.0,
    ) -> None:
        self.engine, self.service = engine, service
        self.max_queued, self.flush_interval_s, self.retry_s = max_queued, flush_interval_s, retry_s
        self.counts = WriterCounts()
        self.error: str | None = None
        """The last write's error while the database is away (None: healthy)."""
        self._queue: deque[tuple[int, str, dict[str, Any]]] = deque()
        """(sequence number, table, row): a batch written pops what it held, not what overflow left behind."""
        self._seq = 0
        self._written_seq = 0
        """Every fact up to this sequence number is written."""
        self._written = threading.Condition()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._unexpected_at = -float("inf")
        self._thread = threading.Thread(target=self._run, name=f"records-{service}", daemon=True)
        self._thread.start()

    # -- the service's side ---------------------------------------------------------------------------------------

    def submit(self, table: str, row: Mapping[str, Any]) -> int:
        """Queue one fact (never blocks, never raises for the database's sake); returns its sequence number
        (`wait_for`)."""
        if table.removeprefix(UPDATE_PREFIX) not in TABLES:
            raise KeyError(f"no records table {table!r}")
        problems = fact_problems(table, row)
        if problems:
            self._refuse(table, "; ".join(problems))
            return self._seq
        # Every time in UTC: SQLite keeps a time's digits, not its offset.
        fact = {k: (v.astimezone(UTC) if isinstance(v, datetime) and v.tzinfo else v) for k, v in row.items()}
        with self._lock:
            self._seq += 1
            self._queue.append((self._seq, table, fact))
            overflow = len(self._queue) - self.max_queued
            for _ in range(max(overflow, 0)):
                self._queue.popleft()
                self.counts.lost += 1
        if overflow > 0:
            log.error("records queue full (%d facts): %d oldest lost", self.max_queued, overflow)
        return self._seq

    @property
    def last_seq(self) -> int:
        """The sequence number of the latest fact submitted."""
        return self._seq

    def wait_for(self, seq: int, timeout_s: float, *, through_outage: bool = False) -> bool:
        """Block until the fact ``seq`` (and every one before) is written; False after ``timeout_s``, or at once
        while the database is away unless ``through_outage`` (the fact stays queued either way)."""
        self.flush()

        def done() -> bool:
            return self._written_seq >= seq or (not through_outage and self.error is not None)

        with self._written:
            return self._written.wait_for(done, timeout_s) and self._written_seq >= seq

    def update(self, table: str, row: Mapping[str, Any]) -> int:
        """Queue a change to some columns of a row written before (by primary key; no row: nothing changes)."""
        if table not in UPSERT:
            raise KeyError(f"records table {table!r} is not updated in place")
        return self.submit(UPDATE_PREFIX + table, row)

    def flush(self) -> None:
        """Ask for the queue to be written now (the end of a step); does not wait."""
        self._wake.set()

    @property
    def queued(self) -> int:
        """Facts not written yet."""
        with self._lock:
            return len(self._queue)

    @property
    def reachable(self) -> bool:
        """The database answered the last write (or none was tried): what is queued can be waited for."""
        return self.error is None

    @property
    def healthy(self) -> bool:
        """The last write succeeded (or none was tried), and no unexpected error broke a write in the last
        `UNEXPECTED_HOLD_S` (so /health and v2g_records_healthy show it to a scrape, not only for one batch)."""
        recent = time.monotonic() - self._unexpected_at < UNEXPECTED_HOLD_S
        return self.error is None and not recent

    def wait_written(self, timeout_s: float = 10.0) -> bool:
        """Block until everything submitted so far is written (tests, shutdown); False on timeout."""
        return self.wait_for(self.last_seq, timeout_s, through_outage=True)

    def close(self, timeout_s: float = 5.0) -> None:
        """Write what is queued (at most ``timeout_s``; at once while the database is away: a shutdown must not
        wait on a server that is not there), then stop; what could not be written is counted lost. Once only."""
        if self._stop.is_set():
            return
        reachable = self.reachable  # what is queued can still be written
        if reachable:
            self.wait_written(timeout_s)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=timeout_s if reachable else 0.5)
        left = self.queued
        if left:
            self.counts.lost += left
            log.error("records: %d facts not written at shutdown (database unavailable: %s)", left, self.error)
        self.engine.dispose()

    # -- the writer thread ----------------------------------------------------------------------------------------

    def _refuse(self, table: str, reason: str) -> None:
        """Count and log one fact dropped as such (its table and why, never its values: personal data)."""
        name = table.removeprefix(UPDATE_PREFIX)
        self.counts.invalid += 1
        self.counts.invalid_by_table[name] = self.counts.invalid_by_table.get(name, 0) + 1
        log.error("records: a %s fact refused, dropped: %s", name, reason)

    def _write_each(self, batch: list[Fact]) -> None:
        """A batch the database refused, or that broke the writer: fact by fact, the refused ones dropped and counted
        (``invalid``); the database going away meanwhile is raised as for a batch."""
        for table, row in batch:
            try:
                write_batch(self.engine, [(table, row)])
            except (IntegrityError, DataError) as error:
                self._refuse(table, type(error).__name__)
            except Exception as error:  # a driver's own error on one value must not stop the writer
                if _database_away(error):
                    raise
                self._refuse(table, f"{type(error).__name__} in the driver")

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.flush_interval_s if self.error is None else self.retry_s)
            self._wake.clear()
            with self._lock:
                held = list(self._queue)
            batch = [(table, row) for _, table, row in held]
            if not batch:
                continue
            refused_before = self.counts.invalid
            try:
                try:
                    write_batch(self.engine, batch)
                except (IntegrityError, DataError):
                    self._write_each(batch)
                except Exception as error:  # whatever broke it, the writer goes on
                    if _database_away(error):
                        raise
                    self.counts.unexpected_errors += 1
                    self._unexpected_at = time.monotonic()
                    log.error("records writer: %s on a batch of %d facts; writing them one by one",
                              type(error).__name__, len(batch))  # fmt: skip
                    self._write_each(batch)
            except (DBAPIError, OSError) as error:  # `_database_away`: the batch stays queued
                self.counts.write_errors += 1
                first = self.error is None
                self.error = f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
                (log.error if first else log.debug)(
                    "records database unavailable (%s): %d facts queued, steering goes on", self.error, len(batch)
                )
                with self._written:
                    self._written.notify_all()
                continue
            if self.error is not None:
                log.warning("records database back: %d queued facts written", len(batch))
            self.error = None
            self.counts.written += len(batch) - (self.counts.invalid - refused_before)
            self.counts.batches += 1
            for table, _ in batch:
                name = table.removeprefix(UPDATE_PREFIX)
                self.counts.by_table[name] = self.counts.by_table.get(name, 0) + 1
            with self._lock:
                while self._queue and self._queue[0][0] <= held[-1][0]:
                    self._queue.popleft()
            with self._written:
                self._written_seq = held[-1][0]
                self._written.notify_all()


def _database_away(error: BaseException) -> bool:
    """An error of the database itself (connection, lock, disk, a table not there yet: every driver error but a
    refused fact, which the callers catch first) or of the link to it: the batch is retried, not dropped. What
    else raises is the fact's (a value the driver cannot bind) or a bug."""
    return isinstance(error, DBAPIError | OSError)


def _merged(batch: Iterable[Fact]) -> dict[str, list[dict[str, Any]]]:
    """Rows per table in order; an upsert table's rows merged by primary key (a row updated twice in one batch is
    written once, with the later values), a write-once table's repeated keys kept once."""
    rows: dict[str, dict[Any, dict[str, Any]] | list[dict[str, Any]]] = {}
    for table, row in batch:
        if table.startswith(UPDATE_PREFIX):  # onto the row this batch writes, else an UPDATE after the writes
            name = table.removeprefix(UPDATE_PREFIX)
            keys = tuple(c.name for c in TABLES[name].primary_key.columns)
            key = tuple(row[k] for k in keys)
            written = rows.get(name, {})
            assert isinstance(written, dict)
            if key in written:
                written[key] |= row
            else:
                updates = rows.setdefault(table, {})
                assert isinstance(updates, dict)
                updates[key] = {**updates.get(key, {}), **row}
        elif table in UPSERT:
            keys = tuple(c.name for c in TABLES[table].primary_key.columns)
            by_key = rows.setdefault(table, {})
            assert isinstance(by_key, dict)
            key = tuple(row[k] for k in keys)
            by_key[key] = {**by_key.get(key, {}), **row}
        elif table in ONCE:
            by_key = rows.setdefault(table, {})
            assert isinstance(by_key, dict)
            by_key.setdefault(tuple(row[k] for k in ONCE[table]), row)
        else:
            listed = rows.setdefault(table, [])
            assert isinstance(listed, list)
            listed.append(row)
    merged = {t: list(r.values()) if isinstance(r, dict) else r for t, r in rows.items()}
    return dict(sorted(merged.items(), key=lambda item: item[0].startswith(UPDATE_PREFIX)))


def write_batch(engine: Engine, batch: Iterable[Fact]) -> None:
    """Write facts in one transaction: upserts by primary key, write-once rows ignored when there already."""
    dialect = postgresql if engine.dialect.name == "postgresql" else sqlite
    with engine.begin() as connection:
        for name, rows in _merged(batch).items():
            if name.startswith(UPDATE_PREFIX):
                table = TABLES[name.removeprefix(UPDATE_PREFIX)]
                keys = [c.name for c in table.primary_key.columns]
                for row in rows:
                    where = and_(*(table.c[k] == row[k] for k in keys))
                    connection.execute(
                        sql_update(table).where(where).values({k: v for k, v in row.items() if k not in keys})
                    )
                continue
            table = TABLES[name]
            by_columns: dict[tuple[str, ...], list[dict[str, Any]]] = {}
            for row in rows:
                by_columns.setdefault(tuple(sorted(row)), []).append(row)
            for columns, group in by_columns.items():
                insert = dialect.insert(table)
                if name in UPSERT:
                    keys = [c.name for c in table.primary_key.columns]
                    update = {c: insert.excluded[c] for c in columns if c not in keys}
                    statement = (
                        insert.on_conflict_do_update(index_elements=keys, set_=update)
                        if update
                        else insert.on_conflict_do_nothing(index_elements=keys)
                    )
                elif name in ONCE:
                    statement = insert.on_conflict_do_nothing(index_elements=list(ONCE[name]))
                else:
                    statement = insert
                connection.execute(statement, group)


# -- reading (the agent's REST API) -------------------------------------------------------------------------------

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

    def session(self, transaction_id: str) -> dict[str, Any] | None:
        """One session with its meter values and the profiles it was sent (None: no such transaction)."""
        t, m, p = TABLES["transactions"], TABLES["meter_values"], TABLES["charging_profiles"]
        with self.engine.connect() as connection:
            row = connection.execute(select(t).where(t.c.transaction_id == transaction_id)).first()
            if row is None:
                return None
            meters = connection.execute(
                select(m).where(m.c.transaction_id == transaction_id).order_by(m.c.measured_at)
            ).all()
            profiles = connection.execute(
                select(p).where(p.c.transaction_id == transaction_id).order_by(p.c.step, p.c.id)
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
        self, *, since: datetime | None = None, until: datetime | None = None, epoch: str | None = None
    ) -> list[dict[str, Any]]:
        """Decisions in [since, until) of simulated time (of one replay), oldest first."""
        since, until = self._at(since), self._at(until)
        d = TABLES["decisions"]
        conditions: list[ColumnElement[bool]] = [true()] if epoch is None else [d.c.epoch == epoch]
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


__all__ = [
    "SESSION_FIELDS",
    "Fact",
    "RecordWriter",
    "Records",
    "WriterCounts",
    "connect",
    "current_revision",
    "ensure_schema",
    "head_revision",
    "migrate",
    "sqlite_url",
    "utc",
    "write_batch",
]
