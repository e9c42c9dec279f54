"""One decider per site: a lease row per site in the system of record, with a fencing epoch.

No clock of one host is compared with another's (as Kubernetes' leader election does it): the holder bumps the
row's ``renewals``; a candidate takes the site over once it has seen the same (epoch, renewals) for the lease's
``ttl_s`` by its own monotonic clock, or at once when it knows the holder gone (its liveliness token). Either is one
conditional UPDATE on the (epoch, renewals) it saw, so of two candidates exactly one wins, and a new row is one
INSERT, so of two agents started at once exactly one holds the site. The epoch grows at every change of holder;
the agent stamps it on its setpoints and the CSMS and the simulator refuse any below the highest they have seen
(`services.fencing`): a leader that was frozen and wakes up cannot steer, and its next renewal tells it it lost.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import asdict, dataclass
from datetime import UTC, datetime

from sqlalchemy import Engine, RowMapping, insert, select, update
from sqlalchemy.exc import IntegrityError

from .schema import TABLES

LEASES = TABLES["decider_leases"]


@dataclass(frozen=True)
class Lease:
    """A site's lease as one read saw it."""

    site: str
    holder: str
    epoch: int
    """The fencing token: grows by one at every change of holder (a restarted holder of the same name too)."""
    renewals: int
    ttl_s: float
    """How long the holder may go without a renewal before a candidate takes the site."""


class Leases:
    """The lease rows of the sites one agent (``holder``, unique per agent process slot) decides or stands by for."""

    def __init__(self, engine: Engine, holder: str, ttl_s: float) -> None:
        if ttl_s <= 0:
            raise ValueError(f"a lease's ttl_s must be positive, not {ttl_s}")
        self.engine, self.holder, self.ttl_s = engine, holder, ttl_s

    def read(self, sites: Iterable[str]) -> dict[str, Lease]:
        """The rows of ``sites`` that exist."""
        wanted = list(sites)
        with self.engine.connect() as connection:
            rows = connection.execute(select(LEASES).where(LEASES.c.site.in_(wanted))).mappings().all()
        return {row["site"]: _lease(row) for row in rows}

    def claim(self, site: str, seen: Lease | None) -> Lease | None:
        """Take ``site``: a first row (``seen`` None), or the row ``seen`` if it is unchanged since (its holder
        stopped renewing, is gone, or is this holder restarted); None when another agent got there first."""
        now = datetime.now(UTC)
        if seen is None:
            first = Lease(site, self.holder, 1, 0, self.ttl_s)
            try:
                with self.engine.begin() as connection:
                    connection.execute(insert(LEASES).values(**asdict(first), renewed_at=now))
            except IntegrityError:  # a row appeared since the read: its writer holds the site
                return None
            return first
        taken = Lease(site, self.holder, seen.epoch + 1, 0, self.ttl_s)
        with self.engine.begin() as connection:
            changed = connection.execute(
                update(LEASES)
                .where(LEASES.c.site == site, LEASES.c.epoch == seen.epoch, LEASES.c.renewals == seen.renewals)
                .values(holder=self.holder, epoch=taken.epoch, renewals=0, ttl_s=self.ttl_s, renewed_at=now)
            ).rowcount
        return taken if changed == 1 else None

    def renew(self, held: Iterable[Lease]) -> dict[str, Lease | None]:
        """Renew every lease ``held`` in one transaction: each site's lease as renewed, or None where another
        holder has taken it (its epoch moved on)."""
        now = datetime.now(UTC)
        renewed: dict[str, Lease | None] = {}
        with self.engine.begin() as connection:
            for lease in held:
                changed = connection.execute(
                    update(LEASES)
                    .where(LEASES.c.site == lease.site, LEASES.c.holder == self.holder, LEASES.c.epoch == lease.epoch)
                    .values(renewals=LEASES.c.renewals + 1, renewed_at=now)
                ).rowcount
                renewed[lease.site] = (
                    Lease(lease.site, self.holder, lease.epoch, lease.renewals + 1, lease.ttl_s) if changed else None
                )
        return renewed

    def release(self, held: Iterable[Lease]) -> None:
        """Give the sites up at a clean stop: the row stays (its epoch too), seen by a candidate as expired."""
        with self.engine.begin() as connection:
            for lease in held:
                connection.execute(
                    update(LEASES)
                    .where(LEASES.c.site == lease.site, LEASES.c.holder == self.holder, LEASES.c.epoch == lease.epoch)
                    .values(ttl_s=0.0)
                )


def _lease(row: RowMapping) -> Lease:
    return Lease(row["site"], row["holder"], row["epoch"], row["renewals"], row["ttl_s"])


__all__ = ["Lease", "Leases"]
