"""Authorization: who may charge. An idToken is Accepted, Blocked or Invalid by the allow-list
(`services.id_tokens`); without a list every token is Invalid (no energy without one). OCPP 2.x block C, 1.6
Authorize."""

from __future__ import annotations

import hashlib

from services.id_tokens import IdTokenList

from .site import SiteState
from .state import Port


class Authorization:
    def __init__(self, state: SiteState, id_tokens: IdTokenList | None) -> None:
        self.state = state
        self.id_tokens = id_tokens
        """The allow-list of idTokens; None: none configured, every token Invalid."""

    def authorize(self, port: Port, token: str) -> str:
        """Accepted, Blocked or Invalid, counted per charge point and status."""
        status = self.id_tokens.status(token) if self.id_tokens is not None else "Invalid"
        self.state.counts.authorizations[(port.cp_id, status)] += 1
        if status != "Accepted":  # logged as a pseudonym: an idToken is personal data
            self.state.refusals.warning((port.cp_id, f"token_{status}"), "%s: idToken #%s is %s", port.cp_id,
                                        pseudonym(token), status)  # fmt: skip
        return status


def pseudonym(token: str) -> str:
    """A short, stable stand-in for an idToken in logs (the same token, the same 8 hex digits)."""
    return hashlib.sha256(token.encode("utf-8", "replace")).hexdigest()[:8]


__all__ = ["Authorization"]
