"""Authorization: who may charge. An idToken is Accepted, Blocked or Invalid by the allow-list
(`services.id_tokens`); without a list every token is Invalid (no energy without one). OCPP 2.x block C, 1.6
Authorize."""

from __future__ import annotations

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
        if status != "Accepted":
            self.state.refusals.warning((port.cp_id, f"token_{status}"), "%s: idToken %s is %s", port.cp_id,
                                        token, status)  # fmt: skip
        return status


__all__ = ["Authorization"]
