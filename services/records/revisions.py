"""The records schema's revisions (Alembic, `services/records/migrations`): which one a database is at, upgrade and
downgrade, and `ensure_schema` for services that start together on one file."""

from __future__ import annotations

import time
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine
from sqlalchemy.exc import SQLAlchemyError

MIGRATIONS = Path(__file__).parent / "migrations"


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


__all__ = ["MIGRATIONS", "current_revision", "ensure_schema", "head_revision", "migrate"]
