"""The agent's status API in-process (FastAPI's TestClient): every route, its response model, and OpenAPI
documenting each field."""

import time
from datetime import UTC, datetime

import pytest
from fastapi.testclient import TestClient

from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from cpo_agent.service.auth import Access
from cpo_agent.service.controller import Controller, Limits
from cpo_agent.service.models import PolicyInfo
from cpo_agent.service.routes import build_app
from dso_feed.feed import feed_message
from services import codec
from services.keys import Keys
from services.zenoh_session import Received
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay

CHARGERS = 12
EPOCH = "test-epoch"
KEYS = Keys("34bus", "site1")
POLICY_INFO = {"name": "cafap", "checkpoint": "shipped"}


@pytest.fixture
def agent():
    source = ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=40)
    controller = Controller(
        keys=KEYS,
        feeder=source.feeder,
        n_chargers=CHARGERS,
        policy=ChargeAsFastAsPossible(CHARGERS),
        limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2),
    )
    day = SiteDay(
        ChargingEnv(source.feeder, n_chargers=CHARGERS), source.day(0), site="site1", first_step=0, epoch=EPOCH
    )
    return controller, source, day, TestClient(build_app(controller, POLICY_INFO, access=Access.open()))


def test_health(agent):
    *_, client = agent
    assert client.get("/health").json() == {"status": "ok", "reasons": []}


def test_latest_setpoints_is_404_with_a_reason_then_the_decision(agent):
    controller, source, day, client = agent
    missing = client.get("/setpoints/latest")
    assert missing.status_code == 404 and "no setpoints decided yet" in missing.json()["detail"]
    controller.receive(Received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), time.monotonic()))
    controller.receive(Received(KEYS.fleet, codec.encode(day.telemetry()), time.monotonic()))
    decided = controller.decide()
    latest = client.get("/setpoints/latest").json()
    assert latest["step"] == 0 and latest["mode"] == "normal" and latest["power_kw"] == decided.power_kw


def test_status_counts_decisions_and_rejections(agent):
    controller, source, day, client = agent
    before = client.get("/status").json()
    assert (
        before["mode"] == "waiting"
        and before["step"] == -1
        and before["policy"]
        == POLICY_INFO
        | {key: None for key in PolicyInfo.model_fields if key not in POLICY_INFO}  # a heuristic: no metadata
    )
    controller.receive(Received(KEYS.fleet, b"\x00garbage", time.monotonic()))
    controller.receive(Received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), time.monotonic()))
    controller.receive(Received(KEYS.fleet, codec.encode(day.telemetry()), time.monotonic()))
    controller.decide()
    status = client.get("/status").json()
    assert status["step"] == 0 and status["decisions"] == {"normal": 1} and status["rejected_total"] == 1
    assert status["rejected"][KEYS.fleet] == {"malformed": 1}
    assert set(status["input_age_s"]) == {"feed", "fleet"} and status["site"] == "site1"


def test_openapi_documents_every_status_and_setpoints_field(agent):
    *_, client = agent
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    for model in ("Status", "Latency", "Violations", "PolicyInfo", "Setpoints"):
        for name, field in schemas[model]["properties"].items():
            if name not in ("policy", "latency_ms", "violations"):  # nested models, documented themselves
                assert field.get("description"), f"{model}.{name} has no description"
    assert "[ms]" in schemas["Latency"]["properties"]["p99_decision"]["description"]
    assert "[kW]" in schemas["Setpoints"]["properties"]["power_kw"]["description"]


def decide_steps(controller, source, day, steps):
    for step in range(steps):
        controller.receive(Received(KEYS.feed_step, codec.encode(feed_message(source, step, EPOCH)), time.monotonic()))
        controller.receive(Received(KEYS.fleet, codec.encode(day.telemetry()), time.monotonic()))
        setpoints = controller.decide()
        voltages = day.apply(setpoints)
        controller.receive(Received(KEYS.voltages, codec.encode(voltages), time.monotonic()))


def parse_metrics(text):
    from prometheus_client.parser import text_string_to_metric_families

    return {family.name: family for family in text_string_to_metric_families(text)}


def test_metrics_have_their_types_and_labels_and_agree_with_status(agent):
    controller, source, day, client = agent
    decide_steps(controller, source, day, 6)
    controller.receive(Received(KEYS.fleet, b"\x00garbage", time.monotonic()))
    families = parse_metrics(client.get("/metrics").text)
    status = client.get("/status").json()
    expected_types = {
        "v2g_decisions": "counter",
        "v2g_decision_seconds": "histogram",
        "v2g_input_lag_seconds": "histogram",
        "v2g_rejected_messages": "counter",
        "v2g_input_age_seconds": "gauge",
        "v2g_bus_voltage_min_pu": "gauge",
        "v2g_bus_voltage_max_pu": "gauge",
        "v2g_voltage_violation_pu": "counter",
        "v2g_violating_steps": "counter",
        "v2g_evs_connected": "gauge",
        "v2g_energy_charged_kwh": "counter",
        "v2g_energy_discharged_kwh": "counter",
        "v2g_shield_activations": "counter",
        "v2g_shield_removed_violation_pu": "counter",
        "v2g_decisions_recovered": "counter",
    }
    assert {name: families[name].type for name in expected_types} == expected_types

    def samples(name, suffix="_total"):
        return {tuple(sorted(s.labels.items())): s.value for s in families[name].samples if s.name == name + suffix}

    SITE = (("site", "site1"),)  # every per-site series is labelled by its site
    decisions = samples("v2g_decisions")
    assert decisions[(("mode", "normal"), ("site", "site1"))] == status["decisions"]["normal"] == 6
    assert set(dict(k)["mode"] for k in decisions) >= {"normal", "stale_feed", "safe_fallback", "grid_safe"}
    assert samples("v2g_rejected_messages") == {(("key", KEYS.fleet), ("reason", "malformed"), ("site", "site1")): 1}
    assert samples("v2g_decision_seconds", "_count")[SITE] == 6
    assert samples("v2g_decisions_recovered") == {SITE: 0}  # it decided every step itself
    assert samples("v2g_input_lag_seconds", "_count")[(("input", "feed"), *SITE)] == 6  # every step's feed came
    assert samples("v2g_voltage_violation_pu")[SITE] == pytest.approx(status["violations"]["violation_pu"])
    assert samples("v2g_violating_steps")[SITE] == status["violations"]["violating_steps"]
    assert set(dict(k)["input"] for k in samples("v2g_input_age_seconds", "")) == {"feed", "fleet", "voltages"}
    latest = client.get("/voltages/latest").json()
    assert samples("v2g_bus_voltage_min_pu", "")[SITE] == pytest.approx(latest["min_pu"])
    applied = sum(power[power > 0].sum() for power in day.applied) * 0.25
    assert samples("v2g_energy_charged_kwh")[SITE] == pytest.approx(applied)  # the agent's tally is the world's
    assert samples("v2g_evs_connected", "")[SITE] == int(controller.gate.last_fleet.present.sum())


def test_rest_resources_and_their_404s(agent):
    controller, source, day, client = agent
    for path in ("/chargers", "/chargers/0", "/voltages/latest", "/feed/latest"):
        missing = client.get(path)
        assert missing.status_code == 404 and missing.json()["detail"], path
    decide_steps(controller, source, day, 3)
    chargers = client.get("/chargers").json()
    assert [c["id"] for c in chargers] == list(range(CHARGERS))
    one = client.get("/chargers/4").json()
    assert one == chargers[4] and set(one) == {
        "id",
        "bus",
        "present",
        "energy_kwh",
        "steps_left",
        "last_setpoint_kw",
        "mode",
        "step",
    }
    assert one["last_setpoint_kw"] == controller.latest.power_kw[4] and one["mode"] == "normal"
    unknown = client.get("/chargers/999")
    assert unknown.status_code == 404 and "not at this site" in unknown.json()["detail"]
    assert client.get("/voltages/latest").json()["step"] == 2
    feed = client.get("/feed/latest").json()
    assert feed["step"] == 2 and len(feed["load_kw"]) == source.feeder.n_buses


def test_the_dashboard_and_the_docs_use_only_this_server(agent):
    import re

    from cpo_agent.service.routes import PLOTLY_JS

    *_, client = agent
    for path in ("/", "/docs"):
        page = client.get(path)
        assert page.status_code == 200 and "text/html" in page.headers["content-type"]
        assert not re.findall(r"""(?:src|href)=["']?(?:https?:)?//""", page.text), path  # nothing absolute
    assert "/static/plotly.min.js" in client.get("/").text
    script = client.get("/static/plotly.min.js")
    assert script.status_code == 200 and len(script.content) == PLOTLY_JS.stat().st_size


def test_the_api_is_read_only(agent):
    *_, client = agent
    for path in (
        "/",
        "/events",
        "/metrics",
        "/health",
        "/status",
        "/setpoints/latest",
        "/chargers",
        "/chargers/0",
        "/voltages/latest",
        "/feed/latest",
        "/sites",
        "/sites/site1/status",
    ):
        for method in ("post", "put", "delete", "patch"):
            assert getattr(client, method)(path).status_code == 405, (method, path)


def test_health_is_degraded_and_the_mode_says_so_while_the_chargers_are_unreachable(agent):
    controller, *_, client = agent
    controller.set_charger_link(True)
    controller.set_charger_link(False)
    try:
        assert client.get("/health").json() == {"status": "degraded", "reasons": ["chargers_unreachable"]}
        status = client.get("/status").json()
        assert status["mode"] == "chargers_unreachable" and status["charger_link"] is False
        assert status["charger_link_outages"] == 1
    finally:
        controller.set_charger_link(True)
    assert client.get("/health").json()["status"] == "ok"


# ---- the operator's records ----------------------------------------------------------------------------------------
def records_client(agent, tmp_path, *, writer_url=None):
    from datetime import UTC, datetime, timedelta

    from services.records import Records, RecordWriter, connect, migrate, sqlite_url

    controller, *_ = agent
    url = sqlite_url(tmp_path / "records.sqlite")
    engine = connect(url)
    migrate(engine)
    t0 = datetime(2020, 8, 3, 5, 0, tzinfo=UTC)
    writer = RecordWriter(connect(writer_url or url), service="cpo_agent", flush_interval_s=0.05, retry_s=0.1)
    if writer_url is None:
        for k, (cp, hours) in enumerate((("CP0001", 2), ("CP0002", None))):
            writer.submit("transactions", {
                "transaction_id": f"tx{k}", "charge_point_id": cp, "evse_id": 1, "id_token": f"TOKEN{k}",
                "authorized": True, "bidirectional": True, "started_at": t0 + timedelta(hours=k),
                "ended_at": None if hours is None else t0 + timedelta(hours=hours), "stop_reason": "EVDisconnected",
                "energy_charged_kwh": 12.5, "energy_discharged_kwh": 1.25, "soc_start": 30.0, "soc_end": 80.0,
            })  # fmt: skip
        writer.submit("meter_values", {"transaction_id": "tx0", "charge_point_id": "CP0001", "measured_at": t0,
                                       "energy_import_wh": 100.0, "power_kw": 11.0, "soc_pct": 30.0})  # fmt: skip
        writer.submit("charging_profiles", {"epoch": "e", "step": 0, "charge_point_id": "CP0001",
                                            "transaction_id": "tx0", "limit_kw": 11.0, "status": "Accepted",
                                            "sent_at": t0})  # fmt: skip
        decision = {"epoch": "e", "step": 0, "site": "site1", "time": t0, "mode": "normal", "policy": "cafap",
                    "decision_ms": 0.4, "charge_kw": 11.0, "discharge_kw": 0.0, "sessions": 1,
                    "vm_min_pu_predicted": 0.97, "vm_max_pu_predicted": 1.0}  # fmt: skip
        writer.submit("decisions", decision)
        assert writer.wait_written(10)
    return writer, TestClient(
        build_app(controller, POLICY_INFO, access=Access.open(), records=Records(engine), writer=writer)
    )


def test_sessions_decisions_and_the_charge_detail_records_over_rest(agent, tmp_path):
    writer, client = records_client(agent, tmp_path)
    sessions = client.get("/sessions").json()["sessions"]
    assert [s["transaction_id"] for s in sessions] == ["tx0", "tx1"]
    assert set(sessions[0]) == {
        "transaction_id", "charge_point_id", "site", "evse_id", "id_token", "started_at", "ended_at",
        "energy_charged_kwh", "energy_discharged_kwh", "soc_start", "soc_end", "status",
    }  # fmt: skip
    assert [s["status"] for s in sessions] == ["ended", "active"]
    assert [s["transaction_id"] for s in client.get("/sessions?charge_point=CP0002").json()["sessions"]] == ["tx1"]
    late = client.get("/sessions", params={"since": "2020-08-03T07:30:00Z"}).json()["sessions"]
    assert [s["transaction_id"] for s in late] == ["tx1"]  # tx0 ended at 07:00
    assert client.get("/sessions?since=yesterday").status_code == 422
    detail = client.get("/sessions/tx0").json()
    assert detail["meter_values"][0]["power_kw"] == 11.0 and detail["profiles"][0]["status"] == "Accepted"
    assert client.get("/sessions/nope").status_code == 404
    csv = client.get("/sessions.csv")
    assert csv.headers["content-type"].startswith("text/csv")
    header, *rows = csv.text.strip().splitlines()
    assert header.split(",")[:4] == ["id", "start_date_time", "end_date_time", "session_id"]
    assert len(rows) == 1 and rows[0].split(",")[7] == "12.500000" and rows[0].split(",")[9] == "2.0000"
    decisions = client.get("/decisions").json()["decisions"]
    assert decisions[0]["mode"] == "normal" and decisions[0]["vm_min_pu_predicted"] == 0.97
    empty = {"decisions": [], "next_cursor": None}
    assert client.get("/decisions", params={"since": "2020-08-03T06:00:00Z"}).json() == empty
    assert len(client.get("/decisions", params={"site": "site1"}).json()["decisions"]) == 1
    assert client.get("/decisions", params={"site": "site2"}).json() == empty
    assert client.get("/health").json() == {"status": "ok", "reasons": []}
    assert client.get("/status").json()["records"]["healthy"] is True
    assert 'v2g_records_written_total{table="transactions"} 2.0' in client.get("/metrics").text
    for path in ("/sessions", "/sessions.csv", "/sessions/tx0", "/decisions"):
        assert client.post(path).status_code == 405
    writer.close()


def test_every_list_comes_in_pages_that_join_to_the_whole_and_the_csv_streams_every_page(agent, tmp_path):
    """2 500 sessions at two sites and 30 decisions: pages of any size, followed by next_cursor, give each row
    once and in order, filtered by site; a cursor this API did not give out is a 422; the CSV (streamed, 1 000
    rows per query) holds every ended session once."""
    from datetime import UTC, datetime, timedelta

    writer, client = records_client(agent, tmp_path)
    t0 = datetime(2020, 8, 3, 5, 0, tzinfo=UTC)
    for k in range(2500):  # many share a start: the cursor's tie-breakers (transaction id, station) must hold
        writer.submit("transactions", {
            "transaction_id": f"p{k:05d}", "charge_point_id": f"CP{k % 7:04d}", "site": f"site{k % 2 + 1}",
            "evse_id": 1, "authorized": True, "bidirectional": False, "started_at": t0 + timedelta(minutes=k // 10),
            "ended_at": t0 + timedelta(minutes=k // 10 + 30), "energy_charged_kwh": 1.0, "energy_discharged_kwh": 0.0,
        })  # fmt: skip
    for step in range(1, 30):
        writer.submit("decisions", {"epoch": "e", "step": step, "site": "site1", "time": t0 + timedelta(minutes=step),
                                    "mode": "normal", "policy": "cafap", "decision_ms": 0.1, "charge_kw": 0.0,
                                    "discharge_kw": 0.0, "sessions": 0})  # fmt: skip
    assert writer.wait_written(30)

    def walk(path, key, **params):
        rows, cursor = [], None
        while True:
            body = client.get(path, params=params | ({"cursor": cursor} if cursor else {})).json()
            rows += body[key]
            cursor = body["next_cursor"]
            if cursor is None:
                return rows

    whole = client.get("/sessions", params={"limit": 10_000}).json()
    assert whole["next_cursor"] is None and len(whole["sessions"]) == 2502
    for limit in (333, 1000, 2501):
        assert walk("/sessions", "sessions", limit=limit) == whole["sessions"], limit
    assert len(client.get("/sessions").json()["sessions"]) == 1000  # the default page
    newest = walk("/sessions", "sessions", newest_first="true", limit=600)
    assert newest == whole["sessions"][::-1]
    site2 = walk("/sessions", "sessions", site="site2", limit=700)
    assert len(site2) == 1250 and {s["site"] for s in site2} == {"site2"}
    assert walk("/decisions", "decisions", limit=7) == client.get("/decisions").json()["decisions"]
    assert len(walk("/decisions", "decisions", limit=7)) == 30
    for bad in ("nope", "W10", "WzEsMiwzXQ", "x" * 600):
        assert client.get("/sessions", params={"cursor": bad}).status_code == 422, bad
    assert client.get("/sessions", params={"limit": 0}).status_code == 422
    assert client.get("/sessions", params={"limit": 10_001}).status_code == 422
    header, *rows = client.get("/sessions.csv").text.strip().splitlines()
    assert header.startswith("id,") and len(rows) == len({r.split(",")[0] for r in rows}) == 2501
    assert len(client.get("/sessions.csv", params={"site": "site1"}).text.strip().splitlines()) == 1 + 1250
    writer.close()


def test_records_away_degrade_health_and_the_records_routes_say_why(agent, tmp_path):
    import time

    from benchmarks.common import free_port

    writer, client = records_client(agent, tmp_path, writer_url=f"postgresql+psycopg://u@127.0.0.1:{free_port()}/r")
    writer.submit("decisions", {"epoch": "e", "step": 0})
    writer.flush()
    deadline = time.monotonic() + 10
    while writer.healthy:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert client.get("/health").json() == {"status": "degraded", "reasons": ["records_unavailable"]}
    assert client.get("/status").json()["records"]["queued"] == 1
    assert "v2g_records_healthy 0.0" in client.get("/metrics").text
    *_, plain = agent
    assert plain.get("/sessions").status_code == 404  # records off: says so
    writer.close(timeout_s=0.2)


def test_the_fleet_view_lists_this_agents_site_and_its_status(agent):
    controller, source, day, client = agent
    before = client.get("/sites").json()
    assert before == [
        {"site": "site1", "feeder": "34bus", "chargers": CHARGERS, "policy": "cafap", "mode": "waiting",
         "role": "active", "step": -1, "evs_connected": 0, "vm_min_pu": None, "vm_max_pu": None, "violation_pu": None}
    ]  # fmt: skip
    decide_steps(controller, source, day, 3)
    (summary,) = client.get("/sites").json()
    voltages = client.get("/voltages/latest").json()
    assert summary["step"] == 2 and summary["mode"] == "normal"
    assert summary["vm_min_pu"] == voltages["min_pu"] and summary["violation_pu"] == voltages["violation_pu"]
    assert summary["evs_connected"] == sum(c["present"] for c in client.get("/chargers").json())
    moving = {"uptime_s", "input_age_s"}  # clocks
    by_path, by_query = client.get("/sites/site1/status").json(), client.get("/status?site=site1").json()
    assert {k: v for k, v in by_path.items() if k not in moving} == {
        k: v for k, v in by_query.items() if k not in moving
    }
    for path in ("/sites/site2/status", "/status?site=site2"):
        missing = client.get(path)
        assert missing.status_code == 404 and "site1" in missing.json()["detail"], path


def test_the_records_routes_say_a_bug_is_a_bug_and_an_impossible_date_is_the_callers(agent, tmp_path):
    """A programming error in a query is a 500 with a log line (not "database away"), extreme dates are a 422,
    and the charge detail records come from one query whatever their number."""
    from sqlalchemy import event

    writer, client = records_client(agent, tmp_path)
    for name in ("since", "until"):
        answer = client.get("/sessions", params={name: "0001-01-01T00:00:00Z"})
        assert answer.status_code == 422 and "1970" in answer.json()["detail"]
    assert client.get("/sessions.csv", params={"until": "9999-12-31T23:59:59Z"}).status_code == 422
    records = client.app.state.api.records
    statements = []
    event.listen(records.engine, "before_cursor_execute", lambda *args: statements.append(args[2]))
    client.get("/sessions.csv")
    assert len(statements) == 1
    records.sessions_page = lambda **_: 1 / 0  # a bug in a query
    broken = TestClient(client.app, raise_server_exceptions=False)
    assert broken.get("/sessions").status_code == 500
    writer.close()


def test_a_transaction_id_two_charge_points_recorded_is_asked_for_with_whose_it_is(agent, tmp_path):
    writer, client = records_client(agent, tmp_path)
    row = {"transaction_id": "tx0", "charge_point_id": "CP0009", "evse_id": 1, "id_token": "T", "authorized": True,
           "bidirectional": False, "started_at": datetime(2020, 8, 3, 6, tzinfo=UTC), "energy_charged_kwh": 1.0,
           "energy_discharged_kwh": 0.0}  # fmt: skip
    writer.submit("transactions", row)
    assert writer.wait_written(10)
    ambiguous = client.get("/sessions/tx0")
    assert ambiguous.status_code == 409 and "charge_point" in ambiguous.json()["detail"]
    assert client.get("/sessions/tx0", params={"charge_point": "CP0001"}).json()["charge_point_id"] == "CP0001"
    assert client.get("/sessions/tx0", params={"charge_point": "CP0009"}).json()["meter_values"] == []
    writer.close()
