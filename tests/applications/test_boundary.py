"""The charge-point boundary (`services.ocpp.framing`, `services.ocpp.plausibility`, `Gateway.receive`): every frame
a charge point can send, hostile ones included, is answered as OCPP-J says, counted, and leaves the site's state
valid. Property-based (Hypothesis) fuzzing drives the gateway's own receive path with thousands of frames; the
real-connection cases (flood, subprotocol, hostile values next to a stepping site) are in
tests/applications/test_ocpp.py."""

import asyncio
import json
import logging
import math
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from ocpp.routing import create_route_map

from cpo_agent.csms.gateway import Gateway, SimulatedClock
from cpo_agent.csms.handlers import HANDLERS
from cpo_agent.csms.limits import LoginThrottle, LogLimiter, TokenBucket
from services.charge_points import RegistryEntry
from services.id_tokens import IdTokenList, TokenEntry, write_tokens
from services.ocpp.dialects import DIALECTS
from services.ocpp.framing import Refusal, check_schema, parse_frame
from services.ocpp.plausibility import Plausibility
from services.schemas import Clock, Setpoints
from simulator.physics.fleet import EVParameters

START = datetime(2020, 8, 3, 5, 0, tzinfo=UTC)
EV = EVParameters()
STAMP = "2020-08-03T05:00:00.000Z"


class FakeSocket:
    """What the ocpp library and the gateway send on a connection, recorded."""

    def __init__(self):
        self.sent: list[list] = []

    async def send(self, message):
        self.sent.append(json.loads(message))

    async def recv(self):  # the gateway reads frames itself; the library never calls this here
        raise AssertionError("not used")


HANDLED_21 = DIALECTS["ocpp2.1"].handled


def gateway(n=3):
    registry = {f"CP{k:04d}": RegistryEntry(k, f"CP{k:04d}", "salt", "x") for k in range(n)}
    clock = SimulatedClock(START, step_seconds=0)
    tokens = Path(tempfile.mkdtemp()) / "id_tokens.json"
    write_tokens(tokens, {"EV-GOOD": TokenEntry("ISO14443", "Accepted", STAMP)})
    gw = Gateway(registry, site="s", charger_bus=np.arange(n) + 1, ev=EV, clock=clock, id_tokens=IdTokenList(tokens))
    gw.on_clock(clock_at())  # the CSMS knows the time (a first clock message came)
    return gw


def connect(gw, charger, version="ocpp2.1"):
    port = gw.ports[charger]
    socket = FakeSocket()
    handler = HANDLERS[version](port.entry.charge_point_id, socket, response_timeout=1)
    handler.gateway, handler.port, handler.dialect = gw, port, DIALECTS[version]
    port.connection, port.dialect = handler, DIALECTS[version]
    return handler, socket


def send(gw, handler, socket, frame):
    raw = frame if isinstance(frame, str) else json.dumps(frame)
    before = len(socket.sent)
    asyncio.run(gw.receive(handler, socket, raw))
    return socket.sent[before:]


def started(
    transaction="t1", soc=50.0, power=None, timestamp=STAMP, register=None, seq=1, event="Started", token="EV-GOOD"
):
    samples = [{"value": soc, "measurand": "SoC"}]
    if power is not None:
        samples.append({"value": power, "measurand": "Power.Active.Import", "unitOfMeasure": {"unit": "W"}})
    if register is not None:
        samples.append({"value": register, "measurand": "Energy.Active.Import.Register"})
    return {
        "eventType": event,
        "timestamp": timestamp,
        "triggerReason": "CablePluggedIn",
        "seqNo": seq,
        "transactionInfo": {"transactionId": transaction},
        "meterValue": [{"timestamp": timestamp, "sampledValue": samples}],
        **({"idToken": {"idToken": token, "type": "ISO14443"}} if token else {}),
    }


def with_export(frame, wh):
    """The frame with an export (V2G) energy register reading added."""
    frame["meterValue"][0]["sampledValue"].append({"value": wh, "measurand": "Energy.Active.Export.Register"})
    return frame


def clock_at(step=0):
    return Clock(epoch="e", step=step, time=START + timedelta(minutes=15 * step), site="s", n_steps=96, step_minutes=15)


def test_the_handled_actions_are_the_handlers_route_map():
    gw = gateway()
    for version, cls in HANDLERS.items():
        handler = cls("CP0000", FakeSocket(), response_timeout=1)
        handler.gateway, handler.port, handler.dialect = gw, gw.ports[0], DIALECTS[version]
        assert set(create_route_map(handler)) == set(DIALECTS[version].handled), version


# One case per rule: the frame, the error code it must get (None: no answer at all), the reason counted.
CASES = [
    ("not json", "FormatViolation", "not_json"),
    ('[2, "n1", "TransactionEvent", {"x": NaN}]', "FormatViolation", "non_finite_number"),
    ('[2, "n2", "Heartbeat", {"x": Infinity}]', "FormatViolation", "non_finite_number"),
    ('[2, "n3", "Heartbeat", {"x": 1e999}]', "FormatViolation", "non_finite_number"),
    ([2, 17, "Heartbeat", {}], "RpcFrameworkError", "bad_message_id"),
    ([2, "x" * 37, "Heartbeat", {}], "RpcFrameworkError", "bad_message_id"),
    ([7, "m1"], "MessageTypeNotSupported", "unknown_message_type"),
    ({"not": "a frame"}, "RpcFrameworkError", "not_a_frame"),
    ([2], "RpcFrameworkError", "not_a_frame"),
    ([2, "c1", "Heartbeat"], "RpcFrameworkError", "wrong_element_count"),
    ([2, "c2", "Heartbeat", {}, "extra"], "RpcFrameworkError", "wrong_element_count"),
    ([2, "c3", "NoSuchAction", {}], "NotSupported", "not_supported"),
    ([2, "c4", "Reset", {"type": "Immediate"}], "NotImplemented", "not_implemented"),
    ([2, "c5", "BootNotification", {"reason": "PowerUp"}], "OccurrenceConstraintViolation", "schema_required"),
    ([2, "c5", "BootNotification", {"reason": 12, "chargingStation": {"model": "m", "vendorName": "v"}}],
     "TypeConstraintViolation", "schema_type"),
    ([2, "c5", "BootNotification", {"reason": "Bored", "chargingStation": {"model": "m", "vendorName": "v"}}],
     "PropertyConstraintViolation", "schema_enum"),
    ([2, "c6", "StatusNotification", {"timestamp": "yesterday", "connectorStatus": "Occupied", "evseId": 1,
                                      "connectorId": 1}], "PropertyConstraintViolation", "bad_timestamp"),
    ([2, "c7", "TransactionEvent", started(timestamp="yesterday")], "PropertyConstraintViolation", "bad_timestamp"),
    ([2, "c8", "TransactionEvent", started(timestamp="2031-01-01T00:00:00Z")], "PropertyConstraintViolation",
     "implausible_timestamp"),
    ([2, "c9", "TransactionEvent", started(timestamp="2020-08-03")], "PropertyConstraintViolation", "bad_timestamp"),
    ([2, "d1", "TransactionEvent", started(soc=150.0)], "PropertyConstraintViolation", "soc_out_of_range"),
    ([2, "d2", "TransactionEvent", started(soc=-1.0)], "PropertyConstraintViolation", "soc_out_of_range"),
    ([2, "d3", "TransactionEvent", started(power=1e12)], "PropertyConstraintViolation", "power_out_of_range"),
    ([2, "d4", "TransactionEvent", started(power=-30_000.0)], "PropertyConstraintViolation", "power_out_of_range"),
    ([2, "d5", "TransactionEvent", started(register=-5.0)], "PropertyConstraintViolation", "register_out_of_range"),
    ([2, "d6", "TransactionEvent", started(seq=2**40)], "PropertyConstraintViolation", "implausible_seq_no"),
    ([2, "d7", "TransactionEvent", started(seq=-1)], "PropertyConstraintViolation", "schema_minimum"),  # 2.1 says so
    ([2, "d8", "TransactionEvent", with_export(started(), 1e15)], "PropertyConstraintViolation",
     "register_out_of_range"),
    ([3, 5, {}], None, "bad_message_id"),  # a CALLRESULT is never answered, not even when broken
    ([6, "s1", "NotifyPeriodicEventStream", {}], None, None),  # 2.1 SEND: never answered
    ([5, "e1", "InternalError", "oops", {}], None, None),  # 2.1 CALLRESULTERROR: never answered
]  # fmt: skip


@pytest.mark.parametrize(("frame", "code", "reason"), CASES)
def test_each_rule_answers_with_the_code_ocpp_j_names_and_counts_the_reason(frame, code, reason):
    gw = gateway()
    handler, socket = connect(gw, 0)
    answers = send(gw, handler, socket, frame)
    if code is None:
        assert answers == []
    else:
        assert len(answers) == 1 and answers[0][0] == 4 and answers[0][2] == code, answers
        readable = isinstance(frame, list) and len(frame) > 1 and isinstance(frame[1], str) and len(frame[1]) <= 36
        if isinstance(frame, str):  # broken JSON: the MessageId is still read from the frame's head
            expected = frame.split('"')[1] if frame.startswith("[2,") else "-1"
        else:
            expected = frame[1] if readable else "-1"
        assert answers[0][1] == expected
    if reason is not None:
        assert gw.counts.rejected == {("CP0000", reason): 1}
    assert gw.ports[0].session is None  # nothing refused reached a handler


def test_a_csms_that_does_not_know_the_time_yet_checks_timestamps_for_form_only():
    """Restarted mid-day, before its first clock message, the CSMS's clock is only the replay's start: a station's
    current timestamp must not be refused as implausible then (its form still is checked)."""
    registry = {"CP0000": RegistryEntry(0, "CP0000", "salt", "x")}
    gw = Gateway(registry, site="s", charger_bus=np.arange(1) + 1, ev=EV, clock=SimulatedClock(START, step_seconds=0))
    handler, socket = connect(gw, 0)
    later = (START + timedelta(hours=9)).isoformat().replace("+00:00", "Z")
    status = {"timestamp": later, "connectorStatus": "Occupied", "evseId": 1, "connectorId": 1}
    assert send(gw, handler, socket, [2, "a", "StatusNotification", status])[0][0] == 3
    status["timestamp"] = "yesterday"
    assert send(gw, handler, socket, [2, "b", "StatusNotification", status])[0][2] == "PropertyConstraintViolation"


def test_a_station_stamp_at_the_calendars_end_before_the_first_clock_stops_no_other_stations_steering():
    """Before its first clock message the CSMS checks timestamps for form only, so a station may state the last
    second of year 9999. Advancing that clock by a step (whether the step is over for it) or by the seconds since
    (its clock now) must not overflow: that raised in the steering of the whole site."""
    registry = {f"CP{k:04d}": RegistryEntry(k, f"CP{k:04d}", "salt", "x") for k in range(2)}
    tokens = Path(tempfile.mkdtemp()) / "id_tokens.json"
    write_tokens(tokens, {"EV-GOOD": TokenEntry("ISO14443", "Accepted", STAMP)})
    gw = Gateway(registry, site="s", charger_bus=np.arange(2) + 1, ev=EV, clock=SimulatedClock(START, step_seconds=0),
                 id_tokens=IdTokenList(tokens))  # fmt: skip
    for charger, stamp in ((0, "9999-12-31T23:59:59Z"), (1, STAMP)):
        handler, socket = connect(gw, charger)
        frame = [2, "a", "TransactionEvent", started(transaction=f"t{charger}", timestamp=stamp)]
        assert send(gw, handler, socket, frame)[0][0] == 3
    gw.on_clock(clock_at(0))
    stamp, _ = gw.ports[0].station_clock
    gw.ports[0].station_clock = (stamp, time.monotonic() - 5.0)  # five seconds since it came
    gw.smart_charging.profile_timeout_s = 0.05  # the fake sockets never answer
    setpoints = Setpoints(epoch="e", step=0, time=START, site="s", charger_ids=[0, 1], power_kw=[5.0, 5.0],
                          mode="normal", policy="test", decision_ms=0.1)  # fmt: skip
    report = asyncio.run(gw.steer(setpoints))
    assert report.sent == 2 and gw.counts.late_profiles == {}


def test_a_2_0_1_connection_does_not_know_the_2_1_message_types():
    gw = gateway()
    handler, socket = connect(gw, 0, "ocpp2.0.1")
    assert send(gw, handler, socket, [6, "s1", "NotifyPeriodicEventStream", {}])[0][2] == "MessageTypeNotSupported"


def test_a_refused_value_leaves_the_last_good_state_and_the_telemetry_valid():
    gw = gateway()
    handler, socket = connect(gw, 1)
    ok = send(gw, handler, socket, [2, "a", "TransactionEvent", started(soc=40.0, power=7000.0, register=100.0)])
    assert ok[0][0] == 3
    before = (gw.ports[1].session.energy_kwh, gw.ports[1].session.power_kw)
    for bad in (
        '[2, "b", "TransactionEvent", ' + json.dumps(started(soc=40.0, seq=2)).replace("40.0", "NaN") + "]",
        [2, "c", "TransactionEvent", started(soc=40.0, power=1e12, seq=3, event="Updated")],
        [2, "d", "TransactionEvent", started(soc=40.0, register=50.0, seq=4, event="Updated")],  # register went back
        [2, "e", "MeterValues", {"evseId": 1, "meterValue": [{"timestamp": STAMP, "sampledValue": [
            {"value": 7.0, "measurand": "Power.Active.Import", "unitOfMeasure": {"unit": "W", "multiplier": 400}}]}]}],
    ):  # fmt: skip
        answer = send(gw, handler, socket, bad)
        assert answer[0][0] == 4, answer
    assert (gw.ports[1].session.energy_kwh, gw.ports[1].session.power_kw) == before
    assert gw.telemetry(clock_at()).energy_kwh[1] == pytest.approx(0.4 * EV.capacity_kwh)
    assert gw.metered(clock_at()).power_kw[1] == pytest.approx(7.0)
    reasons = {reason for (_, reason) in gw.counts.rejected}
    assert reasons == {"non_finite_number", "power_out_of_range", "register_decreased", "implausible_multiplier"}


def test_state_a_charge_point_left_behind_cannot_make_the_site_telemetry_invalid():
    """Defence in depth: were a NaN or 1e12 to get past the boundary, the published messages stay valid."""
    gw = gateway()
    handler, socket = connect(gw, 2)
    send(gw, handler, socket, [2, "a", "TransactionEvent", started()])
    gw.ports[2].session.energy_kwh, gw.ports[2].session.power_kw = math.nan, 1e12
    telemetry, metered = gw.telemetry(clock_at()), gw.metered(clock_at())
    assert 0 <= telemetry.energy_kwh[2] <= EV.capacity_kwh
    assert abs(metered.power_kw[2]) <= gw.rating_kw * 1.1


# -- fuzzing ------------------------------------------------------------------------------------------------------

hostile_numbers = st.one_of(
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([1e12, -1e12, 1e308, -0.0, 150.0, -1.0, 0.0, 100.0, 22_000.0, 25_000.0]),
    st.integers(min_value=-(10**20), max_value=10**20),
)
hostile_timestamps = st.one_of(
    st.just(STAMP),
    st.sampled_from(["yesterday", "", "2020-08-03", "2020-13-45T99:99:99Z", "2020-08-03T05:00:00", "0000-00-00T"]),
    st.datetimes(min_value=datetime(1, 1, 2), max_value=datetime(9999, 12, 30)).map(lambda d: d.isoformat() + "Z"),
)
scalars = st.one_of(st.none(), st.booleans(), hostile_numbers, st.text(max_size=20), hostile_timestamps)
json_values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=12), inner, max_size=4)),
    max_leaves=12,
)


def mostly(plausible, hostile):
    """Three draws in four plausible, so that frames also reach the handlers, not only the refusals."""
    return st.integers(0, 3).flatmap(lambda k: hostile if k == 0 else plausible)


@st.composite
def transaction_events(draw):
    payload = started(
        transaction=draw(st.sampled_from(["t1", "t2", "t3"])),
        soc=draw(mostly(st.floats(0, 100), hostile_numbers)),
        power=draw(st.one_of(st.none(), mostly(st.floats(-22_000, 22_000), hostile_numbers))),
        timestamp=draw(mostly(st.just(STAMP), hostile_timestamps)),
        register=draw(st.one_of(st.none(), mostly(st.floats(0, 1e6), hostile_numbers))),
        seq=draw(st.integers(min_value=0, max_value=5)),
        event=draw(st.sampled_from(["Started", "Updated", "Ended"])),
    )
    if draw(st.integers(0, 3)) == 0:  # a field replaced by anything at all
        key = draw(st.sampled_from(sorted(payload)))
        payload[key] = draw(json_values)
    message_id = draw(mostly(st.text(min_size=1, max_size=36), json_values))
    return [2, message_id, "TransactionEvent", payload]


frames = st.one_of(
    transaction_events(),
    transaction_events(),
    st.builds(
        lambda a, p: [2, "f", a, p], st.sampled_from([*sorted(DIALECTS["ocpp2.1"].handled), "Reset", "X"]), json_values
    ),
    st.lists(json_values, max_size=6),
    json_values,
    st.text(max_size=60),
    st.sampled_from(['[2,"n","Heartbeat",{"a":NaN}]', "[", "[]", "[2]", '[3,"r",{}]', '[4,"r","x","y",{}]']),
)


@settings(max_examples=2000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frame=frames)
def test_no_frame_can_stop_the_gateway_or_corrupt_another_port(frame):
    gw = FUZZED["gateway"]
    handler, socket = FUZZED["fuzzed"]
    raw = frame if isinstance(frame, str) else json.dumps(frame, allow_nan=False)
    before = len(socket.sent)
    asyncio.run(gw.receive(handler, socket, raw))  # raises nothing, whatever the frame
    answers = socket.sent[before:]
    is_call = isinstance(frame, list) and frame[:1] == [2] and len(frame) == 4
    assert len(answers) <= 1
    event("answered " + ("nothing" if not answers else "CALLRESULT" if answers[0][0] == 3 else answers[0][2]))
    if is_call:
        assert len(answers) == 1 and answers[0][0] in (3, 4), answers  # every CALL is answered exactly once
    telemetry = gw.telemetry(clock_at())  # valid messages, whatever the fuzzed port holds
    metered = gw.metered(clock_at())
    assert telemetry.present[0] == 1 and telemetry.energy_kwh[0] == pytest.approx(0.5 * EV.capacity_kwh)
    assert metered.power_kw[0] == pytest.approx(3.0)
    session = gw.ports[1].session
    if session is not None:
        assert 0 <= session.energy_kwh <= EV.capacity_kwh and abs(session.power_kw) <= gw.rating_kw * 1.1


FUZZED: dict = {}


@pytest.fixture(autouse=True, scope="module")
def fuzz_site():
    """Port 0 holds a good session the fuzzed port 1 must never disturb."""
    gw = gateway()
    good, good_socket = connect(gw, 0)
    send(gw, good, good_socket, [2, "g", "TransactionEvent", started(transaction="good", power=3000.0)])
    FUZZED.update(gateway=gw, fuzzed=connect(gw, 1))
    logging.getLogger("csms").setLevel(logging.ERROR)  # thousands of refusals: the log limiter is tested below
    yield
    logging.getLogger("csms").setLevel(logging.NOTSET)


def test_boundary_functions_refuse_with_a_refusal_only():
    with pytest.raises(Refusal):
        parse_frame("[", dialect=DIALECTS["ocpp2.1"])
    frame = parse_frame(json.dumps([2, "x", "Heartbeat", {"unexpected": 1}]), dialect=DIALECTS["ocpp2.1"])
    with pytest.raises(Refusal) as refused:
        check_schema(frame, dialect=DIALECTS["ocpp2.1"])
    assert refused.value.code == "FormatViolation"  # a property the PDU does not have
    plausibility = Plausibility(rating_kw=22.0)
    payload = started(register=10.0)
    assert plausibility.check("TransactionEvent", payload, now=START, unique_id="1") == 10.0
    plausibility.accept_register("t1", 10.0)
    assert plausibility.check("TransactionEvent", started(register=9.5), now=START, unique_id="2") == 9.5  # 1 Wh
    with pytest.raises(Refusal, match="below"):
        plausibility.check("TransactionEvent", started(register=8.0), now=START, unique_id="2")
    plausibility.accept_register("t1", None, ended=True)  # a transaction that ended is forgotten
    assert plausibility.check("TransactionEvent", started(register=8.0), now=START, unique_id="3") == 8.0


def test_rate_limits_token_bucket_login_throttle_and_log_limiter():
    now = [0.0]
    bucket = TokenBucket(rate_per_s=10.0, burst=5, clock=lambda: now[0])
    assert [bucket.take() for _ in range(7)] == [True] * 5 + [False] * 2
    now[0] += 0.25  # 2.5 tokens back
    assert [bucket.take() for _ in range(3)] == [True, True, False]

    throttle = LoginThrottle(base_s=0.25, max_s=8.0, forget_s=300.0, clock=lambda: now[0])
    delays = []
    for _ in range(8):
        delays.append(throttle.delay_s("id:CP1", "ip:a"))
        throttle.failed("id:CP1", "ip:a")
    assert delays == [0.0, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0, 8.0]
    assert throttle.delay_s("id:CP2", "ip:a") == 8.0  # the same source, another id
    assert throttle.delay_s("id:CP1", "ip:b") == 8.0  # the same id, another source
    throttle.succeeded("id:CP1")
    assert throttle.delay_s("id:CP1", "ip:b") == 0.0
    now[0] += 301.0
    assert throttle.delay_s("id:CP2", "ip:a") == 0.0  # forgotten

    records = []
    log = logging.getLogger("test.limiter")
    log.addHandler(type("H", (logging.Handler,), {"emit": lambda self, r: records.append(r.getMessage())})())
    log.propagate = False
    limiter = LogLimiter(log, interval_s=10.0, clock=lambda: now[0])
    for _ in range(1000):
        limiter.warning(("CP1", "not_json"), "refused")
    limiter.warning(("CP2", "not_json"), "refused")
    now[0] += 11.0
    limiter.warning(("CP1", "not_json"), "refused")
    assert records == ["refused", "refused", "refused (999 more like it in the last 10 s not logged)"]
