"""One decider per site, on the agent's side: the leases (`services.records.leases`) of the sites this agent
decides, renewed on a thread of their own, and the sites it stands by for, taken over when their lease has not been
renewed for its ttl (a frozen or cut-off decider) or at once when their decider's liveliness token is gone (a
killed one). A decider that finds its lease taken stands by and withdraws its token; its setpoints carry the old
epoch, which the CSMS and the simulator refuse (`services.fencing`)."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from services.records.leases import Lease, Leases

from .controller import Controller

log = logging.getLogger("cpo_agent")

RENEWALS_PER_TTL = 3
"""The holder renews (and a standby reads) this many times per ttl: two renewals may be lost to a slow database
before a standby takes the site."""


@dataclass
class Watched:
    """A site this agent stands by for: its lease as last read and when (monotonic) it was seen to change."""

    seen: Lease | None
    since_s: float


class Leadership:
    """The sites' leases of one agent process."""

    def __init__(
        self, leases: Leases, controllers: Sequence[Controller], *, on_change: Callable[[Controller, bool], None]
    ) -> None:
        self.leases = leases
        self.controllers = {c.keys.site: c for c in controllers}
        self.on_change = on_change
        """Called with (controller, deciding) after this agent takes a site over or stands by (the token)."""
        self.held: dict[str, Lease] = {}
        self.watched: dict[str, Watched] = {}
        self.unleased: set[str] = set()
        """Sites decided without a lease (epoch 0) until the database answers."""
        self._lock = threading.Lock()
        self._failing = False

    @property
    def period_s(self) -> float:
        return self.leases.ttl_s / RENEWALS_PER_TTL

    def start(self, *, standby: bool) -> bool:
        """At start: claim each site that has no lease yet or whose lease is this holder's own (a restart: the
        epoch moves on, fencing whatever the previous process may still send); stand by for the others. False:
        the database cannot be read, nothing decided here (the caller falls back to the liveliness tokens, and
        `decide_unleased` the sites it decides)."""
        now = time.monotonic()
        try:
            rows = self.leases.read(self.controllers)
        except Exception as error:
            log.error("decider leases unreadable (%s): liveliness tokens decide until the database answers", error)
            return False
        with self._lock:
            for site, controller in self.controllers.items():
                row = rows.get(site)
                lease = None
                if not standby and (row is None or row.holder == self.leases.holder):
                    lease = self._claim(site, row)
                if lease is None:
                    controller.active = False
                    self.watched[site] = Watched(row, now)
                    log.warning("site %s: standby (another agent holds its lease)", site)
                else:
                    self._decide(controller, lease, takeover=False)
        return True

    def decide_unleased(self, site: str) -> None:
        """``site`` is decided without a lease (the database was away at start): its lease is claimed as soon as
        the database answers, or the site given up if another agent holds it by then."""
        with self._lock:
            self.unleased.add(site)

    def run(self, stop: threading.Event) -> None:
        """Renew and watch until ``stop``; release the held sites at a clean stop."""
        while not stop.wait(self.period_s):
            self.poll()
        with self._lock:
            held = list(self.held.values())
        try:
            self.leases.release(held)
        except Exception as error:
            log.warning("decider leases not released (%s): a standby takes over at their ttl", error)

    def poll(self) -> None:
        """One round: renew what is held (a lease lost: stand by), take over a watched site whose lease expired."""
        try:
            with self._lock:
                self._adopt(time.monotonic())
                self._renew()
                self._watch(time.monotonic())
        except Exception as error:  # the database away: no one can take a site over meanwhile, so nothing changes
            if not self._failing:
                log.error("decider leases: %s; the sites held are still decided", type(error).__name__)
            self._failing = True
            return
        if self._failing:
            log.warning("decider leases: the records database answers again")
        self._failing = False

    def holder_gone(self, site: str) -> bool:
        """The site's decider's liveliness token is gone (killed): claim its lease now. True if this agent decides
        it now."""
        with self._lock:
            if site in self.held:
                return True
            controller = self.controllers[site]
            try:
                row = self.leases.read([site]).get(site)
                lease = self._claim(site, row)
            except Exception as error:  # as without records: the token decides, the lease follows when it can
                log.error("site %s: its decider is gone, its lease unreachable (%s): taken over unleased", site, error)
                self.watched.pop(site, None)
                self.unleased.add(site)
                controller.take_over(0)
                self.on_change(controller, True)
                return True
            if lease is None:
                return False
            self._decide(controller, lease, takeover=True)
            return True

    # -- under the lock ---------------------------------------------------------------------------------------
    def _claim(self, site: str, row: Lease | None) -> Lease | None:
        lease = self.leases.claim(site, row)
        if lease is None:
            log.info("site %s: another agent claimed its lease first", site)
        return lease

    def _decide(self, controller: Controller, lease: Lease, *, takeover: bool) -> None:
        site = controller.keys.site
        self.held[site] = lease
        self.watched.pop(site, None)
        if takeover:
            controller.take_over(lease.epoch)
            log.warning("site %s: taken over (lease epoch %d)", site, lease.epoch)
        else:
            controller.decider_epoch = lease.epoch
            controller.active = True
        self.on_change(controller, True)

    def _adopt(self, now: float) -> None:
        if not self.unleased:
            return
        rows = self.leases.read(self.unleased)
        for site in sorted(self.unleased):
            row = rows.get(site)
            lease = self._claim(site, row) if row is None or row.holder == self.leases.holder else None
            self.unleased.discard(site)
            if lease is not None:
                self._decide(self.controllers[site], lease, takeover=False)
                continue
            self.watched[site] = Watched(row, now)  # a row changed since is seen so at the next poll
            self.controllers[site].step_down()
            self.on_change(self.controllers[site], False)
            log.warning("site %s: another agent holds its lease; standing by", site)

    def _renew(self) -> None:
        if not self.held:
            return
        now = time.monotonic()
        for site, lease in self.leases.renew(self.held.values()).items():
            if lease is not None:
                self.held[site] = lease
                continue
            del self.held[site]
            self.watched[site] = Watched(None, now)
            controller = self.controllers[site]
            controller.step_down()
            self.on_change(controller, False)
            log.warning("site %s: its lease was taken by another agent; standing by", site)

    def _watch(self, now: float) -> None:
        if not self.watched:
            return
        rows = self.leases.read(self.watched)
        for site, watched in list(self.watched.items()):
            row = rows.get(site)
            if row != watched.seen:
                self.watched[site] = Watched(row, now)
                continue
            ttl_s = row.ttl_s if row is not None else self.leases.ttl_s
            if now - watched.since_s >= ttl_s:
                lease = self._claim(site, row)
                if lease is not None:
                    self._decide(self.controllers[site], lease, takeover=True)


__all__ = ["RENEWALS_PER_TTL", "Leadership", "Watched"]
