"""``python -m services.records``: migrate the records database, or say where it stands.

python -m services.records upgrade --database-url sqlite:///out/records.sqlite
python -m services.records downgrade --revision -1 --database-url postgresql+psycopg://cpo@db/records
python -m services.records current --database-url sqlite:///out/records.sqlite
python -m services.records issue-secrets --out deploy/records --owner 10001:10001   # the compose stack's
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Annotated

import typer

from services.ownership import give_to, parse_owner

from .engine import connect
from .revisions import current_revision, head_revision, migrate

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None, no_args_is_help=True)
URL = Annotated[str, typer.Option(help="sqlite:///PATH or postgresql+psycopg://USER@HOST/DB")]


@app.command()
def upgrade(
    database_url: URL,
    revision: Annotated[str, typer.Option(help="target revision")] = "head",
) -> None:
    """Upgrade the database to a revision (the newest by default)."""
    engine = connect(database_url)
    migrate(engine, revision)
    typer.echo(f"records at revision {current_revision(engine)} (newest {head_revision()})")


@app.command()
def downgrade(
    database_url: URL,
    revision: Annotated[str, typer.Option(help="target revision, or -1 for one step")] = "-1",
) -> None:
    """Downgrade the database (one step by default)."""
    engine = connect(database_url)
    migrate(engine, revision)
    typer.echo(f"records at revision {current_revision(engine)}")


@app.command()
def current(database_url: URL) -> None:
    """Print the database's revision and the newest one."""
    typer.echo(f"{current_revision(connect(database_url))} (newest {head_revision()})")


@app.command("issue-secrets")
def issue_secrets(
    out: Annotated[Path, typer.Option(help="folder for the compose stack's database secrets")] = Path("deploy/records"),
    owner: Annotated[str | None, typer.Option(help="UID[:GID] to hand the files to (the containers' user)")] = None,
    host: Annotated[str, typer.Option(help="the database server's name on the stack's network")] = "postgres",
    user: Annotated[str, typer.Option(help="the database user")] = "cpo",
    database: Annotated[str, typer.Option(help="the database")] = "records",
) -> None:
    """A fresh database password for the compose stack: ``password`` (read by the PostgreSQL container at its
    first start), ``pgpass`` (libpq's PGPASSFILE, read by the CSMS and the agent) and ``data/`` (the server's
    data folder), each only its owner's."""
    owner_ids = parse_owner(owner) if owner else None
    out.mkdir(parents=True, exist_ok=True)
    (out / "data").mkdir(mode=0o700, exist_ok=True)
    password = secrets.token_urlsafe(24)
    files = {"password": password + "\n", "pgpass": f"{host}:5432:{database}:{user}:{password}\n"}
    for name, text in files.items():
        path = out / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        path.chmod(0o600)
    if owner_ids is not None:
        give_to([out, out / "data", *(out / name for name in files)], owner_ids)
    typer.echo(
        f"database secrets in {out} (password, pgpass, data/); the URL: postgresql+psycopg://{user}@{host}:5432/{database}"
    )


if __name__ == "__main__":
    app()
