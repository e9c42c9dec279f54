"""``python -m services.records``: migrate the records database, or say where it stands.

python -m services.records upgrade --database-url sqlite:///out/records.sqlite
python -m services.records downgrade --revision -1 --database-url postgresql+psycopg://cpo@db/records
python -m services.records current --database-url sqlite:///out/records.sqlite
"""

from __future__ import annotations

from typing import Annotated

import typer

from .store import connect, current_revision, head_revision, migrate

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


if __name__ == "__main__":
    app()
