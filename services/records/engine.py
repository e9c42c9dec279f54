"""The records database's engine: SQLite (embedded, WAL, a busy timeout) or PostgreSQL through psycopg; times are
stored in UTC."""

from __future__ import annotations

import os
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event


def sqlite_url(path: Path) -> str:
    """The URL of an SQLite file (the embedded default, ``<out>/records.sqlite``)."""
    return f"sqlite:///{path.resolve()}"


def connect(url: str, *, busy_timeout_s: float = 5.0) -> Engine:
    """An engine on ``url``: SQLite in WAL mode (readers never block the writer, several services share the file)
    with a busy timeout; PostgreSQL through psycopg (``postgresql+psycopg://user@host/db``)."""
    if url.startswith("sqlite"):
        _owner_only(url)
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


def utc(moment: datetime | None) -> datetime | None:
    """A stored time as UTC (SQLite gives naive datetimes back; they were written in UTC)."""
    if moment is None:
        return None
    return moment.replace(tzinfo=UTC) if moment.tzinfo is None else moment.astimezone(UTC)


def _owner_only(url: str) -> None:
    """Create a new SQLite file owner-only (0600) before SQLite does (0644 under the usual umask): it holds
    idTokens. SQLite gives its -wal and -shm files the database file's mode."""
    path = url.removeprefix("sqlite:///")
    if not path or path == ":memory:" or url == "sqlite://" or os.path.exists(path):
        return
    try:
        os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
    except (FileExistsError, FileNotFoundError):  # created meanwhile, or a folder not there (SQLite says so)
        return


__all__ = ["connect", "sqlite_url", "utc"]
