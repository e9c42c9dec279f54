"""Who may read what of the agent's API: bearer tokens with roles, issued by a CLI and kept hashed.

    python -m cpo_agent.service.auth --file <out>/api_tokens.json issue --role operator [--name NAME] [--days 30]
    python -m cpo_agent.service.auth --file FILE revoke NAME
    python -m cpo_agent.service.auth --file FILE list

``issue`` prints the token once; the file holds only its SHA-256 (a token is 32 random bytes: a salt adds
nothing), its role, name and expiry, owner-only (0600), and the running agent reads it again when it changes.
A request sends ``Authorization: Bearer <token>``; the dashboard logs in once and keeps the token in an HttpOnly
cookie. Roles (`ROLES`):

- ``operator``: everything, the sessions with their idTokens included;
- ``dso``: aggregates, decisions, voltages, the DSO feed, setpoints; no session, charge point or idToken;
- ``viewer``: the status, the fleet overview, the dashboard.

``/health`` stays open (it says ok or degraded and why, nothing else); ``/metrics`` is open to clients on loopback
(a scraper or a probe on the host carries no token) and needs a token of any role from anywhere else.
"""

from __future__ import annotations

import hashlib
import ipaddress
import json
import secrets
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any, Literal

import typer
from fastapi import Depends, HTTPException, Request

from services.ownership import give_to, parse_owner, write_private

Role = Literal["operator", "dso", "viewer"]
ROLES: tuple[Role, ...] = ("operator", "dso", "viewer")
COOKIE = "v2g_api_token"
"""The dashboard's cookie (HttpOnly, SameSite=Strict) holding the token it logged in with."""
app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8", "replace")).hexdigest()


@dataclass(frozen=True)
class Grant:
    """What a token stands for."""

    role: Role
    name: str
    expires_at: datetime | None


class TokenFile:
    """The hashed tokens of one file, read again whenever it changes (a revocation takes effect at once); a
    broken or missing file grants nothing."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._stamp: tuple[int, int] | None = None
        self._grants: dict[str, Grant] = {}

    def grant(self, token: str, *, now: datetime | None = None) -> Grant | None:
        """The token's grant, None when unknown, revoked or expired."""
        self._reload()
        found = self._grants.get(digest(token))
        moment = now or datetime.now(UTC)
        if found is None or (found.expires_at is not None and found.expires_at <= moment):
            return None
        return found

    def _reload(self) -> None:
        try:
            stat = self.path.stat()
        except OSError:
            self._grants, self._stamp = {}, None
            return
        stamp = (stat.st_mtime_ns, stat.st_size)
        if stamp == self._stamp:
            return
        try:
            entries = json.loads(self.path.read_text())["tokens"]
            self._grants = {
                key: Grant(role=e["role"], name=e["name"],
                           expires_at=datetime.fromisoformat(e["expires_at"]) if e.get("expires_at") else None)
                for key, e in entries.items() if e["role"] in ROLES
            }  # fmt: skip
        except (OSError, ValueError, KeyError, TypeError):
            return  # an editor mid-save: the last good read stands
        self._stamp = stamp


def read_entries(path: Path) -> dict[str, dict[str, Any]]:
    if not path.exists():
        return {}
    entries: dict[str, dict[str, Any]] = json.loads(path.read_text())["tokens"]
    return entries


def write_entries(path: Path, entries: dict[str, dict[str, Any]]) -> None:
    """Write the file owner-only and in place (`services.ownership.write_private`: compose bind-mounts this one
    file, so a revocation must land in the same inode; a half-written read keeps the last good one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    write_private(path, json.dumps({"tokens": entries}, indent=2) + "\n")


def issue(path: Path, role: Role, *, name: str | None = None, days: float | None = None) -> str:
    """A new token of ``role`` (returned once, stored hashed); ``days``: its lifetime (None: until revoked)."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    token = secrets.token_urlsafe(32)
    entries = read_entries(path)
    label = name or f"{role}-{len(entries) + 1}"
    if any(e["name"] == label for e in entries.values()):
        raise ValueError(f"a token named {label!r} exists; revoke it or pick another --name")
    expires = None if days is None else (datetime.now(UTC) + timedelta(days=days)).isoformat()
    entries[digest(token)] = {"role": role, "name": label, "expires_at": expires,
                              "issued_at": datetime.now(UTC).isoformat()}  # fmt: skip
    write_entries(path, entries)
    return token


def revoke(path: Path, name: str) -> bool:
    """Remove the token named ``name``; whether there was one."""
    entries = read_entries(path)
    kept = {key: e for key, e in entries.items() if e["name"] != name}
    write_entries(path, kept)
    return len(kept) < len(entries)


class Access:
    """The API's guard: the token file, or (tests of the routes alone) none (`Access.open`)."""

    def __init__(self, tokens: TokenFile | None) -> None:
        self.tokens = tokens

    @classmethod
    def open(cls) -> Access:
        """Every request is an operator: only for a test that exercises routes in-process."""
        return cls(None)

    def grant_of(self, request: Request) -> Grant | None:
        if self.tokens is None:
            return Grant("operator", "open (tests)", None)
        header = request.headers.get("authorization", "")
        scheme, _, token = header.partition(" ")
        if scheme.lower() != "bearer" or not token:
            token = request.cookies.get(COOKIE, "")
        return self.tokens.grant(token.strip()) if token else None


def require(*roles: Role) -> Callable[[Request], Grant]:
    """A dependency: 401 without a valid token (missing, unknown, revoked or expired), 403 for another role."""

    def check(request: Request) -> Grant:
        access: Access = request.app.state.access
        grant = access.grant_of(request)
        if grant is None:
            raise HTTPException(status_code=401, detail="a valid bearer token is needed (python -m "
                                "cpo_agent.service.auth issue)", headers={"WWW-Authenticate": "Bearer"})  # fmt: skip
        if grant.role not in roles:
            raise HTTPException(status_code=403, detail=f"the {grant.role} role may not read this")
        return grant

    return check


def require_beyond_loopback(*roles: Role) -> Callable[[Request], Grant | None]:
    """A dependency: open to a client on loopback (a scraper or probe on the host), `require` for any other."""
    guarded = require(*roles)

    def check(request: Request) -> Grant | None:
        client = request.client.host if request.client is not None else ""
        try:
            if ipaddress.ip_address(client).is_loopback:
                return None
        except ValueError:
            pass  # not an address (a test client): as any other
        return guarded(request)

    return check


OPERATOR = Depends(require("operator"))
DSO = Depends(require("operator", "dso"))
VIEWER = Depends(require("operator", "dso", "viewer"))
SCRAPER = Depends(require_beyond_loopback("operator", "dso", "viewer"))
"""/metrics: open on loopback, any role's token from elsewhere (Prometheus of the compose stack sends a viewer's)."""

FileOption = Annotated[Path, typer.Option("--file", help="the token file (the agent's CPO_AGENT_API_TOKENS)")]


@app.command("issue")
def issue_command(
    file: FileOption,
    role: Annotated[str, typer.Option(help="operator, dso or viewer")],
    name: Annotated[str | None, typer.Option(help="a name to revoke it by (default: <role>-<n>)")] = None,
    days: Annotated[float | None, typer.Option(help="lifetime in days (default: until revoked)")] = None,
    owner: Annotated[str | None, typer.Option(help="UID[:GID] to own the file (a container's user)")] = None,
) -> None:
    """Issue a token and print it (once: the file keeps only its hash)."""
    try:
        to = parse_owner(owner) if owner is not None else None
        print(issue(file, role, name=name, days=days))  # type: ignore[arg-type]  # checked against ROLES
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None
    if to is not None:
        give_to([file], to)


@app.command("revoke")
def revoke_command(file: FileOption, name: Annotated[str, typer.Argument(help="the token's name")]) -> None:
    """Revoke a token by its name (the running agent stops taking it at once)."""
    if not revoke(file, name):
        print(f"no token named {name!r}", file=sys.stderr)
        raise typer.Exit(1)


@app.command("list")
def list_command(file: FileOption) -> None:
    """Every token's name, role and expiry (never the token)."""
    for entry in read_entries(file).values():
        print(f"{entry['name']}\t{entry['role']}\t{entry.get('expires_at') or 'no expiry'}")


__all__ = ["COOKIE", "DSO", "OPERATOR", "ROLES", "VIEWER", "Access", "Grant", "TokenFile", "issue", "require", "revoke"]

if __name__ == "__main__":
    app()
