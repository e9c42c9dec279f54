"""The system of record: what the site did (charge points, transactions, meter values, profiles, decisions, the
DSO feed steps used), in SQLite (embedded, ``<out>/records.sqlite``) or PostgreSQL, migrated by Alembic."""

from .schema import TABLES, metadata
from .store import (
    SESSION_FIELDS,
    Records,
    RecordWriter,
    connect,
    current_revision,
    ensure_schema,
    head_revision,
    migrate,
    sqlite_url,
    utc,
)

__all__ = [
    "SESSION_FIELDS",
    "TABLES",
    "RecordWriter",
    "Records",
    "connect",
    "current_revision",
    "ensure_schema",
    "head_revision",
    "metadata",
    "migrate",
    "sqlite_url",
    "utc",
]
