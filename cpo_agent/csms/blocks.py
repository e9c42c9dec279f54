"""The functional blocks of one site's CSMS over their shared state, wired once: what the version handlers and
the connections are handed (`Gateway` adds the connections and is what the service holds)."""

from __future__ import annotations

from services.id_tokens import IdTokenList

from .authorization import Authorization
from .provisioning import Provisioning
from .site import SiteState
from .smart_charging import SmartCharging
from .state import TransactionNumbers
from .telemetry import Telemetry
from .transactions import Transactions


class Blocks:
    def __init__(
        self,
        state: SiteState,
        *,
        id_tokens: IdTokenList | None = None,
        heartbeat_interval_s: int = 300,
        profile_timeout_s: float = 2.0,
        ocpp16_discharge: bool = False,
        transaction_numbers: TransactionNumbers | None = None,
    ) -> None:
        self.state = state
        self.ocpp16_discharge = ocpp16_discharge
        """Send 1.6 stations negative limits (a vendor convention, not OCPP's): off unless configured."""
        self.provisioning = Provisioning(state, heartbeat_interval_s=heartbeat_interval_s)
        self.authorization = Authorization(state, id_tokens)
        self.transactions = Transactions(state, self.authorization, transaction_numbers)
        self.smart_charging = SmartCharging(state, self.provisioning, profile_timeout_s=profile_timeout_s)
        self.telemetry_block = Telemetry(state, self.provisioning)


__all__ = ["Blocks"]
