"""The state every functional block of the CSMS shares for one site: its ports, counters, clock, records and the
site's EV and rating (what `Gateway` is built around)."""

from __future__ import annotations

import logging

import numpy as np

from services.charge_points import RegistryEntry
from services.ocpp.plausibility import Plausibility
from simulator.physics.fleet import EVParameters

from .ledger import Ledger
from .limits import LogLimiter
from .state import Counts, Port, SimulatedClock

log = logging.getLogger("csms")


class SiteState:
    """One site as the CSMS sees it: one `Port` per registered charger, whatever is connected."""

    def __init__(
        self,
        registry: dict[str, RegistryEntry],
        *,
        site: str,
        charger_bus: np.ndarray,
        ev: EVParameters,
        clock: SimulatedClock,
        rating_kw: float | None = None,
        ledger: Ledger | None = None,
    ) -> None:
        self.site, self.ev, self.clock = site, ev, clock
        """``ev``: the site's EVs (the scenario's): what a session that states nothing is."""
        self.ledger = ledger or Ledger()
        """Where the facts go (`cpo_agent.csms.ledger`; records off: nowhere)."""
        self.rating_kw = rating_kw if rating_kw is not None else max(ev.max_charge_kw, ev.max_discharge_kw)
        """The EVSE's rating [kW]: reported power beyond it + 10 % is refused."""
        self.plausibility = Plausibility(rating_kw=self.rating_kw)
        self.refusals = LogLimiter(log)
        """One log line per charge point and reason every 10 s."""
        self.counts = Counts()
        self.charger_bus = charger_bus
        self.charger_ids = np.arange(charger_bus.size)
        self.ports: dict[int, Port] = {}
        for entry in registry.values():
            if not 0 <= entry.charger_id < charger_bus.size:
                raise ValueError(f"{entry.charge_point_id}: charger {entry.charger_id} is not one of the site's")
            self.ports[entry.charger_id] = Port(entry, int(charger_bus[entry.charger_id]))
        self.by_id = {port.cp_id: port for port in self.ports.values()}


__all__ = ["SiteState"]
