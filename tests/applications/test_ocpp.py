"""The CSMS gateway and the emulated site, in one event loop on loopback with real TLS and the ``ocpp`` library on
both sides: profiles follow the setpoints, sessions survive disconnection, bad charge points and frames are
refused and counted. (Through the whole stack: tests/stack/test_stack.py.)"""

import asyncio
import base64
import json
import ssl
import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from ocpp.charge_point import remove_nones, serialize_as_dict, snake_to_camel_case
from ocpp.messages import Call, validate_payload
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from benchmarks.common import free_port
from cpo_agent.csms.gateway import EVSession, Gateway, SimulatedClock
from cpo_agent.csms.server import server_tls, start_server
from services import certs, charge_points
from services.id_tokens import IdTokenList
from services.ocpp.dialects import DIALECTS
from services.schemas import Clock, FleetTelemetry, Setpoints
from simulator.physics.fleet import EVParameters
from simulator.service.chargepoints import EmulatedSite

N = 6
START = datetime(2020, 8, 3, 5, 0, tzinfo=UTC)
STEP = timedelta(minutes=15)
EV = EVParameters()


@pytest.fixture(scope="module")
def issued(tmp_path_factory):
    folder = tmp_path_factory.mktemp("ocpp")
    return certs.issue(folder / "certs", [certs.CSMS_SERVER]).folder


class Harness:
    """A gateway on a free port with TLS, and an emulated site of N charge points (charger 5 left external)."""

    def __init__(self, folder, tmp_path, *, charging_only=(), rejects=(), versions=("2.1",)):
        self.port = free_port()
        self.url = f"wss://127.0.0.1:{self.port}/ocpp"
        self.ca = folder / "ocpp_ca.pem"  # what charge points trust
        self.credentials = charge_points.issue(tmp_path / "cp", range(N), external=[5], url=self.url, ca_file=self.ca)
        registry = charge_points.load_registry(tmp_path / "cp" / "registry.json")
        clock = SimulatedClock(START, step_seconds=0)
        tokens = IdTokenList(tmp_path / "cp" / "id_tokens.json")
        self.gateway = Gateway(registry, site="s", charger_bus=np.arange(N) + 1, ev=EV, clock=clock, id_tokens=tokens)
        self.tls = server_tls(folder / "csms_wss.pem", folder / "csms_wss.key")
        self.site = EmulatedSite(
            charge_points.load_site(tmp_path / "cp" / "site.json"),
            url=self.url,
            ca_file=self.ca,
            ev=EV,
            step_minutes=15,
            charging_only=charging_only,
            rejects_profiles=rejects,
            versions=versions,
        )
        self.server = None

    async def __aenter__(self):
        self.server = await start_server(self.gateway, host="127.0.0.1", port=self.port, tls=self.tls)
        await self.site.connect_all(now=START)
        return self

    async def __aexit__(self, *exc):
        await self.site.close()
        self.server.close()
        await self.server.wait_closed()

    async def step(self, t, present, energy, steps_left, power_kw, *, arrivals=(), last_power=None):
        """One step as the simulator runs it: reports, clock, telemetry, setpoints, profiles."""
        now = START + STEP * t
        telemetry = fleet(t, present, energy, steps_left, arrivals)
        await self.site.report(telemetry, np.zeros(N) if last_power is None else last_power)
        clock = Clock(epoch="e", step=t, time=now, site="s", n_steps=96, step_minutes=15)
        self.gateway.on_clock(clock)
        seen = self.gateway.telemetry(clock)
        setpoints = Setpoints(
            epoch="e", step=t, time=now, site="s", charger_ids=list(range(N)), power_kw=list(power_kw),
            mode="normal", policy="test", decision_ms=0.1,
        )  # fmt: skip
        report = await self.gateway.steer(setpoints)
        profiles = await self.site.profiles(now, timeout_s=2)
        return seen, report, profiles


def fleet(t, present, energy, steps_left, arrivals=()):
    return FleetTelemetry(
        epoch="e",
        step=t,
        time=START + STEP * t,
        site="s",
        charger_ids=np.arange(N),
        charger_bus=np.arange(N) + 1,
        present=np.array(present),
        energy_kwh=np.array(energy, dtype=float),
        steps_left=np.array(steps_left),
        arrivals=list(arrivals),
        departures=[],
        step_minutes=15,
        **EV.__dict__,
    )


PRESENT = [1, 1, 1, 0, 1, 0]
ENERGY = [20.123456789, 35.0, 60.5, 0.0, 15.25, 0.0]
LEFT = [8, 3, 40, 0, 10, 0]


def test_the_gateway_sees_what_the_site_reports_and_profiles_follow_the_setpoints(issued, tmp_path):
    async def scenario():
        async with Harness(issued, tmp_path, charging_only=[1]) as h:
            seen, report, profiles = await h.step(0, PRESENT, ENERGY, LEFT, [7.25, -5.0, -12.34567, 3.0, 0.0, 9.0],
                                                  arrivals=[0, 1, 2, 4])  # fmt: skip
            return h, seen, report, profiles

    h, seen, report, profiles = asyncio.run(scenario())
    assert seen.present.tolist() == PRESENT and seen.steps_left.tolist() == LEFT
    np.testing.assert_allclose(seen.energy_kwh, ENERGY, rtol=1e-12)  # from SoC [%], full precision
    assert seen.arrivals == [0, 1, 2, 4]
    # Charger 1 speaks 2.0.1 only: its discharge is sent as 0 W and counted; 2.1 discharges as a setpoint.
    assert report.sent == 4 and report.accepted == 4
    assert profiles == pytest.approx({0: 7.25, 1: 0.0, 2: -12.3457, 4: 0.0}, abs=1e-12)
    assert h.gateway.counts.clipped == {("CP0001", "ocpp2.0.1_no_discharge"): 1}
    assert h.gateway.counts.refused == {} and h.gateway.counts.malformed == {}


# (version, the EV offered bidirectional transfer, setpoint kW) -> the period the station must get.
PROFILE_CASES = [
    ("2.1", True, -3.3, {"setpoint": -3300.0, "operationMode": "CentralSetpoint"}),
    ("2.1", True, 11.05, {"setpoint": 11050.0, "operationMode": "CentralSetpoint"}),
    ("2.1", False, -3.3, {"limit": 0.0, "operationMode": "ChargingOnly"}),
    ("2.1", False, 7.0, {"limit": 7000.0, "operationMode": "ChargingOnly"}),
    ("2.0.1", False, -3.3, {"limit": 0.0}),
    ("2.0.1", False, 0.0, {"limit": 0.0}),
    ("2.0.1", False, 11.05, {"limit": 11050.0}),
]


@pytest.mark.parametrize(("version", "bidirectional", "power_kw", "period"), PROFILE_CASES)
def test_the_profiles_the_gateway_builds_validate_against_the_ocpp_schema(
    issued, tmp_path, version, bidirectional, power_kw, period
):
    """Authorized sessions, so that charge and discharge bodies are built (an unauthorized one is always 0 W)."""
    h = Harness(issued, tmp_path)
    port = h.gateway.ports[0]
    port.dialect, port.bidirectional = DIALECTS[f"ocpp{version}"], bidirectional
    port.session = EVSession("abc", energy_kwh=20.0, authorized=True)
    profile = h.gateway.profile(port, power_kw, step=4, seconds=900)
    request = port.dialect.set_charging_profile(profile)
    payload = snake_to_camel_case(remove_nones(serialize_as_dict(request)))
    asyncio.run(validate_payload(Call("1", "SetChargingProfile", payload), version))
    sent = payload["chargingProfile"]["chargingSchedule"][0]["chargingSchedulePeriod"]
    assert sent == [{"startPeriod": 0, **period}]
    assert payload["chargingProfile"]["transactionId"] == "abc"
    clipped = h.gateway.counts.clipped
    assert sum(clipped.values()) == (power_kw < 0 and not bidirectional)


def test_a_charge_point_that_disconnects_keeps_its_session_and_is_steered_again(issued, tmp_path):
    async def scenario():
        async with Harness(issued, tmp_path) as h:
            await h.step(0, PRESENT, ENERGY, LEFT, [5.0] * N, arrivals=[0, 1, 2, 4])
            transaction = h.gateway.ports[2].session.transaction_id
            await h.site.points[2].disconnect()
            await asyncio.sleep(0.05)
            energy = [e + 1.25 * p for e, p in zip(ENERGY, PRESENT, strict=True)]
            seen, report, profiles = await h.step(1, PRESENT, energy, [max(x - 1, 0) for x in LEFT], [5.0] * N)
            offline = (seen.present[2], h.gateway.counts.profile_failures.copy(), sorted(profiles), report.sent)
            await h.site.points[2].connect(h.url, h.site.tls, now=START + 2 * STEP)
            energy2 = [e + 2.5 * p for e, p in zip(ENERGY, PRESENT, strict=True)]
            seen2, report2, profiles2 = await h.step(2, PRESENT, energy2, [max(x - 2, 0) for x in LEFT], [4.0] * N,
                                                     last_power=np.full(N, 5.0))  # fmt: skip
            return h, transaction, offline, seen2, report2, profiles2

    h, transaction, offline, seen2, report2, profiles2 = asyncio.run(scenario())
    present_while_offline, failures, steered_while_offline, sent = offline
    assert present_while_offline == 1  # the session stays while the charge point is away
    assert failures == {("CP0002", "offline"): 1} and 2 not in steered_while_offline and sent == 3
    assert h.gateway.ports[2].session.transaction_id == transaction  # same transaction after reconnecting
    assert seen2.present[2] == 1 and seen2.energy_kwh[2] == pytest.approx(ENERGY[2] + 2.5, rel=1e-12)
    assert report2.accepted == 4 and profiles2[2] == pytest.approx(4.0)
    boots = sum(
        n for (cp, action, _), n in h.gateway.counts.requests.items() if cp == "CP0002" and action == "BootNotification"
    )
    assert boots == 1  # a reconnection is not a reboot


def test_a_rejected_profile_is_counted_and_the_site_carries_on(issued, tmp_path):
    async def scenario():
        async with Harness(issued, tmp_path, rejects=[4]) as h:
            _, report, profiles = await h.step(0, PRESENT, ENERGY, LEFT, [6.0] * N, arrivals=[0, 1, 2, 4])
            _, report2, _ = await h.step(1, PRESENT, ENERGY, LEFT, [6.0] * N)
            return h, report, profiles, report2

    h, report, profiles, report2 = asyncio.run(scenario())
    assert report.sent == 4 and report.accepted == 3 and report2.accepted == 3
    assert profiles == {0: 6.0, 1: 6.0, 2: 6.0, 4: 0.0}  # the rejecting charge point draws nothing
    assert h.gateway.counts.profile_failures == {("CP0004", "Rejected"): 2}


def test_a_step_decided_again_as_the_next_step_begins_is_not_run_as_the_next_steps_profile(issued, tmp_path):
    """A DSO cut mid-step makes the agent decide the step again; when that crosses the next step's reports, the
    stations' clocks already read the next step. Taken as the next step's profile beside other stations' fresh
    ones, two allocations each within the limit would be run together (once in CI: one step over the limit)."""

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            await h.step(0, PRESENT, ENERGY, LEFT, [5.0] * N, arrivals=[0, 1, 2, 4])
            left = [max(x - 1, 0) for x in LEFT]
            await h.site.report(fleet(1, PRESENT, ENERGY, left), np.full(N, 5.0))  # their clocks: step 1
            again = Setpoints(epoch="e", step=0, time=START, site="s", charger_ids=list(range(N)),
                              power_kw=[9.0] * N, mode="normal", policy="test", decision_ms=0.1)  # fmt: skip
            late = await h.gateway.steer(again)  # the CSMS has their step-1 reports: nothing sent
            # One built before the CSMS had the station's step-1 report, arriving after it (the other crossing):
            # its schedule covers step 0 in the station's clock, so it is not active at step 1.
            port = h.gateway.ports[0]
            port.station_clock = (START, time.monotonic())
            stale = h.gateway.profile(port, 9.0, step=0, seconds=900)
            assert await h.gateway.smart_charging.send_profile(port, port.connection, stale) == "Accepted"
            held = await h.site.profiles(START + STEP, timeout_s=0.3)  # no profile of step 1 yet: none held
            _, report, profiles = await h.step(1, PRESENT, ENERGY, left, [4.0] * N)
            return h, late, held, report, profiles

    h, late, held, report, profiles = asyncio.run(scenario())
    assert late.sent == 0 and h.gateway.counts.late_profiles == {"CP0000": 1, "CP0001": 1, "CP0002": 1, "CP0004": 1}
    assert held == {}
    assert report.accepted == 4 and profiles == {0: 4.0, 1: 4.0, 2: 4.0, 4: 4.0}
    assert h.gateway.counts.profile_failures == {}


def basic(user, password):
    return {"Authorization": "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode()}


def client_tls(ca):
    return ssl.create_default_context(cafile=str(ca))


def open_as(h, path_id, headers, version="ocpp2.0.1"):
    """A raw OCPP-J websocket to the harness's gateway (no ocpp library: frames as the test writes them)."""
    return connect(f"{h.url}/{path_id}", subprotocols=[version], additional_headers=headers, ssl=client_tls(h.ca))


def test_wrong_passwords_unknown_ids_and_missing_credentials_are_refused(issued, tmp_path):
    async def scenario():
        async with Harness(issued, tmp_path) as h:
            cred = h.credentials[5]
            statuses = []
            attempts = [
                (cred.charge_point_id, basic(cred.charge_point_id, "not-the-password")),
                ("CP9999", basic("CP9999", cred.password)),
                (cred.charge_point_id, {}),
                (cred.charge_point_id, basic("CP0004", cred.password)),
            ]
            for path_id, headers in attempts:
                with pytest.raises(InvalidStatus) as refused:
                    await open_as(h, path_id, headers)
                statuses.append(refused.value.response.status_code)
            async with open_as(h, cred.charge_point_id, basic(cred.charge_point_id, cred.password)) as ws:
                await ws.send(json.dumps([2, "1", "Heartbeat", {}]))
                answer = json.loads(await ws.recv())
            return h, statuses, answer

    h, statuses, answer = asyncio.run(scenario())
    assert statuses == [401, 401, 401, 401]  # an unknown id is not told apart from a wrong password
    refused = dict(h.gateway.counts.refused)
    # Keyed by the id claimed: CP0005's second and third failures waited; the unknown id's first did not.
    assert refused.pop("login_delayed") == 2
    assert refused == {"wrong_password": 1, "unknown_charge_point": 1, "no_credentials": 1, "wrong_username": 1}
    assert answer[0] == 3 and answer[2]["currentTime"] == "2020-08-03T05:00:00.000Z"  # the simulated clock


def test_malformed_frames_get_a_callerror_are_counted_and_the_gateway_keeps_serving(issued, tmp_path):
    frames = [
        "this is not json",
        json.dumps({"not": "a frame"}),
        json.dumps([2, "a1", "BootNotification", {"reason": 12}]),
        json.dumps([2, "a2", "TransactionEvent", {"eventType": "Started"}]),
        json.dumps([2, "a3", "NoSuchAction", {}]),
        json.dumps([7, "a4"]),
    ]

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            cred = h.credentials[5]
            answers = []
            headers = basic(cred.charge_point_id, cred.password)
            async with open_as(h, cred.charge_point_id, headers, "ocpp2.1") as ws:
                for frame in frames:
                    await ws.send(frame)
                    answers.append(json.loads(await asyncio.wait_for(ws.recv(), 5)))
                await ws.send(json.dumps([2, "ok", "Heartbeat", {}]))
                answers.append(json.loads(await ws.recv()))
                closed = False
                try:
                    await ws.send("x" * 100_000)  # beyond the frame limit: the connection is closed
                    await asyncio.wait_for(ws.recv(), 5)
                except ConnectionClosed:
                    closed = True
            _, report, _ = await h.step(0, PRESENT, ENERGY, LEFT, [2.0] * N, arrivals=[0, 1, 2, 4])
            return h, answers, closed, report

    h, answers, closed, report = asyncio.run(scenario())
    assert [a[0] for a in answers[:-1]] == [4] * len(frames)  # every bad frame: a CALLERROR
    assert [a[1] for a in answers[2:5]] == ["a1", "a2", "a3"]
    assert answers[-1][:2] == [3, "ok"] and closed
    assert sum(n for (cp, _), n in h.gateway.counts.malformed.items() if cp == "CP0005") >= 4
    assert report.accepted == 4  # the other charge points are steered as before


def test_credentials_files_carry_what_an_external_charge_point_needs(issued, tmp_path):
    h = Harness(issued, tmp_path)
    card = json.loads((tmp_path / "cp" / "5.json").read_text())
    assert set(card) == {"charge_point_id", "url", "username", "password", "ca_file"}
    assert card["url"] == f"{h.url}/CP0005" and card["username"] == "CP0005" and len(card["password"]) == 32
    assert (tmp_path / "cp" / "5.json").stat().st_mode & 0o077 == 0
    site = json.loads((tmp_path / "cp" / "site.json").read_text())
    assert [c["charger_id"] for c in site] == [0, 1, 2, 3, 4]  # the external port is not the emulated site's
    registry = (tmp_path / "cp" / "registry.json").read_text()
    assert card["password"] not in registry and all(c["password"] not in registry for c in site)
    with pytest.raises(ValueError, match="not chargers"):
        charge_points.issue(tmp_path / "x", range(3), external=[7], url=h.url, ca_file=None)


def test_the_gateway_metrics_name_every_counter_by_charge_point_and_reason(issued, tmp_path):
    from prometheus_client import generate_latest

    from cpo_agent.csms.metrics import SiteMetrics, registry_for

    async def scenario():
        async with Harness(issued, tmp_path, charging_only=[1], rejects=[4]) as h:
            await h.step(0, PRESENT, ENERGY, LEFT, [-2.0] * N, arrivals=[0, 1, 2, 4])
            return h

    h = asyncio.run(scenario())
    site = SiteMetrics("site1", h.gateway, [0.02, 0.04], {"stale_step": 1})
    text = generate_latest(registry_for([site])).decode()
    for line in (
        'v2g_ocpp_requests_total{action="SetChargingProfile",charge_point="CP0000",result="Accepted",site="site1"} 1.0',
        'v2g_ocpp_profile_failures_total{charge_point="CP0004",reason="Rejected",site="site1"} 1.0',
        'v2g_ocpp_discharge_clipped_total{charge_point="CP0001",reason="ocpp2.0.1_no_discharge",site="site1"} 1.0',
        'v2g_ocpp_charge_point_connected{charge_point="CP0005",site="site1"} 0.0',
        'v2g_ocpp_ev_sessions{site="site1"} 4.0',
        'v2g_ocpp_steer_seconds_bucket{le="0.025",site="site1"} 1.0',
        'v2g_rejected_messages_total{reason="stale_step",site="site1"} 1.0',
    ):
        assert line in text, line


def test_a_charge_point_that_never_answers_is_counted_unanswered_and_holds_up_no_one(issued, tmp_path):
    started = {
        "eventType": "Started", "timestamp": "2020-08-03T05:00:00.000Z", "triggerReason": "CablePluggedIn",
        "seqNo": 1, "transactionInfo": {"transactionId": "mute-1"},
        "meterValue": [
            {"timestamp": "2020-08-03T05:00:00.000Z", "sampledValue": [{"value": 50.0, "measurand": "SoC"}]}
        ],
    }  # fmt: skip

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            h.gateway.profile_timeout_s = 0.5
            cred = h.credentials[5]
            async with open_as(h, cred.charge_point_id, basic(cred.charge_point_id, cred.password)) as mute:
                await mute.send(json.dumps([2, "s1", "TransactionEvent", started]))
                assert json.loads(await mute.recv())[0] == 3
                for port in h.gateway.ports.values():
                    if port.connection is not None:
                        port.connection._response_timeout = 0.5
                _, report, profiles = await h.step(0, PRESENT, ENERGY, LEFT, [3.0] * N, arrivals=[0, 1, 2, 4])
                request = json.loads(await mute.recv())  # the profile it will never answer
            return h, report, profiles, request

    h, report, profiles, request = asyncio.run(scenario())
    assert request[2] == "SetChargingProfile" and request[3]["chargingProfile"]["transactionId"] == "mute-1"
    assert report.sent == 5 and report.accepted == 4 and sorted(profiles) == [0, 1, 2, 4]
    assert h.gateway.counts.profile_failures == {("CP0005", "unanswered"): 1}


def test_a_hostile_charge_point_is_refused_and_counted_and_the_others_are_steered_as_before(issued, tmp_path, caplog):
    """NaN, Infinity, 1e12 W, a garbage timestamp, a numeric MessageId, an unknown message type, then a flood of
    20 000 frames from the external charge point: each answered as OCPP-J says and counted; the flood closes
    only its own connection; the log stays short; the other charge points get their profiles every step."""
    good = {
        "eventType": "Started", "timestamp": "2020-08-03T05:00:00.000Z", "triggerReason": "CablePluggedIn",
        "seqNo": 1, "transactionInfo": {"transactionId": "hostile-1"},
        "meterValue": [{"timestamp": "2020-08-03T05:00:00.000Z", "sampledValue": [
            {"value": 50.0, "measurand": "SoC"},
            {"value": 4000.0, "measurand": "Power.Active.Import", "unitOfMeasure": {"unit": "W"}}]}],
    }  # fmt: skip
    text = json.dumps(good)
    hostile = [
        '[2, "h1", "TransactionEvent", ' + text.replace('"seqNo": 1', '"seqNo": 2').replace("50.0", "NaN") + "]",
        '[2, "h2", "TransactionEvent", ' + text.replace("4000.0", "Infinity") + "]",
        '[2, "h3", "TransactionEvent", ' + text.replace("4000.0", "1e12") + "]",
        '[2, "h4", "TransactionEvent", ' + text.replace('"2020-08-03T05:00:00.000Z"', '"yesterday"', 1) + "]",
        '[2, "h5", "StatusNotification", {"timestamp": "yesterday", "connectorStatus": "Occupied", "evseId": 1, '
        '"connectorId": 1}]',
        '[2, 42, "Heartbeat", {}]',
        '[7, "h7", "Heartbeat", {}]',
    ]

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            cred = h.credentials[5]
            headers = basic(cred.charge_point_id, cred.password)
            async with open_as(h, cred.charge_point_id, headers, "ocpp2.1") as ws:
                await ws.send(json.dumps([2, "ok", "TransactionEvent", good]))
                assert json.loads(await ws.recv())[0] == 3
                answers = []
                for frame in hostile:
                    await ws.send(frame)
                    answers.append(json.loads(await asyncio.wait_for(ws.recv(), 5)))
                first = await h.step(0, PRESENT, ENERGY, LEFT, [2.0] * N, arrivals=[0, 1, 2, 4])
                closed_by = None
                try:
                    for _ in range(20_000):
                        await ws.send('[2, "f", "Heartbeat", {}]')
                    while True:
                        await asyncio.wait_for(ws.recv(), 5)
                except ConnectionClosed as end:
                    closed_by = end.rcvd.code if end.rcvd else None
            second = await h.step(1, PRESENT, ENERGY, LEFT, [3.0] * N)
            return h, answers, first, second, closed_by

    with caplog.at_level("WARNING", logger="csms"):
        h, answers, first, second, closed_by = asyncio.run(scenario())
    codes = [a[2] for a in answers]
    assert codes == ["FormatViolation", "FormatViolation", "PropertyConstraintViolation",
                     "PropertyConstraintViolation", "PropertyConstraintViolation", "RpcFrameworkError",
                     "MessageTypeNotSupported"]  # fmt: skip
    assert [a[1] for a in answers] == ["h1", "h2", "h3", "h4", "h5", "-1", "h7"]
    session = h.gateway.ports[5].session  # the last good state stays
    assert session.transaction_id == "hostile-1" and session.power_kw == pytest.approx(4.0)
    assert session.energy_kwh == pytest.approx(0.5 * EV.capacity_kwh)
    # Step 0: its profile goes out and is never answered; step 1: it is offline (the flood closed it).
    for (_, report, profiles), power, sent in ((first, 2.0, 5), (second, 3.0, 4)):
        assert report.sent == sent and report.accepted == 4
        assert all(profiles[c] == pytest.approx(power) for c in (0, 1, 2, 4))
    assert closed_by == 1008 and h.gateway.counts.closed[("CP0005", "rate_limited")] == 1
    rejected = h.gateway.counts.rejected
    assert rejected[("CP0005", "non_finite_number")] == 2 and rejected[("CP0005", "rate_limited")] >= 200
    assert max(np.abs(h.gateway.metered(clock_of(1)).power_kw)) <= h.gateway.rating_kw * 1.1
    assert len(caplog.records) < 40  # 20 000 frames, a few dozen lines


def clock_of(step):
    return Clock(epoch="e", step=step, time=START + STEP * step, site="s", n_steps=96, step_minutes=15)


def test_a_client_without_an_ocpp_subprotocol_is_refused_and_counted(issued, tmp_path):
    async def scenario():
        async with Harness(issued, tmp_path) as h:
            cred = h.credentials[5]
            with pytest.raises(InvalidStatus) as refused:
                await open_as(h, cred.charge_point_id, basic(cred.charge_point_id, cred.password), "chat")
            return h, refused.value.response.status_code

    h, status = asyncio.run(scenario())
    assert status == 400 and h.gateway.counts.refused == {"no_ocpp_subprotocol": 1}


def test_the_csms_offers_tls_1_2_with_aead_suites_only(issued):
    context = server_tls(issued / "csms_wss.pem", issued / "csms_wss.key")
    suites = {c["name"] for c in context.get_ciphers() if c["protocol"] == "TLSv1.2"}
    assert suites and all("GCM" in s or "CHACHA20" in s for s in suites), suites


class ClockedStation:
    """An independent 2.1 station on the external port (the ``ocpp`` library's charge point side): it sets its
    clock from BootNotification and lets it run at wall rate, announces an EV of +-11 kW, and applies a profile
    only if its schedule is active in its own clock when it arrives."""

    def __init__(self, h):
        self.h, self.profiles, self.clock = h, [], None

    def now(self):
        import time

        stamp, at = self.clock
        return stamp + timedelta(seconds=time.monotonic() - at)

    async def start(self):
        import time

        from ocpp.routing import on
        from ocpp.v21 import ChargePoint, call, call_result

        outer = self

        class Station(ChargePoint):
            @on("SetChargingProfile")
            def on_profile(self, evse_id, charging_profile, **_):
                schedule = charging_profile["charging_schedule"][0]
                start = datetime.fromisoformat(schedule["start_schedule"].replace("Z", "+00:00"))
                now = outer.now()
                active = start <= now < start + timedelta(seconds=schedule["duration"])
                outer.profiles.append((active, schedule["charging_schedule_period"][0]))
                return call_result.SetChargingProfile(status="Accepted" if active else "Rejected")

        cred = self.h.credentials[5]
        self.ws = await open_as(self.h, cred.charge_point_id, basic(cred.charge_point_id, cred.password), "ocpp2.1")
        self.cp = Station(cred.charge_point_id, self.ws)
        self.task = asyncio.ensure_future(self.cp.start())
        boot = await self.cp.call(call.BootNotification(charging_station={"model": "m", "vendor_name": "v"},
                                                        reason="PowerUp"))  # fmt: skip
        self.clock = (datetime.fromisoformat(boot.current_time.replace("Z", "+00:00")), time.monotonic())
        stamp = self.now().isoformat()
        soc = [{"timestamp": stamp, "sampled_value": [{"value": 40.0, "measurand": "SoC"}]}]
        await self.cp.call(call.TransactionEvent(event_type="Started", timestamp=stamp, trigger_reason="CablePluggedIn",
                                                 seq_no=1, transaction_info={"transaction_id": "clocked"},
                                                 meter_value=soc, id_token={"id_token": "EV000005",
                                                                            "type": "ISO14443"}))  # fmt: skip
        needs = {"requested_energy_transfer": "AC_BPT", "departure_time": (self.now() + timedelta(hours=8)).isoformat(),
                 "v2x_charging_parameters": {"max_charge_power": 11_000.0, "max_discharge_power": 11_000.0},
                 "ac_charging_parameters": {"energy_amount": 30_000, "ev_min_current": 6, "ev_max_current": 16,
                                            "ev_max_voltage": 400}}  # fmt: skip
        await self.cp.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs))

    async def stop(self):
        await self.ws.close()
        await asyncio.gather(self.task, return_exceptions=True)


def test_profiles_are_active_in_the_stations_own_clock_and_within_the_evs_announced_limits(issued, tmp_path):
    """The replay runs 15 simulated minutes per step in milliseconds; a station whose clock was set at boot and
    runs at wall rate still finds every profile active on arrival, and never a setpoint beyond +-11 kW."""
    setpoints = [20.0, -20.0, 5.0, -5.0, 22.0, 0.0] * 3

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            station = ClockedStation(h)
            await station.start()
            for t, power in enumerate(setpoints):
                await h.step(t, PRESENT, ENERGY, LEFT, [power] * N, arrivals=[0, 1, 2, 4] if t == 0 else ())
            await station.stop()
            return h, station

    h, station = asyncio.run(scenario())
    session = h.gateway.ports[5].session
    assert (session.max_charge_kw, session.max_discharge_kw, session.energy_amount_kwh) == (11.0, 11.0, 30.0)
    assert len(station.profiles) == len(setpoints)
    assert all(active for active, _ in station.profiles)  # every one active in the station's clock
    sent = [period["setpoint"] / 1000.0 for _, period in station.profiles]
    assert sent == [min(max(p, -11.0), 11.0) for p in setpoints]
    limited = h.gateway.counts.limited
    assert limited[("CP0005", "ev_max_charge")] == 6 and limited[("CP0005", "ev_max_discharge")] == 3
    assert limited[("CP0005", "evse_rating")] == 0  # 22 kW is the rating itself
    # The emulated stations, whose clock is the simulated one, found theirs active too: 4 profiles every step.
    assert h.gateway.counts.profile_failures == {}


def test_a_site_mixing_ocpp_1_6_2_0_1_and_2_1_is_seen_and_steered_in_each_version(issued, tmp_path):
    """Chargers 0 and 3 speak 1.6 (Start/StopTransaction, MeterValues, a TxProfile with one schedule), 1 and 4
    2.0.1, 2 and 5 2.1. The gateway's telemetry equals what each reported; 1.6 is never asked to discharge unless
    configured (clipped at 0 W and counted)."""

    async def scenario():
        async with Harness(issued, tmp_path, versions=("1.6", "2.0.1", "2.1")) as h:
            seen, report, profiles = await h.step(0, PRESENT, ENERGY, LEFT, [6.5, -4.0, -3.0, 2.0, -8.0, 1.0],
                                                  arrivals=[0, 1, 2, 4])  # fmt: skip
            clipped = dict(h.gateway.counts.clipped)
            energy = [e + 1.5 * p for e, p in zip(ENERGY, PRESENT, strict=True)]
            seen2, report2, profiles2 = await h.step(1, PRESENT, energy, LEFT, [-5.0] * N,
                                                     last_power=np.array([6.5, 0, -3.0, 0, 0, 0]))  # fmt: skip
            return h, seen, report, profiles, seen2, report2, profiles2, clipped

    h, seen, report, profiles, seen2, _, profiles2, clipped = asyncio.run(scenario())
    assert [h.gateway.ports[c].version for c in range(5)] == ["ocpp1.6", "ocpp2.0.1", "ocpp2.1", "ocpp1.6", "ocpp2.0.1"]
    assert seen.present.tolist() == PRESENT and seen.arrivals == [0, 1, 2, 4]
    np.testing.assert_allclose(seen.energy_kwh, ENERGY, rtol=1e-6)  # 1.6's SoC arrives as a decimal string
    assert report.sent == report.accepted == 4
    assert profiles == pytest.approx({0: 6.5, 1: 0.0, 2: -3.0, 4: 0.0})
    assert clipped == {("CP0001", "ocpp2.0.1_no_discharge"): 1, ("CP0004", "ocpp2.0.1_no_discharge"): 1}
    assert seen2.energy_kwh[0] == pytest.approx(ENERGY[0] + 1.5, rel=1e-6)
    assert h.gateway.metered(clock_of(1)).power_kw[0] == pytest.approx(6.5)  # the 1.6 MeterValues' power
    assert profiles2[0] == 0.0 and profiles2[2] == pytest.approx(-5.0)
    assert h.gateway.counts.clipped[("CP0000", "ocpp1.6_no_discharge")] == 1
    assert h.gateway.counts.rejected == {} and h.gateway.counts.malformed == {}
    transaction = h.gateway.ports[0].session.transaction_id
    assert transaction.isdigit()  # the CSMS numbered the 1.6 transaction


def test_the_1_6_profile_the_gateway_builds_validates_against_the_1_6_schema(issued, tmp_path):
    from ocpp import v16

    h = Harness(issued, tmp_path)
    port = h.gateway.ports[0]
    port.dialect = DIALECTS["ocpp1.6"]
    port.session = EVSession("17", energy_kwh=20.0, authorized=True)
    limits = []
    for power_kw in (-3.3, 0.0, 11.05):
        profile = h.gateway.profile(port, power_kw, step=4, seconds=900)
        request = v16.call.SetChargingProfile(connector_id=1, cs_charging_profiles=profile)
        payload = snake_to_camel_case(remove_nones(serialize_as_dict(request)))
        asyncio.run(validate_payload(Call("1", "SetChargingProfile", payload), "1.6"))
        assert payload["csChargingProfiles"]["transactionId"] == 17
        limits.append(payload["csChargingProfiles"]["chargingSchedule"]["chargingSchedulePeriod"][0]["limit"])
    assert limits == [0.0, 0.0, 11050.0]  # no discharge to 1.6 unless the vendor convention is enabled
    port.bidirectional = True  # CSMS_OCPP16_DISCHARGE: a negative limit
    assert h.gateway.profile(port, -3.3, step=5, seconds=900)["charging_schedule"]["charging_schedule_period"] == [
        {"start_period": 0, "limit": -3300.0}
    ]


def test_the_evse_rating_is_asked_of_the_station_and_setpoints_stay_within_it(issued, tmp_path):
    """After BootNotification the CSMS asks GetVariables EVSE.Power (MaxSet); a station rated 7.4 kW gets no more,
    the emulated ones report their 22 kW, and one that answers with an error keeps the site's rating."""
    boot = {"chargingStation": {"model": "m", "vendorName": "v"}, "reason": "PowerUp"}
    started = {
        "eventType": "Started", "timestamp": "2020-08-03T05:00:00.000Z", "triggerReason": "Authorized", "seqNo": 1,
        "transactionInfo": {"transactionId": "rated"}, "idToken": {"idToken": "EV000005", "type": "ISO14443"},
        "meterValue": [{"timestamp": "2020-08-03T05:00:00.000Z",
                        "sampledValue": [{"value": 40.0, "measurand": "SoC"}]}],
    }  # fmt: skip

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            cred = h.credentials[5]
            async with open_as(h, cred.charge_point_id, basic(cred.charge_point_id, cred.password), "ocpp2.1") as ws:
                await ws.send(json.dumps([2, "b", "BootNotification", boot]))
                frames = [json.loads(await asyncio.wait_for(ws.recv(), 5)) for _ in range(2)]
                ask = next(f for f in frames if f[0] == 2)
                rating = {"attributeStatus": "Accepted", "attributeValue": "7400",
                          "component": {"name": "EVSE", "evse": {"id": 1}}, "variable": {"name": "Power"}}  # fmt: skip
                result = {"getVariableResult": [rating]}
                await ws.send(json.dumps([3, ask[1], result]))
                await ws.send(json.dumps([2, "s", "TransactionEvent", started]))
                assert json.loads(await ws.recv())[0] == 3
                step = asyncio.ensure_future(h.step(0, PRESENT, ENERGY, LEFT, [20.0] * N, arrivals=[0, 1, 2, 4]))
                profile = json.loads(await asyncio.wait_for(ws.recv(), 5))
                await ws.send(json.dumps([3, profile[1], {"status": "Accepted"}]))
                await step
            return h, ask, profile

    h, ask, profile = asyncio.run(scenario())
    assert ask[2] == "GetVariables" and ask[3]["getVariableData"][0]["variable"]["name"] == "Power"
    assert h.gateway.ports[5].rating_kw == 7.4
    assert all(h.gateway.ports[c].rating_kw == 22.0 for c in range(5))  # the emulated stations' own answer
    period = profile[3]["chargingProfile"]["chargingSchedule"][0]["chargingSchedulePeriod"][0]
    assert period["limit"] == 7400.0 and h.gateway.counts.limited[("CP0005", "evse_rating")] == 1


@pytest.mark.parametrize("answer", ["NaN", "1e12", "abc", "-5", "0"])
def test_an_implausible_rating_answer_keeps_the_sites_rating(issued, tmp_path, answer):
    class Station:
        dialect, port = DIALECTS["ocpp2.1"], None

        async def call(self, request, suppress=True, **_):
            rating = {"attribute_status": "Accepted", "attribute_value": answer}
            return type("Answer", (), {"get_variable_result": [rating]})()

    h = Harness(issued, tmp_path)
    port = h.gateway.ports[5]
    asyncio.run(h.gateway.provisioning.read_rating(port, Station()))
    assert port.rating_kw is None and h.gateway.provisioning.port_rating_kw(port) == h.gateway.rating_kw
    assert h.gateway.counts.requests[("CP0005", "GetVariables", "rating_unknown")] == 1


def test_a_charge_point_cannot_take_over_another_stations_transaction(issued, tmp_path):
    """The attack of the trust issue: the external charge point (CP0005) sends a TransactionEvent with CP0002's
    transaction id and an energy register of 5e10 Wh, then a MeterValues-free Ended of it. Both are refused with
    a CALLERROR (SecurityError), counted, and change nothing: CP0002's session stays its own, its next updates and
    its Ended are taken (no "register decreased"), and it is steered every step."""

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            await h.step(0, PRESENT, ENERGY, LEFT, [2.0] * N, arrivals=[0, 1, 2, 4])
            victim = h.gateway.ports[2].session
            forged = {
                "eventType": "Updated", "timestamp": "2020-08-03T05:01:00.000Z", "triggerReason": "MeterValuePeriodic",
                "seqNo": 99, "transactionInfo": {"transactionId": victim.transaction_id},
                "meterValue": [{"timestamp": "2020-08-03T05:01:00.000Z", "sampledValue": [
                    {"value": 5e10, "measurand": "Energy.Active.Import.Register"}]}],
            }  # fmt: skip
            info = {"transactionId": victim.transaction_id, "stoppedReason": "Local"}
            ended = forged | {
                "eventType": "Ended",
                "seqNo": 100,
                "triggerReason": "EVDeparted",
                "transactionInfo": info,
            }
            cred = h.credentials[5]
            async with open_as(h, cred.charge_point_id, basic(cred.charge_point_id, cred.password), "ocpp2.1") as ws:
                answers = []
                for k, payload in enumerate((forged, ended)):
                    await ws.send(json.dumps([2, f"x{k}", "TransactionEvent", payload]))
                    answers.append(json.loads(await asyncio.wait_for(ws.recv(), 5)))
            after = (victim.transaction_id, victim.import_wh, h.gateway.ports[2].session is victim)
            steps = [await h.step(t, PRESENT, ENERGY, LEFT, [3.0] * N, last_power=np.full(N, 2.0)) for t in (1, 2)]
            return h, victim, answers, after, steps

    h, victim, answers, after, steps = asyncio.run(scenario())
    assert [(a[0], a[2]) for a in answers] == [(4, "SecurityError"), (4, "SecurityError")]
    assert h.gateway.counts.rejected[("CP0005", "foreign_transaction")] == 2
    assert after[0] == victim.transaction_id and after[1] < 1e9 and after[2]  # nothing of the forgery stuck
    assert h.gateway.ports[5].session is None  # the attacker opened nothing either
    for _, report, profiles in steps:
        assert report.accepted == report.sent and profiles[2] == pytest.approx(3.0)
    assert not any(reason == "register_decreased" for (_, reason) in h.gateway.counts.rejected)
    assert h.gateway.ports[2].session is victim and victim.import_wh > 0


def test_a_flood_of_wrong_passwords_locks_out_neither_the_real_station_nor_the_others(issued, tmp_path):
    """The throttle cannot be turned on others: a wrong-password loop in CP0005's name and a scan of unknown ids
    from the same address delay only those refusals (at most ``max_pending_logins`` wait at once: the rest get
    429), while CP0005 itself, with its password, and every other station connect at once."""
    import time as clock

    async def scenario():
        async with Harness(issued, tmp_path) as h:
            h.server.close()
            await h.server.wait_closed()
            h.server = await start_server(h.gateway, host="127.0.0.1", port=h.port, tls=h.tls, max_pending_logins=2)
            cred = h.credentials[5]

            async def attempt(path_id, headers):
                try:
                    async with open_as(h, path_id, headers):
                        return 101
                except InvalidStatus as refused:
                    return refused.response.status_code

            wrong = basic(cred.charge_point_id, "guess")
            for _ in range(3):  # the id's delay grows: 0, 0.25, 0.5 s
                await attempt(cred.charge_point_id, wrong)
            flood = [asyncio.create_task(attempt(cred.charge_point_id, wrong)) for _ in range(6)]
            flood += [asyncio.create_task(attempt(f"CP9{k:03d}", basic(f"CP9{k:03d}", "x"))) for k in range(4)]
            await asyncio.sleep(0.05)
            started = clock.monotonic()
            real = await attempt(cred.charge_point_id, basic(cred.charge_point_id, cred.password))
            others = [
                await attempt(c.charge_point_id, basic(c.charge_point_id, c.password))
                for c in (h.credentials[0], h.credentials[1])
            ]
            waited = clock.monotonic() - started
            return h, real, others, waited, await asyncio.gather(*flood)

    h, real, others, waited, flood = asyncio.run(scenario())
    assert real == 101 and others == [101, 101] and waited < 1.0  # nobody with the right password waits
    assert set(flood) <= {401, 429} and 429 in flood  # the cap: at most 2 refusals wait at once
    refused = h.gateway.counts.refused
    assert refused["login_overload"] == flood.count(429) and refused["wrong_password"] == 9
