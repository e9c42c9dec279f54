"""Who may charge: the idToken allow-list (`services.id_tokens`) and the gateway's answers to Authorize and
TransactionEvent. An unknown or revoked token never gets energy."""

import asyncio
import json
import stat

import numpy as np
import pytest

from cpo_agent.csms.gateway import EVSession
from services import id_tokens
from services.id_tokens import IdTokenList, TokenEntry, write_tokens
from services.schemas import Setpoints
from tests.applications.test_boundary import STAMP, clock_at, connect, gateway, send, started


def test_the_cli_adds_revokes_removes_and_lists_and_the_list_follows_the_file(tmp_path, capsys):
    path = tmp_path / "id_tokens.json"
    id_tokens.main(["--file", str(path), "add", "CARD-1"])
    id_tokens.main(["--file", str(path), "add", "CARD-2", "--type", "eMAID"])
    tokens = IdTokenList(path)
    assert (tokens.status("CARD-1"), tokens.status("CARD-2"), tokens.status("nobody")) == (
        "Accepted", "Accepted", "Invalid",
    )  # fmt: skip
    id_tokens.main(["--file", str(path), "revoke", "CARD-1"])
    assert tokens.status("CARD-1") == "Blocked"  # read again: the running CSMS sees it at once
    id_tokens.main(["--file", str(path), "remove", "CARD-2"])
    assert tokens.status("CARD-2") == "Invalid"
    capsys.readouterr()
    id_tokens.main(["--file", str(path), "list"])
    assert capsys.readouterr().out.split("\t")[:3] == ["CARD-1", "ISO14443", "Blocked"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    path.write_text("{half a file")  # an editor mid-save: the last list read stays
    assert tokens.status("CARD-1") == "Blocked"
    with pytest.raises(SystemExit):  # and the CLI says the file is broken instead of overwriting it
        id_tokens.main(["--file", str(path), "add", "CARD-3"])
    assert path.read_text() == "{half a file"
    path.unlink()
    with pytest.raises(SystemExit):
        id_tokens.main(["--file", str(path), "add", "x" * 37])


def test_authorize_answers_accepted_blocked_and_invalid():
    gw = gateway()
    write_tokens(gw.id_tokens.path, {"EV-GOOD": TokenEntry("ISO14443", "Accepted", STAMP),
                                     "EV-LOST": TokenEntry("ISO14443", "Blocked", STAMP)})  # fmt: skip
    handler, socket = connect(gw, 0)
    answers = [
        send(gw, handler, socket, [2, f"a{k}", "Authorize", {"idToken": {"idToken": token, "type": "ISO14443"}}])[0]
        for k, token in enumerate(("EV-GOOD", "EV-LOST", "EV-WHO"))
    ]
    assert [a[2]["idTokenInfo"]["status"] for a in answers] == ["Accepted", "Blocked", "Invalid"]
    assert gw.counts.authorizations == {("CP0000", "Accepted"): 1, ("CP0000", "Blocked"): 1, ("CP0000", "Invalid"): 1}


def steer(gw, power_kw):
    setpoints = Setpoints(
        epoch="e", step=0, time=clock_at().time, site="s", charger_ids=[0, 1, 2], power_kw=[power_kw] * 3,
        mode="normal", policy="test", decision_ms=0.1,
    )  # fmt: skip
    sent = []

    async def fake_send(port, handler, profile):
        sent.append((port.entry.charger_id, profile["charging_schedule"][0]["charging_schedule_period"][0]))
        return "Accepted"

    gw.smart_charging.send_profile = fake_send
    asyncio.run(gw.steer(setpoints))
    return {charger: period.get("setpoint", period.get("limit")) for charger, period in sent}


def test_an_unknown_token_never_gets_energy_and_a_revoked_one_stops_getting_it():
    gw = gateway()
    good, good_socket = connect(gw, 0)
    unknown, unknown_socket = connect(gw, 1)
    answer = send(gw, good, good_socket, [2, "g", "TransactionEvent", started(transaction="g")])[0]
    assert answer[2] == {"idTokenInfo": {"status": "Accepted"}}
    answer = send(gw, unknown, unknown_socket, [2, "u", "TransactionEvent", started(transaction="u", token="EV-WHO")])
    assert answer[0][2] == {"idTokenInfo": {"status": "Invalid"}}
    send(gw, unknown, unknown_socket, [2, "n", "TransactionEvent", started(transaction="n2", token=None)])
    telemetry = gw.telemetry(clock_at())
    assert telemetry.present.tolist() == [1, 0, 0] and telemetry.arrivals == [0]  # the agent sees only the good one
    assert steer(gw, 7.0) == {0: 7000.0, 1: 0.0}  # held at 0 W, whatever the setpoint
    assert gw.counts.limited[("CP0001", "not_authorized")] == 1
    # Revoked mid-session: the next event's token is Blocked, the agent sees the EV leave, no more energy.
    write_tokens(gw.id_tokens.path, {"EV-GOOD": TokenEntry("ISO14443", "Blocked", STAMP)})
    update = started(transaction="g", seq=2, event="Updated")
    assert (
        send(gw, good, good_socket, [2, "g2", "TransactionEvent", update])[0][2]["idTokenInfo"]["status"] == "Blocked"
    )
    telemetry = gw.telemetry(clock_at())
    assert telemetry.present.tolist() == [0, 0, 0] and telemetry.departures == [0]
    assert steer(gw, 7.0) == {0: 0.0, 1: 0.0}


def test_a_gateway_without_an_allow_list_accepts_no_token():
    gw = gateway()
    gw.id_tokens = None
    handler, socket = connect(gw, 0)
    assert send(gw, handler, socket, [2, "a", "TransactionEvent", started()])[0][2]["idTokenInfo"] == {
        "status": "Invalid"
    }
    assert isinstance(gw.ports[0].session, EVSession) and not gw.ports[0].session.authorized
    assert np.all(gw.telemetry(clock_at()).present == 0)


def test_issued_credentials_carry_an_allow_list_with_one_token_per_port(tmp_path):
    from services import charge_points

    charge_points.issue(tmp_path, range(3), external=[2], url="wss://x/ocpp", ca_file=None)
    listed = json.loads((tmp_path / "id_tokens.json").read_text())["id_tokens"]
    assert sorted(listed) == ["EV000000", "EV000001", "EV000002"]
    assert {entry["status"] for entry in listed.values()} == {"Accepted"}
    assert stat.S_IMODE((tmp_path / "id_tokens.json").stat().st_mode) == 0o600


def test_the_site_evs_over_ocpp_are_the_scenarios_that_the_clock_announces():
    """A session that states nothing over OCPP is the scenario's EV (the clock carries it), as over zenoh."""
    from dataclasses import asdict, fields

    from services.schemas import SiteEvs
    from simulator.physics.fleet import EVParameters

    assert [f.name for f in fields(EVParameters)] == list(SiteEvs.model_fields)
    small = EVParameters(capacity_kwh=40.0, min_energy_kwh=8.0, desired_energy_kwh=36.0, max_charge_kw=11.0,
                         max_discharge_kw=7.0, efficiency=0.95)  # fmt: skip
    gw = gateway()
    handler, socket = connect(gw, 0)
    send(gw, handler, socket, [2, "g", "TransactionEvent", started(transaction="g", soc=50.0)])
    announced = clock_at().model_copy(update={"ev": SiteEvs(**asdict(small))})
    gw.on_clock(announced)
    telemetry = gw.telemetry(announced)
    assert telemetry.capacity_kwh == 40.0 and telemetry.max_discharge_kw == 7.0 and telemetry.efficiency == 0.95
    assert telemetry.energy_kwh[0] == 20.0  # 50 % of the scenario's 40 kWh: the SoC read in the site's battery
    assert telemetry.ev_capacity_kwh is None  # every EV is the site's: no per-EV fields


def test_the_simulators_clock_names_its_scenarios_evs():
    from dataclasses import replace

    from simulator.physics.env import ChargingEnv
    from simulator.physics.scenario_source import ScenarioSource
    from simulator.service.site_day import SiteDay

    source = ScenarioSource("34bus", chargers=4, seed=3, steps=8)
    scenario = source.day(0)
    scenario = replace(scenario, ev=replace(scenario.ev, capacity_kwh=40.0, desired_energy_kwh=36.0))
    day = SiteDay(ChargingEnv(source.feeder, n_chargers=4), scenario, site="s", first_step=0, epoch="e")
    assert day.clock().ev.capacity_kwh == 40.0 == day.telemetry().capacity_kwh


def test_no_idtoken_reaches_a_log_line_and_an_unencodable_one_is_refused_at_the_boundary(caplog):
    """Refused tokens are logged as a pseudonym, a schema refusal names the constraint and not the value, and a
    lone surrogate (which JSON can carry and no database or log can take) is a FormatViolation."""
    gw = gateway()
    handler, socket = connect(gw, 0)
    secret, long_secret = "EV-WHO-SECRET", "S" * 300
    with caplog.at_level("WARNING", logger="csms"):
        send(gw, handler, socket, [2, "a", "Authorize", {"idToken": {"idToken": secret, "type": "ISO14443"}}])
        too_long = send(gw, handler, socket, [2, "b", "Authorize", {"idToken": {"idToken": long_secret,
                                                                                "type": "ISO14443"}}])  # fmt: skip
        raw = '[2, "c", "TransactionEvent", ' + json.dumps(started(transaction="u", token="X")).replace(
            '"X"', '"\\ud800"'
        ) + "]"  # fmt: skip
        unencodable = send(gw, handler, socket, raw)
    logged = "\n".join(record.getMessage() for record in caplog.records)
    assert secret not in logged and long_secret[:40] not in logged and "idToken #" in logged
    assert too_long[0][2] == "TypeConstraintViolation" and long_secret[:40] not in too_long[0][3]
    assert unencodable[0][:3] == [4, "c", "FormatViolation"]
    assert gw.counts.rejected[("CP0000", "unencodable_text")] == 1 and gw.ports[0].session is None
