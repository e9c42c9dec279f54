"""Who may connect to the CSMS as which charge point: OCPP security profile 2 credentials (HTTP basic auth over
TLS, one password per charge point), the files that carry them, and the check the gateway makes.

`issue` writes, into one folder:

- ``registry.json``: what the CSMS needs: each charge point id, its charger id (as in the setpoints) and a
  salted SHA-256 of its password (the passwords are 32 random characters, so a fast hash is enough);
- ``site.json``: the plaintext credentials of the ports the emulated site serves (its secret store);
- ``id_tokens.json``: the idToken allow-list (`services.id_tokens`), one token per port (``EV<charger id>``);
- ``<charger id>.json`` for each port left to an external charge point: ``charge_point_id``, ``url``,
  ``username``, ``password`` and ``ca_file`` (the CA to trust for ``wss://``), everything it needs to connect.

Every file is readable by its owner only.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import secrets
import string
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from services.id_tokens import TokenEntry, token_for, write_tokens
from services.ownership import CONTAINER_USER, give_to, parse_owner, write_private

__all__ = [
    "ChargePointCredentials",
    "RegistryEntry",
    "charge_point_id",
    "issue",
    "load_registry",
    "load_site",
    "verify_password",
]

PASSWORD_ALPHABET = string.ascii_letters + string.digits
PASSWORD_LENGTH = 32
"""OCPP 2.0.1 BasicAuthPassword: 16 to 40 characters."""


def charge_point_id(charger_id: int, *, prefix: str = "") -> str:
    """The charge point id (and basic-auth username) of a charger: ``CP0007`` for charger 7; with a site's
    ``prefix`` (a CSMS serving many sites: ids unique across them) ``SITE2-CP0007``."""
    return f"{prefix}CP{charger_id:04d}"


@dataclass(frozen=True)
class ChargePointCredentials:
    """What one charge point presents: its id (also the basic-auth username) and password."""

    charger_id: int
    charge_point_id: str
    password: str


@dataclass(frozen=True)
class RegistryEntry:
    """What the CSMS knows of one charge point: never the password itself."""

    charger_id: int
    charge_point_id: str
    salt: str
    password_sha256: str
    external: bool = False
    """Left to a charge point that connects by itself (hardware in the loop), not to the emulated site."""


def _digest(salt: str, password: str) -> str:
    return hashlib.sha256(f"{salt}:{password}".encode()).hexdigest()


def verify_password(entry: RegistryEntry, password: str) -> bool:
    """Whether ``password`` is this charge point's (constant-time comparison)."""
    return hmac.compare_digest(_digest(entry.salt, password), entry.password_sha256)


def _write_private(path: Path, payload: object) -> None:
    write_private(path, json.dumps(payload, indent=2) + "\n")


def issue(
    folder: Path,
    charger_ids: Iterable[int],
    *,
    external: Sequence[int] = (),
    url: str,
    ca_file: Path | None,
    prefix: str = "",
) -> dict[int, ChargePointCredentials]:
    """Fresh credentials for every charger: the registry, the emulated site's store and one file per external
    port (see the module doc); ``url`` is the CSMS's base URL (``wss://HOST:PORT/ocpp``). Returns them all."""
    ids = sorted(set(charger_ids))
    unknown = sorted(set(external) - set(ids))
    if unknown:
        raise ValueError(f"external charge points {unknown} are not chargers of the site (0..{ids[-1]})")
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    for stale in folder.glob("*.json"):
        stale.unlink()
    credentials = {
        charger: ChargePointCredentials(
            charger,
            charge_point_id(charger, prefix=prefix),
            "".join(secrets.choice(PASSWORD_ALPHABET) for _ in range(PASSWORD_LENGTH)),
        )
        for charger in ids
    }
    registry = []
    for charger, cred in credentials.items():
        salt = secrets.token_hex(8)
        entry = RegistryEntry(charger, cred.charge_point_id, salt, _digest(salt, cred.password), charger in external)
        registry.append(asdict(entry))
    _write_private(folder / "registry.json", registry)
    # One idToken per port (external ones too, for bench hardware): the emulated site presents its own.
    issued_at = datetime.now(UTC).isoformat(timespec="seconds")
    write_tokens(folder / "id_tokens.json", {token_for(c): TokenEntry("ISO14443", "Accepted", issued_at) for c in ids})
    _write_private(folder / "site.json", [asdict(c) for k, c in credentials.items() if k not in external])
    for charger in external:
        cred = credentials[charger]
        card = {
            "charge_point_id": cred.charge_point_id,
            "url": f"{url.rstrip('/')}/{cred.charge_point_id}",
            "username": cred.charge_point_id,
            "password": cred.password,
            "ca_file": str(ca_file.resolve()) if ca_file is not None else None,
        }
        _write_private(folder / f"{charger}.json", card)
    return credentials


def load_registry(path: Path) -> dict[str, RegistryEntry]:
    """The CSMS's registry by charge point id; `ValueError` names what is wrong with the file."""
    try:
        rows = json.loads(path.read_text())
        entries = [RegistryEntry(**row) for row in rows]
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: not a charge point registry ({exc})") from None
    return {entry.charge_point_id: entry for entry in entries}


def load_site(path: Path) -> list[ChargePointCredentials]:
    """The emulated site's credentials, by charger."""
    try:
        return [ChargePointCredentials(**row) for row in json.loads(path.read_text())]
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}: not a charge point credential store ({exc})") from None


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m services.charge_points --out DIR --chargers N [--external 3,7] [--url URL] [--ca CA]``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m services.charge_points", description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for registry.json, site.json, <id>.json")
    parser.add_argument("--chargers", type=int, required=True, help="chargers of the site (ids 0..N-1)")
    parser.add_argument("--external", default="", help="charger ids left to real charge points, e.g. 3,7")
    parser.add_argument("--url", default="wss://127.0.0.1:9000/ocpp", help="the CSMS's base URL")
    parser.add_argument("--ca", type=Path, default=None, help="the CA charge points trust for wss://")
    parser.add_argument(
        "--owner",
        default=None,
        help=f"UID[:GID] to own the folder and its files, e.g. {CONTAINER_USER} for the compose stack's containers "
        "(needs root or that user)",
    )
    args = parser.parse_args(argv)
    try:
        owner = parse_owner(args.owner) if args.owner is not None else None
    except ValueError as exc:
        parser.error(f"--owner: {exc}")
    external = [int(part) for part in args.external.split(",") if part.strip()]
    issued = issue(args.out, range(args.chargers), external=external, url=args.url, ca_file=args.ca)
    if owner is not None:
        give_to([args.out, *sorted(args.out.glob("*.json"))], owner)
    print(f"{len(issued)} charge points in {args.out} ({len(external)} external)")


if __name__ == "__main__":
    main()
