"""The VTN's OAuth2 clients and their tokens. A client is a business-logic client (``bl``: writes programs and events,
reads everything) or a VEN (``ven``: reads the programs and the events that target its grid connections, writes its
own reports and subscriptions). Secrets are issued by the CLI and kept as SHA-256 only, owner-only:

    python -m dso_feed.vtn.clients --file clients.json add --role ven --ven-name 8712345678906
"""

from __future__ import annotations

import hashlib
import json
import secrets
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import typer

from services.openadr.gac import gs1_check_digit_ok
from services.ownership import write_private

Role = Literal["bl", "ven"]
app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def digest(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


@dataclass(frozen=True)
class Client:
    client_id: str
    role: Role
    ven_name: str | None
    """A VEN client's VEN (the CPO's EAN13); None for a business-logic client."""


def add(path: Path, role: Role, *, ven_name: str | None = None) -> tuple[str, str]:
    """A new client in the file at ``path``: its id and secret (printed once; the file keeps the hash)."""
    if role not in ("bl", "ven"):
        raise ValueError(f"role {role!r}: bl or ven")
    if role == "ven" and (ven_name is None or not gs1_check_digit_ok(ven_name, 13)):
        raise ValueError("a VEN client needs --ven-name, the CPO's EAN13 (13 digits, GS1 check digit)")
    entries = json.loads(path.read_text()) if path.is_file() else {}
    client_id, secret = f"{role}-{secrets.token_hex(4)}", secrets.token_urlsafe(32)
    entries[client_id] = {"secret_sha256": digest(secret), "role": role, "ven_name": ven_name}
    write_private(path, json.dumps(entries, indent=1))
    return client_id, secret


class Clients:
    """The clients file (read again when it changes) and the tokens issued from it (in memory: a restarted VTN
    asks its clients to fetch new ones, as a token's expiry would)."""

    def __init__(self, path: Path, *, token_ttl_s: float = 3600.0) -> None:
        self.path, self.token_ttl_s = path, token_ttl_s
        self._tokens: dict[str, tuple[Client, float]] = {}
        self._read_at: float | None = None
        self._entries: dict[str, dict[str, str | None]] = {}

    def _entries_now(self) -> dict[str, dict[str, str | None]]:
        changed = self.path.stat().st_mtime
        if changed != self._read_at:
            self._entries, self._read_at = json.loads(self.path.read_text()), changed
        return self._entries

    def token_for(self, client_id: str, secret: str) -> str | None:
        """A bearer token for a client whose secret is right (None otherwise)."""
        entry = self._entries_now().get(client_id)
        if entry is None or not secrets.compare_digest(str(entry["secret_sha256"]), digest(secret)):
            return None
        token = secrets.token_urlsafe(32)
        client = Client(client_id, "ven" if entry["role"] == "ven" else "bl", entry.get("ven_name"))
        self._tokens[digest(token)] = (client, time.monotonic() + self.token_ttl_s)
        return token

    def client_of(self, token: str) -> Client | None:
        """Whose token this is, while it has not expired and its client is still in the file."""
        found = self._tokens.get(digest(token))
        if found is None or time.monotonic() >= found[1] or found[0].client_id not in self._entries_now():
            return None
        return found[0]


@app.command("add")
def add_command(
    file: Annotated[Path, typer.Option("--file", help="the VTN's clients file (VTN_CLIENTS)")],
    role: Annotated[str, typer.Option(help="bl (business logic) or ven")],
    ven_name: Annotated[str | None, typer.Option(help="a VEN client's VEN name: the CPO's EAN13")] = None,
) -> None:
    """Add a client and print its id and secret (once: the file keeps only the secret's hash)."""
    if role not in ("bl", "ven"):
        raise typer.BadParameter(f"role {role!r}: bl or ven", param_hint="--role")
    try:
        client_id, secret = add(file, "ven" if role == "ven" else "bl", ven_name=ven_name)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None
    print(json.dumps({"client_id": client_id, "client_secret": secret}))


if __name__ == "__main__":
    app()
