"""Who may charge: the allow-list of idTokens (RFID cards, app tokens) the CSMS checks in Authorize and
TransactionEvent.

    python -m services.id_tokens --file DIR/id_tokens.json add TOKEN [--type ISO14443]
    python -m services.id_tokens --file DIR/id_tokens.json revoke TOKEN       # Blocked from now on
    python -m services.id_tokens --file DIR/id_tokens.json remove TOKEN       # unknown: Invalid
    python -m services.id_tokens --file DIR/id_tokens.json list

The file maps each token to its type and status (``Accepted`` or ``Blocked``), written readable by its owner
only. `IdTokenList` reads it again whenever it changed on disk, so a revocation takes effect at the next
Authorize or TransactionEvent, without restarting the CSMS. A token the list does not hold is ``Invalid``.
`services.charge_points.issue` writes one token per port (the emulated site presents them; an external charge
point's operator adds the cards of its own drivers).
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

from services.ownership import write_private

__all__ = ["IdTokenList", "Status", "TokenEntry", "main", "token_for", "write_tokens"]

Status = Literal["Accepted", "Blocked", "Invalid"]
TOKEN_TYPES = ("Central", "eMAID", "ISO14443", "ISO15693", "KeyCode", "Local", "MacAddress", "NoAuthorization")
"""OCPP 2.0.1's IdTokenEnumType."""
MAX_TOKEN_CHARS = 36
"""OCPP 2.0.1: an idToken is at most 36 characters."""


@dataclass(frozen=True)
class TokenEntry:
    """One token of the list."""

    type: str
    status: Literal["Accepted", "Blocked"]
    changed: str
    """When it was added or last changed (UTC, ISO 8601)."""


def token_for(charger_id: int) -> str:
    """The token `services.charge_points.issue` gives the EVs at a port (the emulated site presents it)."""
    return f"EV{charger_id:06d}"


def write_tokens(path: Path, tokens: dict[str, TokenEntry]) -> None:
    """Write the list, owner-readable only, in place (`services.ownership.write_private`)."""
    payload = {token: {"type": e.type, "status": e.status, "changed": e.changed} for token, e in sorted(tokens.items())}
    write_private(path, json.dumps({"id_tokens": payload}, indent=1) + "\n")


def read_tokens(path: Path) -> dict[str, TokenEntry]:
    """The list in a file; `ValueError` names what is wrong with it."""
    try:
        rows = json.loads(path.read_text())["id_tokens"]
        return {token: TokenEntry(**entry) for token, entry in rows.items()}
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{path}: not an idToken list ({exc})") from None


class IdTokenList:
    """The allow-list the CSMS checks, read again whenever its file changed."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._stamp: tuple[int, int] | None = None
        self._tokens: dict[str, TokenEntry] = {}
        self._reload()

    def _reload(self) -> None:
        info = self.path.stat()
        stamp = (info.st_mtime_ns, info.st_size)
        if stamp != self._stamp:
            self._tokens, self._stamp = read_tokens(self.path), stamp

    def status(self, token: str) -> Status:
        """Accepted, Blocked (revoked) or Invalid (unknown) for ``token``; a list that cannot be read now keeps
        the last one read (the CSMS must not open up, nor stop, because an editor is saving the file)."""
        with contextlib.suppress(OSError, ValueError):
            self._reload()
        entry = self._tokens.get(token)
        return entry.status if entry is not None else "Invalid"


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m services.id_tokens``: add, revoke, remove and list the allow-list's tokens."""
    parser = argparse.ArgumentParser(prog="python -m services.id_tokens", description=__doc__.split("\n")[0])
    parser.add_argument("--file", type=Path, required=True, help="the id_tokens.json the CSMS reads (CSMS_ID_TOKENS)")
    commands = parser.add_subparsers(dest="command", required=True)
    add = commands.add_parser("add", help="allow a token (again)")
    add.add_argument("token")
    add.add_argument("--type", default="ISO14443", choices=TOKEN_TYPES, help="OCPP idToken type")
    for name, text in (("revoke", "block a token from now on"), ("remove", "forget a token (then Invalid)")):
        commands.add_parser(name, help=text).add_argument("token")
    commands.add_parser("list", help="print every token with its type and status")
    args = parser.parse_args(argv)
    try:
        tokens = read_tokens(args.file) if args.file.exists() else {}
    except ValueError as exc:
        parser.error(str(exc))
    now = datetime.now(UTC).isoformat(timespec="seconds")
    if args.command == "list":
        for token, entry in sorted(tokens.items()):
            print(f"{token}\t{entry.type}\t{entry.status}\t{entry.changed}")
        return
    token = args.token
    if not 0 < len(token) <= MAX_TOKEN_CHARS:
        parser.error(f"a token has 1 to {MAX_TOKEN_CHARS} characters, got {len(token)}")
    if args.command == "add":
        tokens[token] = TokenEntry(args.type, "Accepted", now)
    elif token not in tokens:
        parser.error(f"{token} is not in {args.file}")
    elif args.command == "revoke":
        tokens[token] = TokenEntry(tokens[token].type, "Blocked", now)
    else:
        del tokens[token]
    write_tokens(args.file, tokens)
    print(f"{args.command} {token}: {len(tokens)} tokens in {args.file}")


if __name__ == "__main__":
    main()
