"""A stack of many sites as real processes (`--sites`): a DSO feed and a simulator per site, one agent deciding
them all over mutual TLS; every site steered at every step, each on its own day, records and metrics per site."""

import json
import os
import signal
import time
import urllib.request

import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families

from benchmarks.common import free_port
from services.records import Records, connect
from stack.browser import HeadlessChromium
from stack.local import LocalStack, StackConfig, StackError

pytestmark = pytest.mark.stack
STEPS = 40


def test_one_agent_steers_every_site_of_the_stack(tmp_path):
    config = StackConfig(
        out=tmp_path / "stack", sites="34bus:2,123bus:1:500", steps=STEPS, chargers_via="zenoh",
        router_port=free_port(), http_port=free_port(),
    )  # fmt: skip
    assert config.services == (
        "router", "dso_feed", "cpo_agent",
        "simulator@site1", "simulator@site2", "simulator@site3",
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        # The simulators are gone: the agent's one wildcard poll per kind of token sees each site's go.
        deadline = time.monotonic() + 10
        while {s["mode"] for s in stack.get_json("/sites")} != {"chargers_unreachable"}:
            assert time.monotonic() < deadline, stack.get_json("/sites")
            time.sleep(0.2)
        sites = stack.get_json("/sites")
        statuses = {s["site"]: stack.get_json(f"/sites/{s['site']}/status") for s in sites}
        seen = forge_as_site1(stack)
        text = urllib.request.urlopen(stack.url("/metrics"), timeout=5).read().decode()
        with HeadlessChromium() as browser:  # the fleet overview and the site picker, in a real browser
            browser.log_in(stack.url("/"), stack.api_tokens["operator"])
            browser.navigate(stack.url("/?site=site2"), settle_s=3.0)
            rows = browser.evaluate("[...document.querySelectorAll('#fleet tbody tr')].map(r => r.cells[0].innerText)")
            picked = browser.evaluate("document.getElementById('site-picker').value")
            heading = browser.evaluate("document.querySelector('h1').innerText")
            shot = browser.screenshot(tmp_path / "fleet.png")
    assert rows == ["site1", "site2", "site3"] and picked == "site2" and heading.startswith("Site site2")
    assert shot.stat().st_size > 10_000
    assert [(s["site"], s["feeder"], s["chargers"]) for s in sites] == [
        ("site1", "34bus", 150), ("site2", "34bus", 150), ("site3", "123bus", 500)
    ]  # fmt: skip
    for site, day in summary["sites"].items():
        assert day["steps"] == STEPS and day["missed_setpoints"] == 0 and day["rejected"] == {}, site
        assert statuses[site]["decisions"] == {"normal": STEPS} and statuses[site]["topology_verified"], site
    power = {s: np.load(config.site_out(s) / "power_kw.npy") for s in summary["sites"]}
    assert power["site1"].shape == (STEPS, 150) and power["site3"].shape == (STEPS, 500)
    assert not np.allclose(power["site1"], power["site2"])  # each site its own day
    decisions = Records(connect(config.records_url)).decisions()
    assert sorted({d["site"] for d in decisions}) == ["site1", "site2", "site3"] and len(decisions) == 3 * STEPS
    counted = {
        s.labels["site"]: s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
        if s.name == "v2g_decisions_total" and s.labels["mode"] == "normal"
    }
    assert counted == {"site1": STEPS, "site2": STEPS, "site3": STEPS}
    # Every step's feed came after (or before) its fleet and was measured: one DSO feed for the three sites (its
    # days regenerated at every step once, 23-86 ms each, a feed later than the agent's 0.5 s under load).
    lags = {
        (s.labels["site"], s.labels["input"]): s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
        if s.name == "v2g_input_lag_seconds_count"
    }
    assert lags == {(site, i): STEPS for site in ("site1", "site2", "site3") for i in ("feed", "forecast")}
    # One identity per site: site1's simulator reaches its own site's keys, never site2's (the forgery of the
    # trust issue: forged site2 fleet telemetry was accepted while all simulators shared one identity).
    assert seen == {"site1": True, "site2": False, "reads site1": True, "reads site2": False}


def forge_as_site1(stack):
    """Publish as ``simulator@site1`` on site1's and on site2's fleet key: which one a subscriber receives; and
    subscribe as it to both sites' setpoints: which one it reads."""
    from services.keys import Keys
    from services.sites import feeder_id_of
    from services.zenoh_session import TlsFiles, ZenohSession

    certs, endpoint = stack.config.certs, stack.config.router_endpoint
    keys = {spec.site: Keys(feeder_id_of(spec.feeder), spec.site) for spec in stack.config.site_specs}
    seen = {}
    with (
        ZenohSession(endpoint, tls=TlsFiles.of(certs, "cpo_agent")) as probe,
        ZenohSession(endpoint, tls=TlsFiles.of(certs, "simulator@site1")) as forger,
    ):
        for site in ("site1", "site2"):
            probe.subscribe(keys[site].fleet, capacity=64)
        time.sleep(0.5)
        for site in ("site1", "site2"):
            forged = f"forged by site1 for {site}".encode()
            for _ in range(3):
                forger.publish(keys[site].fleet, forged)
            time.sleep(1.0)
            payloads = []
            while (sample := probe.next(timeout_s=0.2)) is not None:
                payloads.append(sample.payload)
            seen[site] = forged in payloads
        # And the other way: what simulator@site1 may read. The agent's identity sends on both sites' setpoints.
        for site in ("site1", "site2"):
            forger.subscribe(keys[site].setpoints, capacity=64)
        time.sleep(0.5)
        for site in ("site1", "site2"):
            for _ in range(3):
                probe.publish(keys[site].setpoints, f"setpoints of {site}".encode())
        time.sleep(1.0)
        read = []
        while (sample := forger.next(timeout_s=0.2)) is not None:
            read.append(sample.payload)
        seen |= {f"reads {site}": f"setpoints of {site}".encode() in read for site in ("site1", "site2")}
    return seen


def test_one_csms_serves_every_sites_charge_points(tmp_path):
    """Many sites through OCPP: one CSMS gateway per site behind one websocket server, charge point ids unique
    across the sites (SITE2-CP0001), each site's emulated charge points steered by its own gateway."""
    steps = 32
    config = StackConfig(
        out=tmp_path / "stack", sites="34bus:2:40", steps=steps, chargers_via="ocpp", policy="cafap",
        router_port=free_port(), http_port=free_port(), csms_port=free_port(),
    )  # fmt: skip
    assert "csms" in config.services
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        statuses = {s: stack.get_json(f"/sites/{s}/status") for s in ("site1", "site2")}
    csms = json.loads((config.out / "csms_summary.json").read_text())
    assert set(csms["sites"]) == {"site1", "site2"} and csms["records"]["lost"] == 0
    for site, day in summary["sites"].items():
        assert day["steps"] == steps and day["missed_setpoints"] == 0 and day["rejected"] == {}, site
        assert statuses[site]["decisions"] == {"normal": steps}, site
        assert csms["sites"][site]["rejected"] == {} and csms["sites"][site]["profile_failures"] == {}, site
        assert len(csms["steps"][site]) > 0, site  # its gateway steered its charge points
    sessions = Records(connect(config.records_url)).sessions()
    ids = {s["charge_point_id"] for s in sessions}
    assert ids and all(i.startswith(("SITE1-CP", "SITE2-CP")) for i in ids)
    assert any(i.startswith("SITE1-") for i in ids) and any(i.startswith("SITE2-") for i in ids)


def test_a_site_specification_of_one_site_is_the_stack_of_before(tmp_path):
    with pytest.raises(StackError, match="--external-charge-points runs with one site"):
        StackConfig(out=tmp_path, sites="34bus:2", external_charge_points=(3,))
    one = StackConfig(out=tmp_path, sites="123bus:1:500", chargers_via="ocpp")
    assert (one.feeder, one.chargers, one.many_sites) == ("123bus", 500, False)  # one site: the stack of before


def test_a_standby_agent_takes_the_sites_over_when_the_deciding_one_dies(tmp_path):
    """kill -9 of the deciding agent mid-day: the standby sees its liveliness tokens go, takes both sites over
    within TAKEOVER_STEPS steps, and no step of a site is decided twice (the simulator would reject a second
    setpoints of a step; the records hold each step once)."""
    steps, step_seconds = 48, 0.25
    config = StackConfig(
        out=tmp_path / "stack", sites="34bus:2", steps=steps, chargers_via="zenoh", standby_agent=True,
        step_seconds=step_seconds, router_port=free_port(), http_port=free_port_pair(),
    )  # fmt: skip
    assert "cpo_agent@standby" in config.services
    with LocalStack(config) as stack:
        stack.start_all(before_simulator=lambda: wait_for_the_standby(config.http_port + 1))
        deadline = time.monotonic() + 60
        while stack.get_json("/status")["step"] < 12 and time.monotonic() < deadline:
            time.sleep(0.1)
        standby = config.http_port + 1
        before = {s["site"]: s["role"] for s in stack.get_json("/sites", port=standby, timeout_s=5)}
        stack.kill("cpo_agent")
        summary = stack.wait_simulator(timeout_s=120)
        after = {s: stack.get_json(f"/sites/{s}/status", port=standby, timeout_s=5) for s in ("site1", "site2")}
    assert before == {"site1": "standby", "site2": "standby"}
    decisions = Records(connect(config.records_url)).decisions()
    for site, day in summary["sites"].items():
        assert day["steps"] == steps and day["rejected"] == {}, site  # no second setpoints for a step
        assert day["missed_setpoints"] <= TAKEOVER_STEPS, site
        assert after[site]["role"] == "active" and after[site]["takeovers"] == 1, site
        recorded = [d["step"] for d in decisions if d["site"] == site]
        assert len(recorded) == len(set(recorded)) == steps - day["missed_setpoints"], site


def test_a_frozen_deciding_agent_is_replaced_within_3_steps_and_stands_by_when_it_wakes(tmp_path):
    """SIGSTOP of the deciding agent for 6 s of a paced day (1 s per step, leases of 1.5 s): its liveliness token
    stays (its connection is open), so the standby takes the site over once the lease went unrenewed, within
    FROZEN_STEPS steps; when the frozen agent wakes it finds its lease taken and stands by — one active agent for
    the rest of the day, and whatever it sent under its old epoch was refused (stale_decider), nothing else."""
    steps = 24
    config = StackConfig(
        out=tmp_path / "stack", steps=steps, chargers_via="zenoh", standby_agent=True, step_seconds=1.0,
        router_port=free_port(), http_port=free_port_pair(), extra={"cpo_agent": {"lease_ttl_s": 1.5}},
    )  # fmt: skip
    standby = config.http_port + 1
    with LocalStack(config) as stack:
        stack.start_all(before_simulator=lambda: wait_for_the_standby(standby))
        deadline = time.monotonic() + 60
        while stack.get_json("/status")["step"] < 4:
            assert time.monotonic() < deadline, "the day did not start"
            time.sleep(0.2)
        frozen = stack.processes["cpo_agent"].pid
        os.kill(frozen, signal.SIGSTOP)
        time.sleep(6.0)
        os.kill(frozen, signal.SIGCONT)
        while stack.get_json("/status", timeout_s=5)["role"] != "standby":
            assert time.monotonic() < deadline + 30, "the woken agent still decides"
            time.sleep(0.2)
        summary = stack.wait_simulator(timeout_s=120)
        woken, taken = stack.get_json("/status"), stack.get_json("/status", port=standby)
    print(f"frozen 6 s: missed {summary['missed_setpoints']}, rejected {summary['rejected']}")  # the README's figure
    assert summary["steps"] == steps and set(summary["rejected"]) <= {"stale_decider"}, summary
    assert summary["missed_setpoints"] <= FROZEN_STEPS, summary
    assert (woken["role"], woken["step_downs"], woken["decider_epoch"]) == ("standby", 1, 1)
    assert (taken["role"], taken["takeovers"], taken["decider_epoch"]) == ("active", 1, 2)


FROZEN_STEPS = 3
"""Steps of 1 s a site may miss while its decider is frozen: the lease's 1.5 s unrenewed, seen by a standby that
reads it every 0.5 s, then its first decision."""


TAKEOVER_STEPS = 4
"""Steps of 0.25 s a site may miss between the kill and the standby's first decision: two liveliness polls 0.5 s
apart once the router has dropped the dead agent's session (measured: the standby active 0.75-1.04 s after the
kill, one step missed per site, in three runs)."""


def free_port_pair():
    """A free port whose next one is free too (the standby's status API is on --http-port + 1)."""
    return free_port(2)


def wait_for_the_standby(port, timeout_s=180.0):
    """Before the day starts: the standby agent's API answers (a loaded machine may take a while to load torch;
    a day that starts first may end before there is a standby to take over)."""
    deadline = time.monotonic() + timeout_s
    while not answers(f"http://127.0.0.1:{port}/health"):
        assert time.monotonic() < deadline, "the standby agent's status API did not come up"
        time.sleep(0.2)


def answers(url):
    try:
        json_at(url)
    except OSError:
        return False
    return True


def json_at(url):
    with urllib.request.urlopen(url, timeout=5) as response:
        return json.loads(response.read())
