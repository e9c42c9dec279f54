"""One decider per site (`services.records.leases`, `services.fencing`) on SQLite and on a real PostgreSQL: of two
agents started at once one holds the site, a takeover needs the lease unchanged since it was read, a lost lease is
found at the next renewal, and setpoints of an older epoch are refused."""

from __future__ import annotations

import threading

from services.fencing import DeciderFence
from services.records import connect, migrate
from services.records.leases import Leases


def leases_of(url, *holders, ttl_s=3.0):
    engine = connect(url)
    migrate(engine)
    return [Leases(connect(url), holder, ttl_s) for holder in holders]


def test_of_two_agents_claiming_a_new_site_at_once_exactly_one_holds_it(url):
    agents = leases_of(url, *(f"agent-{k}" for k in range(4)))
    won, start = [], threading.Barrier(len(agents))

    def claim(leases):
        start.wait()
        won.append(leases.claim("site1", None))

    threads = [threading.Thread(target=claim, args=(a,)) for a in agents]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    held = [lease for lease in won if lease is not None]
    assert len(held) == 1 and held[0].epoch == 1
    assert agents[0].read(["site1"])["site1"].holder == held[0].holder


def test_a_takeover_bumps_the_epoch_and_the_old_holder_finds_it_lost_at_its_next_renewal(url):
    a, b, c = leases_of(url, "a", "b", "c")
    first = a.claim("site1", None)
    assert first is not None and b.claim("site1", None) is None  # the row exists: no second first claim
    seen = b.read(["site1"])["site1"]
    renewed = a.renew([first])["site1"]
    assert renewed is not None and renewed.renewals == 1
    assert b.claim("site1", seen) is None  # a renewed since b read it: a is alive, b does not take it
    seen = b.read(["site1"])["site1"]
    taken = b.claim("site1", seen)
    assert taken is not None and taken.holder == "b" and taken.epoch == 2
    assert c.claim("site1", seen) is None  # of two candidates on the same read, one wins
    assert a.renew([renewed]) == {"site1": None}  # a wakes up: its lease is gone
    assert b.renew([taken])["site1"] is not None


def test_a_restarted_holder_takes_its_site_back_with_a_new_epoch_and_a_released_lease_expires_at_once(url):
    (a,) = leases_of(url, "a")
    first = a.claim("site1", None)
    again = a.claim("site1", a.read(["site1"])["site1"])  # the same name after a kill -9
    assert again is not None and again.epoch == first.epoch + 1
    assert a.renew([first]) == {"site1": None}  # what the killed process held is fenced
    a.release([again])
    assert a.read(["site1"])["site1"].ttl_s == 0.0


def test_the_fence_refuses_an_older_epoch_and_an_unleased_decider_once_a_leased_one_was_seen():
    fence = DeciderFence()
    assert fence.admits(0)  # records off: no lease, nothing to compare
    assert fence.admits(2) and fence.admits(2)
    assert not fence.admits(1) and not fence.admits(0)
    assert fence.admits(3) and not fence.admits(2)
