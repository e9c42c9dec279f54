"""Alembic's environment for the records database: online migrations on the connection or URL the caller gives
(`services.records.migrate`); the target metadata is `services.records.schema`."""

from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from services.records.schema import metadata

config = context.config
connection = config.attributes.get("connection")
if connection is not None:
    context.configure(connection=connection, target_metadata=metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()
else:
    with create_engine(config.get_main_option("sqlalchemy.url") or "").connect() as opened:
        context.configure(connection=opened, target_metadata=metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
