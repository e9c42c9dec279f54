"""Who owns the secrets a deployment issues: keys and credential files stay mode 0600, so the process that reads
them must run as their owner. The compose stack's image runs as `CONTAINER_USER`; ``--owner`` of
`services.certs` and `services.charge_points` hands what they wrote to that user (as root, or as that user)."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

__all__ = ["CONTAINER_GID", "CONTAINER_UID", "CONTAINER_USER", "give_to", "parse_owner", "write_private"]

CONTAINER_UID = 10001
"""The uid of the ``stack`` user in `deploy/Dockerfile` (fixed, so that files can be issued for it on the host)."""
CONTAINER_GID = 10001
CONTAINER_USER = f"{CONTAINER_UID}:{CONTAINER_GID}"
"""``--owner`` value for files the compose stack's containers read."""


def parse_owner(text: str) -> tuple[int, int]:
    """``UID[:GID]`` (numbers, as inside a container the host's names mean nothing) -> (uid, gid); the gid
    defaults to the uid. `ValueError` for anything else."""
    uid, _, gid = text.partition(":")
    if not uid.isdigit() or not (gid.isdigit() or gid == ""):
        raise ValueError(f"expected UID[:GID] in numbers, e.g. {CONTAINER_USER}, got {text!r}")
    return int(uid), int(gid or uid)


def give_to(paths: Iterable[Path], owner: tuple[int, int]) -> None:
    """Make ``owner`` (uid, gid) own each path; modes are kept (keys stay 0600). `PermissionError` says how to
    run it when this process may not."""
    for path in paths:
        try:
            os.chown(path, *owner)
        except PermissionError:
            raise PermissionError(
                f"cannot hand {path} to uid {owner[0]}: run the command as root (sudo) or as that user"
            ) from None


def write_private(path: Path, text: str) -> None:
    """Write a secret file owner-only (0600 from its creation). In place, not by renaming a new file over it: a
    container that bind-mounts this one file keeps seeing it (a reader that catches it half-written keeps what it
    read last)."""
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "w") as handle:
        handle.write(text)
    os.chmod(path, 0o600)  # a file that existed keeps its mode otherwise
