"""How a service writes the records: `RecordWriter.submit` queues facts without blocking (the decision and steering
paths never wait for the database), a thread writes them in one transaction per batch (about once a step). A
database that is locked, full or unreachable does not stop the service: the facts stay queued, up to a bound, and
are written once it is back; beyond the bound the oldest are dropped and counted as lost — never silently. A
fact is checked against its table at `submit` (`schema.fact_problems`); one the database refuses is dropped alone.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Engine, and_
from sqlalchemy import update as sql_update
from sqlalchemy.dialects import postgresql, sqlite
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError

from .schema import FENCED, ONCE, TABLES, UPDATE_PREFIX, UPSERT, fact_problems

log = logging.getLogger("records")
UNEXPECTED_HOLD_S = 60.0
"""How long an unexpected writer error keeps `RecordWriter.healthy` false [s]."""
MAX_QUEUED_FACTS = 200_000
"""Facts held in memory while the database is away (about 3 days of a 150-charger site's meter values)."""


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
                # A fresh connection for the retry: an SQLite connection keeps the schema it parsed until a
                # transaction reads the file, and an INSERT is prepared before that; one that saw a table while a
                # migration was changing its key would refuse every retry after the migration is done.
                self.engine.dispose()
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


def _stale(table: str, merged: Mapping[str, Any], row: Mapping[str, Any]) -> bool:
    """Whether ``row`` is a fenced table's fact of an older decider than the row it would merge onto (`FENCED`)."""
    column = FENCED.get(table)
    return column is not None and column in row and column in merged and row[column] < merged[column]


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
                if not _stale(name, written[key], row):
                    written[key] |= row
            else:
                updates = rows.setdefault(table, {})
                assert isinstance(updates, dict)
                if not _stale(name, updates.get(key, {}), row):
                    updates[key] = {**updates.get(key, {}), **row}
        elif table in UPSERT:
            keys = tuple(c.name for c in TABLES[table].primary_key.columns)
            by_key = rows.setdefault(table, {})
            assert isinstance(by_key, dict)
            key = tuple(row[k] for k in keys)
            if not _stale(table, by_key.get(key, {}), row):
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
                fence = FENCED.get(table.name)
                for row in rows:
                    where = and_(*(table.c[k] == row[k] for k in keys))
                    if fence is not None and fence in row:  # only onto a row of the same or an older decider
                        where = and_(where, table.c[fence] <= row[fence])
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
                    fence = FENCED.get(name)
                    newer = table.c[fence] <= insert.excluded[fence] if fence is not None and fence in columns else None
                    statement = (
                        insert.on_conflict_do_update(index_elements=keys, set_=update, where=newer)
                        if update
                        else insert.on_conflict_do_nothing(index_elements=keys)
                    )
                elif name in ONCE:
                    statement = insert.on_conflict_do_nothing(index_elements=list(ONCE[name]))
                else:
                    statement = insert
                connection.execute(statement, group)


__all__ = ["MAX_QUEUED_FACTS", "Fact", "RecordWriter", "WriterCounts", "write_batch"]
