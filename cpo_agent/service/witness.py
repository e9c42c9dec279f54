"""What a standby agent saw its site's decider publish, so that a decider killed between publishing a step's
setpoints and recording them loses no row of the records.

The decider publishes first and records after (the records never delay the setpoints: the row's predicted
voltages cost a power flow, and the journal's thread commits it milliseconds later), so kill -9 in that window
took the step's row with it while the simulator had applied the step: 46 decision rows for 47 applied steps, once,
with two many-site stack tests sharing two cores. A standby now keeps the last `WITNESSED_STEPS` setpoints its
site's decider published, with the fleet telemetry and feed of their step; once it decides the site itself
(`Witness.recover`, on the main loop after its first setpoints went out) it journals those the records lack, with
the columns the gone decider would have written (its voltage prediction made here from the same inputs; the
measured voltages of such a step came while this agent stood by and stay empty).
"""

from __future__ import annotations

import logging
from collections import Counter, deque
from dataclasses import dataclass

import numpy as np

from services import codec
from services.fencing import DeciderFence
from services.records import Records
from services.schemas import FeedStep, FleetTelemetry, Setpoints
from services.zenoh_session import Received

from .controller import Controller
from .journal import Decided

log = logging.getLogger("cpo_agent")

WITNESSED_STEPS = 8
"""Setpoints kept per site: a takeover comes within a few steps of the kill (the stack tests allow 4 of 0.25 s)."""


@dataclass(frozen=True)
class Seen:
    """One step another agent decided for the site, with the inputs this agent had for that step."""

    setpoints: Setpoints
    fleet: FleetTelemetry
    feed: FeedStep | None
    """The feed of the step when it was decided on it (``normal``); None: an older one or none (no prediction)."""


class Witness:
    """One site's witnessed setpoints (`cpo_agent.service.sites.SiteFleet` routes the site's setpoints key here)."""

    def __init__(self, controller: Controller) -> None:
        self.controller = controller
        self.seen: deque[Seen] = deque(maxlen=WITNESSED_STEPS)
        self.recovered = 0
        """Decisions recorded here that the decider that made them had not recorded (another agent, or this one
    before a restart: `restore`)."""
        self.unmatched = 0
        """Witnessed setpoints whose step's fleet telemetry this agent did not hold (not recoverable)."""
        self.fence = DeciderFence()
        """As the simulator and the CSMS fence: a stale decider's setpoints (refused there) are not kept here."""

    def see(self, received: Received) -> None:
        """Keep another decider's setpoints (while this agent stands by and records; its own come back to it)."""
        c = self.controller
        if c.active or c.journal is None:
            return
        try:
            setpoints = codec.decode(received.payload, Setpoints)
            if setpoints.site != c.keys.site or len(setpoints.power_kw) != c.n_chargers:
                raise codec.MessageError("wrong_shape", f"setpoints for {setpoints.site}/{len(setpoints.power_kw)}")
            if not self.fence.admits(setpoints.decider):
                raise codec.MessageError("stale_decider", f"decider {setpoints.decider} after {self.fence.highest}")
        except codec.MessageError as exc:
            with c.lock:
                c.gate.rejected.setdefault(received.key, Counter())[exc.reason] += 1
            log.warning("rejected message on %s: %s", received.key, exc)
            return
        step = (setpoints.epoch, setpoints.step)
        with c.lock:
            fleet, feed = c.gate.last_fleet, c.gate.feeds.get(step)
        if (
            fleet is None
            or (fleet.epoch, fleet.step) != step
            or not np.array_equal(fleet.charger_ids, setpoints.charger_ids)
        ):
            self.unmatched += 1  # the decider's input did not reach this agent: its row cannot be made here
            return
        self.seen.append(Seen(setpoints, fleet, feed if setpoints.mode == "normal" else None))

    def restore(self, seen: list[Seen]) -> None:
        """Take back steps this agent itself published before it was restarted (`cpo_agent.service.spool`): the
        first `recover` once it decides the site records those the records lack."""
        self.seen.extend(seen)

    def recover(self, records: Records) -> int:
        """Once this agent decides the site: queue for the journal the witnessed decisions the records lack (the
        next `Controller.record` writes them); the number queued. A database that cannot be read: none, said."""
        c = self.controller
        if not self.seen or not c.active:
            return 0
        seen, first = list(self.seen), min(s.setpoints.time for s in self.seen)
        self.seen.clear()
        try:
            rows = records.decisions(since=first, site=c.keys.site)
        except Exception as error:
            log.error("site %s: the gone decider's last %d steps not checked (%s)", c.keys.site, len(seen), error)
            return 0
        recorded = {(row["epoch"], row["step"]) for row in rows}
        missing = [s for s in seen if (s.setpoints.epoch, s.setpoints.step) not in recorded]
        if not missing:
            return 0
        with c.lock:
            c.unrecorded.extend(Decided(s.setpoints, s.fleet, s.feed) for s in missing)
        self.recovered += len(missing)
        log.warning(
            "site %s: step(s) %s published by the gone decider (lease epoch %s) but not recorded: recorded from what "
            "this agent witnessed", c.keys.site, ", ".join(str(s.setpoints.step) for s in missing),
            ", ".join(sorted({str(s.setpoints.decider) for s in missing})),
        )  # fmt: skip
        return len(missing)


__all__ = ["WITNESSED_STEPS", "Seen", "Witness"]
