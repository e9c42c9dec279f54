"""The central system of one site: OCPP 1.6J, 2.0.1 and 2.1 charge points in, the site's fleet telemetry and
charging profiles out, as functional blocks over one typed state (CitrineOS's split):

- `cpo_agent.csms.state` / `cpo_agent.csms.site`: the ports, sessions, counters and clock the blocks share;
- `cpo_agent.csms.connection`: who may connect, rate limits, the boundary every frame passes;
- `cpo_agent.csms.handlers`: one handler class per OCPP version, reading payloads through the connection's dialect
  (`services.ocpp.dialects`) into version-neutral messages;
- `cpo_agent.csms.provisioning` (boot, status, the EVSE's rating, station clocks), `cpo_agent.csms.authorization`
  (idTokens), `cpo_agent.csms.transactions` (sessions), `cpo_agent.csms.smart_charging` (limits, profiles,
  steering), `cpo_agent.csms.telemetry` (what the agent observes).

One `Port` per charger holds what the CSMS knows of it, apart from any connection: the EV session stays when the
charge point disconnects and is steered again when it reconnects. Everything refused is counted in `Counts` and
logged. This class wires the blocks together and is what the CSMS's service and tests hold.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from websockets.asyncio.server import ServerConnection

from services.charge_points import RegistryEntry
from services.id_tokens import IdTokenList
from services.ocpp.dialects import SUBPROTOCOLS
from services.ocpp.plausibility import Plausibility
from services.schemas import Clock, FleetTelemetry, MeteredPower, Setpoints
from simulator.physics.fleet import EVParameters

from .blocks import Blocks
from .connection import RATE_LIMIT_BURST, RATE_LIMIT_FRAMES_PER_S, Connections
from .handlers import CsmsChargePoint
from .ledger import Ledger
from .site import SiteState
from .smart_charging import SteerReport
from .state import Counts, EVSession, Port, SimulatedClock, TransactionNumbers


class Gateway(Blocks):
    """The site as the CSMS sees it: one `Port` per registered charger, whatever is connected."""

    def __init__(
        self,
        registry: dict[str, RegistryEntry],
        *,
        site: str,
        charger_bus: np.ndarray,
        ev: EVParameters,
        clock: SimulatedClock,
        profile_timeout_s: float = 2.0,
        heartbeat_interval_s: int = 300,
        rate_limit_frames_per_s: float = RATE_LIMIT_FRAMES_PER_S,
        rate_limit_burst: int = RATE_LIMIT_BURST,
        rating_kw: float | None = None,
        id_tokens: IdTokenList | None = None,
        ocpp16_discharge: bool = False,
        ledger: Ledger | None = None,
        transaction_numbers: TransactionNumbers | None = None,
    ) -> None:
        state = SiteState(registry, site=site, charger_bus=charger_bus, ev=ev, clock=clock, rating_kw=rating_kw,
                          ledger=ledger)  # fmt: skip
        super().__init__(state, id_tokens=id_tokens, heartbeat_interval_s=heartbeat_interval_s,
                         profile_timeout_s=profile_timeout_s, ocpp16_discharge=ocpp16_discharge,
                         transaction_numbers=transaction_numbers)  # fmt: skip
        self.connections = Connections(self, rate_limit_frames_per_s=rate_limit_frames_per_s,
                                       rate_limit_burst=rate_limit_burst)  # fmt: skip

    # -- the shared state, as the service and the tests read it ----------------------------------------------------

    @property
    def site(self) -> str:
        return self.state.site

    @property
    def ev(self) -> EVParameters:
        return self.state.ev

    @property
    def clock(self) -> SimulatedClock:
        return self.state.clock

    @property
    def ledger(self) -> Ledger:
        return self.state.ledger

    @property
    def ports(self) -> dict[int, Port]:
        return self.state.ports

    @property
    def by_id(self) -> dict[str, Port]:
        return self.state.by_id

    @property
    def counts(self) -> Counts:
        return self.state.counts

    @property
    def rating_kw(self) -> float:
        return self.state.rating_kw

    @property
    def plausibility(self) -> Plausibility:
        return self.state.plausibility

    @property
    def last_clock(self) -> Clock | None:
        return self.smart_charging.last_clock

    @property
    def profile_timeout_s(self) -> float:
        return self.smart_charging.profile_timeout_s

    @profile_timeout_s.setter
    def profile_timeout_s(self, seconds: float) -> None:
        self.smart_charging.profile_timeout_s = seconds

    @property
    def id_tokens(self) -> IdTokenList | None:
        return self.authorization.id_tokens

    @id_tokens.setter
    def id_tokens(self, tokens: IdTokenList | None) -> None:
        self.authorization.id_tokens = tokens

    # -- connections -------------------------------------------------------------------------------------------

    def port_at(self, path: str) -> Port | None:
        return self.connections.port_at(path)

    def authenticate(self, path: str, authorization: str | None) -> tuple[Port | None, str]:
        return self.connections.authenticate(path, authorization)

    async def serve(self, port: Port, connection: ServerConnection) -> None:
        await self.connections.serve(port, connection)

    async def receive(self, handler: CsmsChargePoint, connection: ServerConnection, raw: str | bytes) -> None:
        await self.connections.receive(handler, connection, raw)

    def restore(self, rows: list[dict[str, Any]]) -> int:
        return self.transactions.restore(rows)

    # -- each step ---------------------------------------------------------------------------------------------

    def on_clock(self, clock: Clock) -> None:
        """A step begins: the CSMS's clock follows it, and the site's EVs are the simulator's scenario's (what a
        session that states nothing is, `Telemetry.fleet`)."""
        self.state.clock.on_clock(clock)
        self.smart_charging.on_clock(clock)
        if clock.ev is not None:
            self.state.ev = EVParameters(**clock.ev.model_dump())

    def telemetry(self, clock: Clock) -> FleetTelemetry:
        return self.telemetry_block.fleet(clock)

    def metered(self, clock: Clock) -> MeteredPower:
        return self.telemetry_block.metered(clock)

    def profile(self, port: Port, power_kw: float, *, step: int, seconds: int) -> dict[str, Any]:
        return self.smart_charging.profile(port, power_kw, step=step, seconds=seconds)

    async def steer(self, setpoints: Setpoints) -> SteerReport:
        return await self.smart_charging.steer(setpoints)


__all__ = ["SUBPROTOCOLS", "Counts", "EVSession", "Gateway", "Port", "SimulatedClock", "SteerReport",
           "TransactionNumbers"]  # fmt: skip
