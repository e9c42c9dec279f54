"""The profiles the emulated site's charge points were sent: the latest per charger, and a condition to wait on
until every station with a transaction holds one for the step."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass
from datetime import datetime


@dataclass
class Received:
    """The latest profile a charge point was sent: watts (None when it rejected it), and whether its schedule was
    active in the station's clock when it arrived, during the step whose report set that clock (``step``)."""

    watts: float | None
    active: bool
    step: datetime


class ProfileInbox:
    """The latest profile of each of the site's charge points, with a condition to wait on. A station keeps the
    TxProfile it was sent until the next replaces it, and applies it only while its schedule is active in the
    station's own clock (the emulated stations' clock is the simulated one they report)."""

    def __init__(self) -> None:
        self.latest: dict[int, Received] = {}
        self.changed = asyncio.Condition()

    async def put(self, charger: int, received: Received) -> None:
        async with self.changed:
            self.latest[charger] = received
            self.changed.notify_all()


__all__ = ["ProfileInbox", "Received"]
