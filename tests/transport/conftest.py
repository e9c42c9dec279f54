"""The records database of each kind, for the tests of the system of record and of the decider leases."""

from __future__ import annotations

import itertools

import pytest
from sqlalchemy import text

from benchmarks.postgres import throwaway_server
from services.records import connect
from services.records import sqlite_url as sqlite_file_url

NAMES = itertools.count()


@pytest.fixture(scope="session")
def postgres_server():
    with throwaway_server() as url:
        yield url


@pytest.fixture(params=["sqlite", "postgresql"])
def url(request, tmp_path):
    """An empty database of each kind (PostgreSQL: a fresh database on the session's throwaway server)."""
    if request.param == "sqlite":
        return sqlite_file_url(tmp_path / "records.sqlite")
    server = request.getfixturevalue("postgres_server")
    name = f"t{next(NAMES)}"
    admin = connect(server).execution_options(isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f"CREATE DATABASE {name}"))
    admin.dispose()
    return server.rsplit("/", 1)[0] + "/" + name
