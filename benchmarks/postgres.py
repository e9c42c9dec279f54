"""A throwaway PostgreSQL server for the records tests and benchmarks: a fresh cluster in a temporary folder,
started as a non-root user (postgres refuses root; as root the folder goes to Debian's ``postgres`` user) on a
free loopback port, stopped and removed at the end. Needs Debian's ``postgresql`` (``make test`` installs it)."""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from benchmarks.common import free_port


def server_binaries() -> Path | None:
    """The folder of initdb and pg_ctl (Debian: /usr/lib/postgresql/<major>/bin), newest major first."""
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    majors = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"), key=lambda p: int(Path(p).parts[-3]))
    return Path(majors[-1]).parent if majors else None


@contextmanager
def throwaway_server() -> Iterator[str]:
    """Start a cluster; yields its SQLAlchemy URL (database ``records``, user ``cpo``, trust on loopback)."""
    binaries = server_binaries()
    if binaries is None:
        raise RuntimeError("no PostgreSQL server: apt-get install -y postgresql (make test installs it)")
    folder = Path(tempfile.mkdtemp(prefix="records-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:
        owner = pwd.getpwnam("postgres")
        os.chown(folder, owner.pw_uid, owner.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = folder / "data", free_port()

    def run(*command: str) -> None:
        subprocess.run([*as_user, *command], check=True, capture_output=True, timeout=120)

    try:
        run(str(binaries / "initdb"), "-D", str(data), "-A", "trust", "-U", "cpo", "--no-sync")
        options = f"-p {port} -k {folder} -c listen_addresses=127.0.0.1 -c fsync=off"
        run(str(binaries / "pg_ctl"), "-D", str(data), "-o", options, "-l", str(folder / "log"), "-w", "start")
        try:
            run(str(binaries / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "cpo", "records")
            yield f"postgresql+psycopg://cpo@127.0.0.1:{port}/records"
        finally:
            run(str(binaries / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop")
    finally:
        shutil.rmtree(folder, ignore_errors=True)
