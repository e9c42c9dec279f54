"""The DSO speaking OpenADR 3 through the whole stack, as real processes (``--dso-interface openadr3``): the VTN with
its own certificate and clients, the agent as the CPO's VEN, the chargers over OCPP. A limit the DSO cuts mid-day
reaches the setpoints within seconds (the bar is 120 s) and the site's measured import stays under it; the VTN
killed mid-day puts the site in safe mode (counted) and it is steered by the DSO's limits again once the VTN is
back; the compliance ledger holds every step."""

from __future__ import annotations

import time
import urllib.error
import urllib.request

import pytest

from benchmarks.common import free_port
from cpo_agent.service.dso import PROFILE_ROUNDING_KW
from stack import openadr
from stack.local import LocalStack, StackConfig

pytestmark = pytest.mark.stack
STEPS, STEP_S = 48, 0.75
CUT_KW = 40.0


def wait_for(check, *, timeout_s: float, every_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        found = check()
        if found:
            return found
        time.sleep(every_s)
    raise AssertionError(f"not within {timeout_s} s")


def test_a_cut_reaches_the_chargers_the_site_stays_under_it_and_a_lost_vtn_is_safe_mode(tmp_path):
    config = StackConfig(
        out=tmp_path / "stack", steps=STEPS, step_seconds=STEP_S, dso_interface="openadr3",
        router_port=free_port(), http_port=free_port(), csms_port=free_port(), vtn_port=free_port(),
        vtn_base_kw=1000.0, vtn_cut_kw=300.0,
        extra={"cpo_agent": {"vtn_poll_s": 5.0, "vtn_timeout_s": 1.5}},
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        dso, _ = openadr.publisher(openadr.OpenAdrFiles(config.openadr_folder))
        status = lambda: stack.get_json("/status")  # noqa: E731
        wait_for(lambda: status()["step"] >= 6, timeout_s=60)
        # The DSO cuts the whole remaining day to CUT_KW: a new version of the site's event.
        event_id = stack.published["sites"]["site1"]["event"]
        cut_at_step = status()["step"]
        put_at = time.monotonic()
        dso.new_limits(event_id, CUT_KW)
        wait_for(lambda: status()["dso"]["import_limit_kw"] == CUT_KW, timeout_s=30, every_s=0.05)
        reached_s = time.monotonic() - put_at
        # The VTN killed mid-day: safe mode once it has been silent for the VEN's timeout, then steered again.
        wait_for(lambda: status()["step"] >= cut_at_step + 6, timeout_s=60)
        stack.kill("vtn")
        wait_for(lambda: status()["dso"]["source"] == "safe_mode", timeout_s=30)
        wait_for(lambda: status()["dso"]["safe_mode_steps"] >= 3, timeout_s=30)
        stack.start("vtn")
        stack.wait_listening("vtn", config.vtn_port, timeout_s=60)
        wait_for(lambda: status()["dso"]["source"] == "event", timeout_s=30)
        back_at_step = status()["step"]
        summary = stack.wait_simulator(timeout_s=180)
        final = status()
        # The last step's measured import comes with the simulator's last voltages, just after the day ends.
        ledger = wait_for(lambda: (found := stack.get_json("/dso/compliance"))["rows"][-1]["measured_kw"] is not None
                          and found, timeout_s=10)  # fmt: skip
        dso_limits = stack.get_json("/dso/limits", role="dso")
        metrics = urllib.request.urlopen(stack.url("/metrics"), timeout=5).read().decode()
        reports = dso.reports()
    print(f"\ncut published at step {cut_at_step}: in force after {reached_s:.2f} s; back from safe mode at step "
          f"{back_at_step}; {final['dso']}")  # fmt: skip
    assert summary["missed_setpoints"] == 0
    assert reached_s < 120 and final["dso"]["reach_s_max"] < 120
    rows = ledger["rows"]
    assert ledger["source"] == "records" and len(rows) == STEPS
    tolerance = 150 * PROFILE_ROUNDING_KW + 1e-6
    assert all(r["measured_kw"] is not None for r in rows), [r["step"] for r in rows if r["measured_kw"] is None]
    # A step whose limit was cut while it ran is held to the limit it started under (`dso.LimitStep.binding`).
    binding = [max(v for v in (r["import_limit_kw"], r["import_limit_before_kw"]) if v is not None) for r in rows]
    # What the agent sends is always within the limit the step is held to.
    assert all(r["setpoints_kw"] <= limit + 1e-6 for r, limit in zip(rows, binding, strict=True)), rows
    # What the meter measures is too, the step after one re-cut mid-step included: a re-decision that crosses the
    # next step's reports is not sent to a station whose clock reads the next step (`SmartCharging.step_over`);
    # taken as that step's profile beside other stations' fresh ones, it once put a step over (41.9 kW under 40).
    recut = {r["step"] for r in rows if r["import_limit_before_kw"] is not None}
    over = [r for r, limit in zip(rows, binding, strict=True) if r["measured_kw"] > limit + tolerance]
    assert over == [], over
    assert len(recut) >= 1  # the cut re-cut the running step
    assert ledger["exceeded_steps"] == final["dso"]["exceeded_steps"] == 0
    after_cut = [r for r in rows if r["step"] > cut_at_step + 1]
    assert {r["import_limit_kw"] for r in after_cut if r["source"] == "event"} == {CUT_KW}
    safe = [r for r in rows if r["source"] == "safe_mode"]
    assert len(safe) >= 3 and {r["import_limit_kw"] for r in safe} == {300.0}  # the safe-mode event's limit
    assert rows[-1]["source"] == "event" and final["dso"]["ven"]["safe_mode_entries"] == 1
    assert final["dso"]["limit_changes"] == 2  # the day's event as published, and as cut
    assert final["decisions"].get("dso_limits") == STEPS
    assert any(r["policy_kw"] > r["setpoints_kw"] + 1.0 for r in after_cut)  # the cut did bind
    assert dso_limits["sites"]["site1"]["connection"] == openadr.connection_of(0)
    assert 'v2g_dso_limit_kw{direction="import",site="site1"} 40.0' in metrics
    assert 'v2g_dso_limit_exceeded_total{site="site1"} 0.0' in metrics
    assert reports and all(r["clientName"] == openadr.CPO for r in reports)
    reported = {i["intervalPeriod"]["start"] for r in reports for i in r["resources"][0]["intervals"]}
    assert len(reported) >= STEPS // 2  # the measured import of the decided intervals went back to the DSO


def test_limits_from_the_dsos_own_network_are_republished_as_its_forecast_changes_and_kept(tmp_path):
    config = StackConfig(
        out=tmp_path / "stack", steps=24, step_seconds=0.4, dso_interface="openadr3", vtn_limits="grid",
        vtn_republish_steps=8, router_port=free_port(), http_port=free_port(), csms_port=free_port(),
        vtn_port=free_port(), scenario_index=1,
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=180)
        ledger = wait_for(lambda: (found := stack.get_json("/dso/compliance"))["rows"][-1]["measured_kw"] is not None
                          and found, timeout_s=10)  # fmt: skip
    rows = ledger["rows"]
    versions = {r["event_modified_at"] for r in rows if r["source"] == "event"}
    assert summary["missed_setpoints"] == 0 and len(rows) == 24 and ledger["exceeded_steps"] == 0
    assert len(versions) >= 2  # the day-ahead limits, then the forecasts made at steps 8 and 16
    assert all(0.0 <= r["import_limit_kw"] <= 150 * 22.0 for r in rows)


def test_the_dashboard_shows_the_dsos_limit_in_a_real_browser(tmp_path):
    from stack.browser import HeadlessChromium, chromium_path

    assert chromium_path(), "install Debian's chromium (apt-get install -y chromium); .ci/run does"
    config = StackConfig(
        out=tmp_path / "stack", steps=48, step_seconds=0.3, dso_interface="openadr3", router_port=free_port(),
        http_port=free_port(), csms_port=free_port(), vtn_port=free_port(), vtn_base_kw=1000.0, vtn_cut_kw=300.0,
    )  # fmt: skip
    with LocalStack(config) as stack, HeadlessChromium() as browser:
        stack.start_all()
        browser.log_in(stack.url("/"), stack.api_tokens["operator"])
        browser.navigate(stack.url("/"), settle_s=2.0)
        text = "document.getElementById('dso-limit-kw').textContent"
        wait_for(lambda: browser.evaluate(text) not in ("–", None), timeout_s=60, every_s=0.5)
        browser.wait(1.0)
        shown = float(browser.evaluate(text))
        hidden = browser.evaluate("document.getElementById('dso-limits').hidden")
        traces = browser.evaluate("document.querySelectorAll('#dso-limits .trace').length")
        source = browser.evaluate("document.getElementById('dso-source').textContent")
        shot = browser.screenshot(tmp_path / "dso.png")
        stack.wait_simulator(timeout_s=120)
    assert shown in (1000.0, 300.0) and source == "event" and hidden is False and traces >= 3
    assert shot.stat().st_size > 10_000


def test_with_the_feed_and_the_limits_the_policy_acts_on_the_network_within_the_limit(tmp_path):
    """--dso-interface both: PI-TD3 on the DSO's feed, the shield's LP holding the site to the DSO's limit."""
    config = StackConfig(
        out=tmp_path / "stack", steps=48, dso_interface="both", vtn_base_kw=150.0, vtn_cut_kw=60.0,
        router_port=free_port(), http_port=free_port(), csms_port=free_port(), vtn_port=free_port(),
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=180)
        status = stack.get_json("/status")
        ledger = wait_for(lambda: (found := stack.get_json("/dso/compliance"))["rows"][-1]["measured_kw"] is not None
                          and found, timeout_s=10)  # fmt: skip
        # The VTN's webhook takes only the token the VEN subscribed with; the ledger is for operator and DSO roles.
        refused = {}
        for name, headers in (
            ("none", {}),
            ("forged", {"Authorization": "Bearer forged"}),
            ("operator token", {"Authorization": f"Bearer {stack.api_tokens['operator']}"}),
        ):
            forged = urllib.request.Request(stack.url("/openadr/notifications"), data=b"{}", headers=headers)
            with pytest.raises(urllib.error.HTTPError) as answer:
                urllib.request.urlopen(forged, timeout=5)
            refused[name] = answer.value.code
        with pytest.raises(urllib.error.HTTPError) as viewer:
            stack.get_json("/dso/limits", role="viewer")
        notified = stack.get_json("/dso/limits")["ven"]["notifications"]
    assert refused == {"none": 401, "forged": 401, "operator token": 401} and viewer.value.code == 403
    assert notified == 0  # no refused notification woke the VEN (the VTN's own: none came, nothing changed)
    assert "dso_feed" in config.services and "vtn" in config.services
    assert summary["missed_setpoints"] == 0 and status["decisions"].get("normal", 0) >= 40
    assert status["policy"]["name"] == "pi_td3" and ledger["exceeded_steps"] == 0 and len(ledger["rows"]) == 48
    assert any(r["policy_kw"] > r["setpoints_kw"] + 1.0 for r in ledger["rows"])  # the limit did bind
