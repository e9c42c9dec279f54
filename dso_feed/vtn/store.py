"""The VTN's state in the DSO's own database (SQLite by default, PostgreSQL by URL): every OpenADR object as its JSON
body, by kind and id. A VTN restarted on the same database serves what it served."""

from __future__ import annotations

import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import JSON, Column, DateTime, Engine, MetaData, String, Table, create_engine, delete, select, update

metadata = MetaData()
objects = Table(
    "objects",
    metadata,
    Column("kind", String(16), primary_key=True),  # program, event, ven, report, subscription
    Column("id", String(64), primary_key=True),
    Column("body", JSON, nullable=False),
    Column("modified_at", DateTime(timezone=True), nullable=False),
)
OBJECT_TYPES = {
    "program": "PROGRAM",
    "event": "EVENT",
    "ven": "VEN",
    "report": "REPORT",
    "subscription": "SUBSCRIPTION",
}


def open_store(url: str) -> Store:
    engine = create_engine(url, connect_args={"check_same_thread": False} if url.startswith("sqlite") else {})
    metadata.create_all(engine)
    return Store(engine)


class Store:
    """Create, read, replace and delete OpenADR objects; the VTN stamps ids and times."""

    def __init__(self, engine: Engine) -> None:
        self.engine = engine

    def create(self, kind: str, body: dict[str, Any]) -> dict[str, Any]:
        now = datetime.now(UTC)
        stamp = now.isoformat().replace("+00:00", "Z")
        stored = body | {"id": uuid.uuid4().hex, "objectType": OBJECT_TYPES[kind], "createdDateTime": stamp,
                         "modificationDateTime": stamp}  # fmt: skip
        with self.engine.begin() as connection:
            connection.execute(objects.insert().values(kind=kind, id=stored["id"], body=stored, modified_at=now))
        return stored

    def get(self, kind: str, object_id: str) -> dict[str, Any] | None:
        with self.engine.connect() as connection:
            row = connection.execute(select(objects.c.body).where(objects.c.kind == kind, objects.c.id == object_id))
            found = row.scalar_one_or_none()
        return dict(found) if found is not None else None

    def all(self, kind: str, keep: Callable[[dict[str, Any]], bool] = lambda _: True) -> list[dict[str, Any]]:
        with self.engine.connect() as connection:
            rows = connection.execute(select(objects.c.body).where(objects.c.kind == kind).order_by(objects.c.id))
            bodies = [dict(body) for body in rows.scalars()]
        return sorted((b for b in bodies if keep(b)), key=lambda b: b["createdDateTime"])

    def replace(self, kind: str, object_id: str, body: dict[str, Any]) -> dict[str, Any] | None:
        old = self.get(kind, object_id)
        if old is None:
            return None
        now = datetime.now(UTC)
        stored = body | {key: old[key] for key in ("id", "objectType", "createdDateTime")}
        stored["modificationDateTime"] = now.isoformat().replace("+00:00", "Z")
        with self.engine.begin() as connection:
            connection.execute(update(objects).where(objects.c.kind == kind, objects.c.id == object_id)
                               .values(body=stored, modified_at=now))  # fmt: skip
        return stored

    def remove(self, kind: str, object_id: str) -> dict[str, Any] | None:
        old = self.get(kind, object_id)
        if old is not None:
            with self.engine.begin() as connection:
                connection.execute(delete(objects).where(objects.c.kind == kind, objects.c.id == object_id))
        return old


__all__ = ["OBJECT_TYPES", "Store", "metadata", "open_store"]
