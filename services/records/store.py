"""Open, migrate, write and read the records database: the names of `services.records.engine`,
`services.records.revisions`, `services.records.writer` and `services.records.queries` in one place, as earlier
releases imported them from here."""

from __future__ import annotations

from .engine import connect, sqlite_url, utc
from .queries import SESSION_FIELDS, Records
from .revisions import MIGRATIONS, current_revision, ensure_schema, head_revision, migrate
from .writer import MAX_QUEUED_FACTS, UNEXPECTED_HOLD_S, Fact, RecordWriter, WriterCounts, write_batch

__all__ = [
    "MAX_QUEUED_FACTS",
    "MIGRATIONS",
    "SESSION_FIELDS",
    "UNEXPECTED_HOLD_S",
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
