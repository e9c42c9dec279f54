"""The agent's side of one decider per site (`cpo_agent.service.leadership`): a frozen decider is replaced once
its lease went a ttl unrenewed, finds at its next round that it lost and stands by; a killed one (its token gone) is
replaced at once; a database that fails keeps the sites where they are."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from cpo_agent.service.leadership import Leadership
from services.keys import Keys
from services.records import connect, migrate, sqlite_url
from services.records.leases import Leases

TTL_S = 0.3


@dataclass
class FakeController:
    """What the leadership touches of a `Controller`."""

    keys: Keys
    active: bool = True
    decider_epoch: int = 0
    takeovers: int = 0
    step_downs: int = 0
    changes: list[bool] = field(default_factory=list)

    def take_over(self, decider_epoch: int = 0) -> None:
        self.active, self.decider_epoch, self.takeovers = True, decider_epoch, self.takeovers + 1

    def step_down(self) -> None:
        self.active, self.step_downs = False, self.step_downs + 1


def agent(url, holder, sites=("site1", "site2")):
    controllers = [FakeController(Keys(site=site, feeder="34bus")) for site in sites]
    leadership = Leadership(
        Leases(connect(url), holder, TTL_S), controllers, on_change=lambda c, deciding: c.changes.append(deciding)
    )
    return leadership, controllers


def poll_until(leadership, done, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline
        leadership.poll()
        time.sleep(leadership.period_s)


def test_a_frozen_decider_is_replaced_after_its_ttl_and_stands_by_when_it_wakes(tmp_path):
    url = sqlite_url(tmp_path / "records.sqlite")
    migrate(connect(url))
    a, a_sites = agent(url, "a")
    b, b_sites = agent(url, "b")
    a.start(standby=False)
    b.start(standby=False)  # started second: the sites are a's
    assert [c.active for c in a_sites] == [True, True] and [c.decider_epoch for c in a_sites] == [1, 1]
    assert [c.active for c in b_sites] == [False, False]
    for _ in range(5):  # a renews: b never takes over
        a.poll()
        b.poll()
        time.sleep(a.period_s)
    assert not any(c.active for c in b_sites)
    started = time.monotonic()
    poll_until(b, lambda: all(c.active for c in b_sites))  # a frozen: b takes both sites over
    assert TTL_S <= time.monotonic() - started <= TTL_S + 4 * b.period_s + 1.0
    assert [c.decider_epoch for c in b_sites] == [2, 2] and [c.changes for c in b_sites] == [[True], [True]]
    a.poll()  # a wakes up: it lost both
    assert [(c.active, c.step_downs, c.changes) for c in a_sites] == [(False, 1, [True, False])] * 2


def test_a_killed_decider_is_replaced_at_once_and_a_failing_database_changes_nothing(tmp_path):
    url = sqlite_url(tmp_path / "records.sqlite")
    migrate(connect(url))
    a, _ = agent(url, "a", sites=("site1",))
    b, (b_site,) = agent(url, "b", sites=("site1",))
    a.start(standby=False)
    b.start(standby=True)
    assert b.holder_gone("site1") and b_site.active and b_site.decider_epoch == 2
    good = b.leases.engine
    b.leases.engine = connect(sqlite_url(tmp_path / "no such folder" / "records.sqlite"))
    for _ in range(3):  # the database away: b keeps deciding (no one can take the site meanwhile)
        b.poll()
    assert b_site.active and b_site.step_downs == 0
    b.leases.engine = good
    b.poll()
    assert b.held["site1"].renewals == 1


def test_with_the_database_away_at_start_the_sites_decided_unleased_claim_their_lease_when_it_answers(tmp_path):
    url = sqlite_url(tmp_path / "records.sqlite")
    migrate(connect(url))
    a, (site,) = agent(url, "a", sites=("site1",))
    good = a.leases.engine
    a.leases.engine = connect(sqlite_url(tmp_path / "no such folder" / "records.sqlite"))
    assert not a.start(standby=False)  # the caller decides by the liveliness tokens meanwhile
    a.decide_unleased("site1")
    a.poll()
    assert site.active and site.decider_epoch == 0
    a.leases.engine = good
    a.poll()
    assert site.active and site.decider_epoch == 1 and a.held["site1"].epoch == 1 and not a.unleased
