"""Every zenoh key expression of the stack, in one place."""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

CONTROL_MESSAGE_BYTES = 4096
"""Largest clock or other control message a receiver accepts [bytes] (they are about 200)."""


def payload_limit_bytes(n_buses: int, n_chargers: int) -> int:
    """Largest step message a receiver accepts for a feeder and fleet size [bytes]: about four times the largest
    legitimate one (fleet telemetry, 40 bytes of arrays and two id lists per charger; a feed step 24 per bus)."""
    return 16384 + 256 * (n_buses + n_chargers)


def forecast_limit_bytes(n_buses: int, horizon_steps: int = 96) -> int:
    """Largest forecast message a receiver accepts [bytes]: twice the largest legitimate one (three bus arrays
    and two price arrays of ``horizon_steps`` rows, 8 bytes a value, plus the header)."""
    return 4096 + 2 * 8 * horizon_steps * (3 * n_buses + 2)


class ChargersVia(StrEnum):
    """How the agent's setpoints reach the chargers: one choice for the whole stack, made at start."""

    ZENOH = "zenoh"
    """Straight to the simulator's chargers, as zenoh setpoints."""
    OCPP = "ocpp"
    """Through the CSMS gateway, as OCPP charging profiles, to one charge point per charger."""

    @property
    def steering_service(self) -> str:
        """The service that subscribes to the agent's setpoints: the CSMS gateway, or the simulator itself."""
        return "csms" if self is ChargersVia.OCPP else "simulator"


@dataclass(frozen=True)
class Keys:
    """Key expressions of one feeder (the DSO's) and one charging site (the CPO's)."""

    feeder: str
    site: str

    @property
    def topology(self) -> str:
        """Published once by the DSO feed at start and answered by query for late joiners."""
        return f"dso/{self.feeder}/topology"

    @property
    def forecast(self) -> str:
        """The DSO's rolling forecast of the next steps' loads, PV and prices (only the DSO feed may put it)."""
        return f"dso/{self.feeder}/forecast"

    @property
    def feed_step(self) -> str:
        """Bus loads, PV and prices of one step."""
        return f"dso/{self.feeder}/step"

    @property
    def clock(self) -> str:
        """The simulated clock: the physical world announces each step before it happens."""
        return f"sim/{self.site}/clock"

    @property
    def fleet(self) -> str:
        """EV arrivals, departures and charger/battery telemetry of one step."""
        return f"sim/{self.site}/evs"

    @property
    def voltages(self) -> str:
        """Measured bus voltages after a step's setpoints were applied."""
        return f"sim/{self.site}/voltages"

    @property
    def setpoints(self) -> str:
        """Per-charger power setpoints in kW for one step."""
        return f"cpo/{self.site}/setpoints"

    @property
    def csms_fleet(self) -> str:
        """The fleet telemetry as the CSMS gateway builds it from what the charge points report over OCPP."""
        return f"cpo/{self.site}/csms/evs"

    @property
    def csms_metered(self) -> str:
        """The power each charge point last reported over OCPP (the grid simulator takes the external ones)."""
        return f"cpo/{self.site}/csms/metered"

    def fleet_of(self, chargers_via: ChargersVia) -> str:
        """Where the fleet telemetry comes from: the simulator's chargers (zenoh) or the CSMS gateway (ocpp)."""
        return self.csms_fleet if chargers_via is ChargersVia.OCPP else self.fleet

    def alive(self, service: str) -> str:
        """Liveliness token of a running service."""
        return f"alive/{self.site}/{service}"


def alive_at_every_site(service: str) -> str:
    """The liveliness tokens of one service at every site (`Keys.alive` of each): one query for many sites."""
    return f"alive/*/{service}"
