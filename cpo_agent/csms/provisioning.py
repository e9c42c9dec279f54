"""Provisioning: a charge point boots, reports its status and its EVSE's rating, and keeps its own clock, which
the CSMS follows so that profiles are active on arrival (OCPP 2.x functional block B, 1.6 Core)."""

from __future__ import annotations

import math
import time
from datetime import datetime, timedelta
from typing import Any

from ocpp.exceptions import OCPPError
from websockets.exceptions import ConnectionClosed

from services.clock import ocpp_timestamp

from .site import SiteState
from .state import Connection, Port


class Provisioning:
    def __init__(self, state: SiteState, *, heartbeat_interval_s: int = 300) -> None:
        self.state, self.heartbeat_interval_s = state, heartbeat_interval_s

    def boot(self, port: Port) -> dict[str, Any]:
        """A BootNotification accepted, in any version: the answer's fields. The station sets its clock from
        ``current_time``, so that is its clock from now on (`saw_clock`)."""
        port.booted = True
        now = self.state.clock.now()
        self.saw_clock(port, now)
        self.state.ledger.boot(port, now)
        return {"current_time": ocpp_timestamp(now), "interval": self.heartbeat_interval_s, "status": "Accepted"}

    def status(self, port: Port, connector_status: str, timestamp: datetime | None) -> None:
        port.connector_status = connector_status
        if timestamp is not None:
            self.saw_clock(port, timestamp)

    async def read_rating(self, port: Port, connection: Connection) -> None:
        """Ask a station with a device model for its EVSE's power rating (``EVSE.Power``, MaxSet, W) and keep it
        when plausible (0 to the site's rating); a station that does not answer, or answers something else,
        keeps the site's rating (counted: ``rating_unknown``)."""
        query = connection.dialect.rating_query()
        if query is None:
            return
        try:
            answer = await connection.call(query, suppress=False)
            result = answer.get_variable_result[0]
            watts = float(result["attribute_value"]) if result.get("attribute_status") == "Accepted" else None
        except (OCPPError, TimeoutError, ConnectionClosed, TypeError, KeyError, IndexError, ValueError):
            watts = None
        if watts is not None and math.isfinite(watts) and 0 < watts <= self.state.rating_kw * 1000.0 + 1e-6:
            port.rating_kw = watts / 1000.0
            self.state.counts.requests[(port.cp_id, "GetVariables", "rating")] += 1
        else:
            self.state.counts.requests[(port.cp_id, "GetVariables", "rating_unknown")] += 1

    def port_rating_kw(self, port: Port) -> float:
        """The EVSE's rating: the station's own, else the site's."""
        return port.rating_kw if port.rating_kw is not None else self.state.rating_kw

    def saw_clock(self, port: Port, stamp: datetime) -> None:
        """A timestamp in the charge point's own clock (or one it was told to set at boot), arrived now."""
        port.station_clock = (stamp, time.monotonic())

    def saw_stamps(self, port: Port, stamps: tuple[datetime, ...]) -> None:
        """The latest timestamp of a meter value report is the station's clock too (1.6 reports only these
        while a transaction runs)."""
        if stamps:
            self.saw_clock(port, max(stamps))

    def station_now(self, port: Port) -> datetime:
        """The charge point's clock now: its latest timestamp advanced by the wall time since it arrived (the
        CSMS's clock for one that has sent none)."""
        if port.station_clock is None:
            return self.state.clock.now()
        stamp, at = port.station_clock
        try:
            return stamp + timedelta(seconds=time.monotonic() - at)
        except OverflowError:  # a stamp at the calendar's end (form only is checked before the CSMS knows the time)
            return datetime.max.replace(tzinfo=stamp.tzinfo)


__all__ = ["Provisioning"]
