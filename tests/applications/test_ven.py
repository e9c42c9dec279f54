"""The agent's VEN (`cpo_agent.service.ven`, on the openadr3 client library) against the DSO's VTN over real HTTP:
the limits it applies, the safe mode when the VTN is silent, events a faulty VTN serves refused and never applied,
its subscription and its reports; and the controller holding a site to the limit in force."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import pytest

from cpo_agent.service.ven import LimitBook, Ven, VenCredentials
from services.openadr import gac
from tests.applications.test_vtn import CPO, MINE, THEIRS, limits_event, seeded, served, vtn  # noqa: F401


def ven_for(base: str, ids, **kwargs) -> Ven:
    client_id, secret = ids["cpo"]
    credentials = VenCredentials(vtn_url=base, client_id=client_id, client_secret=secret, ven_name=CPO,
                                 connections={"site1": MINE})  # fmt: skip
    return Ven(credentials, **kwargs)


def test_the_ven_applies_the_newest_limits_of_its_own_connection_and_reports_back(vtn):  # noqa: F811
    client, tokens, ids, url, path = vtn
    program_id = seeded(client, tokens)  # 100 kW import and 50 kW export at MINE; the other CPO's at THEIRS
    with served(url, path) as base:
        ven = ven_for(base, ids, callback_url="http://127.0.0.1:9/openadr/notifications")
        assert ven.poll_once()
        start, _ = gac.two_local_days(datetime.now(UTC))
        at = start + timedelta(hours=17)
        in_force = ven.in_force("site1", at)
        assert (in_force.source, in_force.limit.import_kw, in_force.limit.export_kw) == ("event", 100.0, 50.0)
        # A newer event for the same connection wins where it covers the time; the other CPO's never applies.
        newer = limits_event(program_id, MINE, kw=40.0)
        assert client.post("/events", json=newer, headers=tokens["bl"]).status_code == 201
        assert client.post("/events", json=limits_event(program_id, THEIRS, kw=1.0), headers=tokens["bl"]).is_success
        assert ven.poll_once()
        assert ven.in_force("site1", at).limit.import_kw == 40.0
        # Its subscription names the callback with the token the notifications must carry.
        subscriptions = client.get("/subscriptions", headers=tokens["bl"]).json()
        operation = subscriptions[0]["objectOperations"][0]
        assert operation["callbackUrl"].endswith("/openadr/notifications")
        assert operation["bearerToken"] == ven.callback_token and subscriptions[0]["clientName"] == CPO
        # The measured import goes back as a report of the CPO's own.
        ven.measured("site1", at, 38.5)
        assert ven.poll_once() and ven.stats.reports_sent == 1
        reports = client.get("/reports", headers=tokens["bl"]).json()
        interval = reports[0]["resources"][0]["intervals"][0]
        assert reports[0]["clientName"] == CPO and interval["payloads"] == [{"type": "USAGE", "values": [38.5]}]


def test_a_silent_vtn_puts_the_site_in_safe_mode_until_it_answers(vtn):  # noqa: F811
    client, tokens, ids, url, path = vtn
    program_id = seeded(client, tokens)
    now = datetime.now(UTC)
    safe = gac.safe_mode_event(program_id, [MINE], now, 20.0, 0.0)
    assert client.post("/events", json=safe, headers=tokens["bl"]).status_code == 201
    start, _ = gac.two_local_days(now)
    with served(url, path) as base:
        ven = ven_for(base, ids, timeout_s=0.2)
        assert ven.poll_once() and ven.in_force("site1", start).source == "event"
        assert ven.in_force("site1", start - timedelta(days=3)).source == "safe_mode"  # nothing covers it
    assert not ven.poll_once()  # the VTN is gone
    ven.check_contact(time.monotonic() + 1.0)
    in_force = ven.in_force("site1", start)
    assert (in_force.source, in_force.limit.import_kw, in_force.limit.export_kw) == ("safe_mode", 20.0, 0.0)
    assert ven.stats.safe_mode_entries == 1 and ven.stats.poll_failures == 1
    with served(url, path) as base:
        ven.credentials = VenCredentials(**{**ven.credentials.__dict__, "vtn_url": base})
        assert ven.poll_once() and ven.in_force("site1", start).source == "event"


def test_before_any_answer_nothing_is_known_so_the_site_imports_nothing():
    ven = Ven(VenCredentials("http://127.0.0.1:9", "x", "y", CPO, {"site1": MINE}))
    assert not ven.poll_once()
    in_force = ven.in_force("site1", datetime.now(UTC))
    assert (in_force.source, in_force.limit.import_kw) == ("none", 0.0)


@pytest.mark.parametrize(
    ("spoil", "reason"),
    [
        (lambda e: e["intervals"][5]["payloads"][0].update(values=[float("nan")]), "intervals[5].payloads"),
        (lambda e: e["intervals"][5]["payloads"][0].update(values=[-3.0]), "intervals[5].payloads"),
        (lambda e: e["payloadDescriptors"][0].update(units="W"), "payloadDescriptors[0].units"),
        (lambda e: e["intervals"][7].update(id=3), "intervals.id"),
        (lambda e: e["intervals"][9]["payloads"][0].update(values=[1e12]), "intervals[9].payloads"),
    ],
)
def test_an_event_a_faulty_vtn_serves_is_refused_with_its_reason_and_never_applied(vtn, spoil, reason):  # noqa: F811
    """The VTN checks what it is given; the VEN checks again what it is served (a DSO message can be wrong)."""
    client, tokens, ids, url, path = vtn
    program_id = seeded(client, tokens)
    from dso_feed.vtn.store import open_store

    bad = limits_event(program_id, MINE, kw=5.0)
    spoil(bad)
    open_store(url).create("event", bad)  # past the VTN's own checks, as a faulty VTN would serve it
    with served(url, path) as base:
        ven = ven_for(base, ids)
        assert ven.poll_once()
    refused = ven.stats.refused_events
    assert sum(refused.values()) == 1 and any(where.startswith(reason) for where in refused), refused
    start, _ = gac.two_local_days(datetime.now(UTC))
    assert ven.in_force("site1", start + timedelta(hours=2)).limit.import_kw == 100.0  # the good event's


def test_the_book_takes_the_newest_interval_and_the_safe_mode_event_apart():
    now = datetime.now(UTC)
    first = gac.capacity_event("p", [MINE], now, [10.0, 20.0], start=now)
    first |= {"id": "a", "modificationDateTime": "2026-01-01T00:00:00Z"}
    second = gac.capacity_event("p", [MINE], now, [5.0], start=now + gac.INTERVAL)
    second |= {"id": "b", "modificationDateTime": "2026-01-02T00:00:00Z"}
    safe = gac.safe_mode_event("p", [MINE], now, 1.0) | {"id": "s", "modificationDateTime": "2026-01-03T00:00:00Z"}
    book = LimitBook.of([second, safe, first], {MINE})
    limits = [book.at(MINE, now + k * gac.INTERVAL, safe_mode=False) for k in range(3)]
    assert [(x.source, x.limit.import_kw, x.event_id) for x in limits] == [
        ("event", 10.0, "a"), ("event", 5.0, "b"), ("safe_mode", 1.0, "s")]  # fmt: skip
    assert book.at(MINE, now, safe_mode=True).limit.import_kw == 1.0


def test_a_step_cut_again_mid_step_is_one_row_counted_once_and_held_to_the_limit_it_started_under():
    import numpy as np

    from cpo_agent.algorithms.site_limit import SiteLimit
    from cpo_agent.service.dso import DsoStanding
    from cpo_agent.service.ven import InForce

    standing, now = DsoStanding(n_chargers=2), datetime.now(UTC)
    policy = np.array([30.0, 30.0])
    first = InForce(SiteLimit(50.0), "event", "e", now)
    standing.decided("d", 0, now, first, policy, np.array([25.0, 25.0]), published_ns=0, step_hours=0.25)
    safe = InForce(SiteLimit(10.0), "safe_mode", "s", now)
    again = standing.decided("d", 0, now, safe, policy, np.array([5.0, 5.0]), published_ns=0, step_hours=0.0)
    assert len(standing.steps) == 1 and (standing.capped_steps, standing.safe_mode_steps) == (1, 1)
    assert again.binding.import_kw == 50.0 and again.row()["import_limit_before_kw"] == 50.0
    standing.measured("d", 0, 49.0)
    assert standing.exceeded_steps == 0  # 49 kW is within the 50 kW the step started under
