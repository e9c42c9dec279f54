"""Where and how the agent's API listens: TLS beyond loopback (the run's own certificate by default; plain HTTP
there only in insecure mode, said loudly) and its guard (the token file; none only in insecure mode)."""

from __future__ import annotations

import ipaddress
import logging
from pathlib import Path

from services.certs import API_SERVER

from .auth import Access, TokenFile
from .config import AgentSettings

log = logging.getLogger("cpo_agent")


class PlainBeyondLoopback(ValueError):
    """The API would listen beyond loopback over plain HTTP (its tokens and idTokens readable on the wire)."""


def loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def api_tls(settings: AgentSettings) -> tuple[Path, Path] | None:
    """The API's certificate and key: as configured; beyond loopback by default the run's own (the cpo_agent_https
    certificate of CPO_AGENT_CERTS, under the deployment CA); None: plain HTTP (loopback, or insecure and loud).
    `PlainBeyondLoopback` otherwise."""
    cert, key = settings.http_tls_cert, settings.http_tls_key
    if (cert is None) != (key is None):
        raise PlainBeyondLoopback("set both CPO_AGENT_HTTP_TLS_CERT and CPO_AGENT_HTTP_TLS_KEY, or neither")
    if cert is not None and key is not None:
        return cert, key
    if loopback(settings.http_host):
        return None
    if settings.certs is not None and (settings.certs / f"{API_SERVER}.pem").is_file():
        return settings.certs / f"{API_SERVER}.pem", settings.certs / f"{API_SERVER}.key"
    if settings.insecure:
        log.warning("INSECURE MODE: the API listens on %s beyond loopback over plain HTTP", settings.http_host)
        return None
    raise PlainBeyondLoopback(
        f"CPO_AGENT_HTTP_HOST={settings.http_host} is beyond loopback: the API listens there over TLS only. Issue its "
        f"certificate (python -m services.certs --out CERTS --identity {API_SERVER}) into CPO_AGENT_CERTS, or set "
        "CPO_AGENT_HTTP_TLS_CERT and CPO_AGENT_HTTP_TLS_KEY, or listen on 127.0.0.1"
    )


def api_access(settings: AgentSettings) -> Access:
    """The API's guard: its token file; none only in insecure mode (every route open, and the log says so)."""
    if settings.api_tokens is not None:
        return Access(TokenFile(settings.api_tokens))
    if settings.insecure:
        log.warning("INSECURE MODE: the API has no login (CPO_AGENT_API_TOKENS unset): every route is open")
        return Access.open()
    raise FileNotFoundError(
        "no API token file: set CPO_AGENT_API_TOKENS (python -m cpo_agent.service.auth --file FILE issue --role "
        "operator writes one; the launcher writes <out>/api_tokens/tokens.json)"
    )


__all__ = ["PlainBeyondLoopback", "api_access", "api_tls", "loopback"]
