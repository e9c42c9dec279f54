"""The shared service layer and the agent's logic, without processes: schemas, codec, setpoint application,
the controller's checks, fallbacks and state assembly."""

import time
from datetime import UTC, datetime
from types import SimpleNamespace

import numpy as np
import orjson
import pytest
import torch

from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from cpo_agent.service.controller import Controller, Limits
from dso_feed.feed import feed_message, topology_message
from services import codec
from services.keys import Keys
from services.schemas import FeedStep, FleetTelemetry, Setpoints, Topology
from services.zenoh_session import Received
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay

KEYS = Keys("34bus", "site1")
CHARGERS = 12
EPOCH = "test-epoch"


@pytest.fixture(scope="module")
def source():
    return ScenarioSource("34bus", chargers=CHARGERS, seed=3, steps=40)


@pytest.fixture
def world(source):
    return SiteDay(
        ChargingEnv(source.feeder, n_chargers=CHARGERS), source.day(0), site="site1", first_step=0, epoch=EPOCH
    )


def received(key, payload, at=None):
    return Received(key, payload, time.monotonic() if at is None else at)


def make_controller(source, policy=None, *, feed_timeout_s=0.5, max_age=2):
    return Controller(
        keys=KEYS,
        feeder=source.feeder,
        n_chargers=CHARGERS,
        policy=policy or ChargeAsFastAsPossible(CHARGERS),
        limits=Limits(feed_timeout_s=feed_timeout_s, max_feed_age_steps=max_age),
    )


def test_frames_round_trip_bit_exact(source, world):
    feed = feed_message(source, 5, EPOCH)
    back = codec.decode(codec.encode(feed), FeedStep)
    assert np.array_equal(back.load_kw, feed.load_kw) and back.time == feed.time and back.step == 5
    telemetry = world.telemetry()
    again = codec.decode(codec.encode(telemetry), FleetTelemetry)
    assert np.array_equal(again.energy_kwh, telemetry.energy_kwh)
    assert np.array_equal(again.charger_ids, telemetry.charger_ids)
    topology = codec.decode(codec.encode(topology_message(source.feeder)), Topology)
    assert topology.n_buses == source.feeder.n_buses


def setpoints_json(**changes):
    fields = {
        "schema_version": 2,
        "epoch": EPOCH,
        "step": 0,
        "time": "2020-01-01T05:00:00+00:00",
        "site": "site1",
        "charger_ids": list(range(CHARGERS)),
        "power_kw": [1.0] * CHARGERS,
        "mode": "normal",
        "policy": "cafap",
        "decision_ms": 0.1,
    } | changes
    return orjson.dumps(fields)


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"{not json", "malformed"),
        (b"[1, 2]", "malformed"),
        (setpoints_json(schema_version=1), "schema_version"),
        (setpoints_json(epoch=""), "invalid"),
        (setpoints_json(schema_version=None), "schema_version"),
        (setpoints_json(power_kw=[1.0] * (CHARGERS - 1)), "invalid"),
        (setpoints_json(charger_ids=[0] * CHARGERS), "invalid"),
        (setpoints_json(mode="panic"), "invalid"),
        (setpoints_json(step=-1), "invalid"),
        (setpoints_json(extra_field=1), "invalid"),
        (setpoints_json(power_kw=[1e400] * CHARGERS), "invalid"),  # inf is written as null
        (setpoints_json().replace(b"[1.0,", b"[NaN,"), "malformed"),
        (codec.MAGIC + b"\x05\x00", "malformed"),
    ],
)
def test_decode_rejects_with_a_reason(payload, reason):
    with pytest.raises(codec.MessageError) as error:
        codec.decode(payload, Setpoints)
    assert error.value.reason == reason


def test_frames_reject_nan_negative_capacity_and_truncation(world):
    telemetry = world.telemetry()
    energy = telemetry.energy_kwh.copy()
    energy[0] = np.nan
    bad = [
        telemetry.model_copy(update={"energy_kwh": energy}),
        telemetry.model_copy(update={"capacity_kwh": -70.0}),
        telemetry.model_copy(update={"present": telemetry.present + 2}),
    ]
    for message in bad:
        with pytest.raises(codec.MessageError, match="invalid"):
            codec.decode(codec.encode(message), FleetTelemetry)
    with pytest.raises(codec.MessageError, match="malformed"):
        codec.decode(codec.encode(telemetry)[:-3], FleetTelemetry)


def test_the_per_ev_fields_of_a_mixed_fleet_reject_nan_negative_partial_and_overfull(world):
    telemetry = world.telemetry()
    n = telemetry.charger_ids.size
    full = {"ev_capacity_kwh": np.full(n, 57.5), "ev_max_charge_kw": np.full(n, 11.0), "ev_max_discharge_kw":
            np.full(n, 11.0)}  # fmt: skip
    codec.decode(codec.encode(telemetry.model_copy(update=full)), FleetTelemetry)  # a valid mixed fleet
    nan, negative, small, energy = np.full(n, 11.0), np.full(n, 11.0), np.full(n, 46.3), telemetry.energy_kwh.copy()
    nan[0], negative[1], energy[0] = np.nan, -1.0, 50.0
    bad = [
        full | {"ev_max_charge_kw": nan},
        full | {"ev_max_discharge_kw": negative},
        {"ev_capacity_kwh": full["ev_capacity_kwh"]},  # the three come together or not at all
        full | {"ev_capacity_kwh": small, "energy_kwh": energy},  # 50 kWh in a 46.3 kWh battery
    ]
    codec.decode(codec.encode(telemetry.model_copy(update=full | {"energy_kwh": energy})), FleetTelemetry)
    for update in bad:
        with pytest.raises(codec.MessageError, match="invalid"):
            codec.decode(codec.encode(telemetry.model_copy(update=update)), FleetTelemetry)


def test_step_setpoints_equals_step_with_the_same_commands(source):
    day = source.day(0)
    by_action, by_power = (
        ChargingEnv(source.feeder, n_chargers=CHARGERS),
        ChargingEnv(source.feeder, n_chargers=CHARGERS),
    )
    by_action.reset([day]), by_power.reset([day])
    generator = torch.Generator().manual_seed(0)
    for _ in range(day.n_steps):
        action = torch.rand(1, CHARGERS, generator=generator, dtype=torch.float64) * 2 - 1
        assert by_action.physics is not None and day.ev.max_charge_kw == day.ev.max_discharge_kw
        a = by_action.step((3 * action).clamp(-1, 1))
        b = by_power.step_setpoints(by_action.physics.command_kw(action) * 3)  # beyond limits: clipped alike
        assert torch.allclose(a.info["energy_after_kwh"], b.info["energy_after_kwh"], atol=1e-12, rtol=0)
        assert torch.allclose(a.info["vm_pu"], b.info["vm_pu"], atol=1e-12)
    with pytest.raises(ValueError, match="NaN"):
        fresh = ChargingEnv(source.feeder, n_chargers=CHARGERS)
        fresh.reset([day])
        fresh.step_setpoints(torch.full((1, CHARGERS), float("nan")))


def test_world_rejects_unknown_chargers_wrong_steps_and_sites(world):
    from collections import Counter

    rejected = Counter()
    ok = world.check_setpoints(setpoints_json(), rejected)
    assert ok is not None and not rejected
    assert world.check_setpoints(setpoints_json(charger_ids=[*range(CHARGERS - 1), 999]), rejected) is None
    assert world.check_setpoints(setpoints_json(step=3), rejected) is None
    assert world.check_setpoints(setpoints_json(site="elsewhere"), rejected) is None
    assert world.check_setpoints(b"\x00\x01", rejected) is None
    assert rejected == Counter({"unknown_charger": 1, "out_of_order": 1, "wrong_site": 1, "malformed": 1})
    voltages = world.apply(None)
    assert voltages.setpoints_source == "idle_fallback" and world.applied[0].sum() == 0


def test_controller_decides_normally_then_stale_then_safe(source, world):
    controller = make_controller(source, max_age=1)
    feed0 = feed_message(source, 0, EPOCH)
    controller.receive(received(KEYS.feed_step, codec.encode(feed0)))
    controller.receive(received(KEYS.fleet, codec.encode(world.telemetry())))
    assert controller.ready(time.monotonic())
    first = controller.decide()
    assert first.mode == "normal" and first.step == 0
    for step, expected in ((1, "stale_feed"), (2, "safe_fallback")):
        world.apply(first)
        at = time.monotonic()
        controller.receive(received(KEYS.fleet, codec.encode(world.telemetry()), at=at))
        assert not controller.ready(at)  # waits for the feed first
        assert controller.ready(at + 0.6)
        decided = controller.decide()
        assert decided.mode == expected and decided.step == step
    assert controller.status(time.monotonic()).decisions == {"normal": 1, "stale_feed": 1, "safe_fallback": 1}


def test_the_feed_lag_of_each_step_is_measured_from_its_fleet(source, world):
    # Step 0: the feed first (lag 0); step 1: 0.3 s after the fleet; step 2: after the wait (stale_feed), 0.7 s.
    controller = make_controller(source, feed_timeout_s=0.5)
    lag = controller.gate.lag["feed"]
    t0 = time.monotonic()
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), at=t0))
    controller.receive(received(KEYS.fleet, codec.encode(world.telemetry()), at=t0 + 0.1))
    decided = controller.decide()
    modes = [decided.mode]
    for step, after_s in ((1, 0.3), (2, 0.7)):
        world.apply(decided)
        at = t0 + step
        controller.receive(received(KEYS.fleet, codec.encode(world.telemetry()), at=at))
        if after_s < 0.5:
            controller.receive(
                received(KEYS.feed_step, codec.encode(feed_message(source, step, EPOCH)), at=at + after_s)
            )
        assert controller.ready(at + 0.5)
        decided = controller.decide()
        modes.append(decided.mode)
        if after_s >= 0.5:  # it comes after the step was decided without it: its lag is what was late
            controller.receive(
                received(KEYS.feed_step, codec.encode(feed_message(source, step, EPOCH)), at=at + after_s)
            )
    assert modes == ["normal", "normal", "stale_feed"]
    assert lag.counts.sum() == 3 and lag.max_s == pytest.approx(0.7)
    assert lag.seconds_sum == pytest.approx(1.0)
    assert lag.counts.tolist() == [1, 0, 0, 0, 1, 1, 0, 0]  # 0 s, 0.3 s (<= 0.5), 0.7 s (<= 1.0)


def test_safe_fallback_charges_flat_to_each_departure_target(source, world):
    controller = make_controller(source)
    while not world.telemetry().present.any():
        world.apply(None)
    telemetry = world.telemetry()
    from cpo_agent.service.decision import setpoints_kw

    power, predicted = setpoints_kw(telemetry, None, physics=controller.physics.of(telemetry), policy=controller.policy)
    assert predicted is None  # no feed: nothing for the shield to predict with
    present = telemetry.present.astype(bool)
    assert (power[~present] == 0).all() and (power >= 0).all()
    need = (telemetry.desired_energy_kwh - telemetry.energy_kwh) / (0.25 * np.maximum(telemetry.steps_left, 1))
    expected = np.clip(need, 0, telemetry.max_charge_kw)
    assert np.allclose(power[present], expected[present])


FEED_CASES = [
    # (feed of the step in, last feed's step, topology changed) -> (which feed, mode)
    ((True, 5, False), ("own", "normal")),
    ((False, 5, False), ("last", "stale_feed")),  # one step old
    ((False, 2, False), ("last", "stale_feed")),  # max_feed_age_steps old
    ((False, 1, False), (None, "safe_fallback")),  # older than that
    ((False, None, False), (None, "safe_fallback")),  # no feed ever
    ((False, 7, False), (None, "safe_fallback")),  # a last feed ahead of the fleet is not this step's
    ((True, 6, True), (None, "grid_safe")),  # the grid is not the policy's: no feed is trusted
]


@pytest.mark.parametrize(("case", "expected"), FEED_CASES)
def test_a_steps_feed_and_mode_follow_the_fallback_rules(source, case, expected):
    from cpo_agent.service.decision import choose_feed

    own_in, last_step, topology_changed = case
    fleet = SimpleNamespace(epoch=EPOCH, step=6)
    own = feed_message(source, 6, EPOCH) if own_in else None
    last = feed_message(source, last_step, EPOCH) if last_step is not None else None
    feed, mode = choose_feed(
        fleet, own, last, max_feed_age_steps=4, topology_change="lines [3] differ" if topology_changed else None
    )
    assert mode == expected[1]
    assert feed is {"own": own, "last": last, None: None}[expected[0]]


def test_controller_counts_duplicates_out_of_order_and_foreign_messages(source, world):
    controller = make_controller(source)
    feed = codec.encode(feed_message(source, 3, EPOCH))
    controller.receive(received(KEYS.feed_step, feed))
    controller.receive(received(KEYS.feed_step, feed))
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 2, EPOCH))))
    telemetry = world.telemetry()
    controller.receive(
        received(KEYS.fleet, codec.encode(telemetry.model_copy(update={"charger_ids": telemetry.charger_ids + 1})))
    )
    controller.receive(received(KEYS.fleet, codec.encode(telemetry)))
    controller.receive(received(KEYS.fleet, codec.encode(telemetry)))
    controller.receive(received(KEYS.voltages, b"garbage"))
    other = topology_message(feeders.load("123bus"))
    controller.receive(received(KEYS.topology, codec.encode(other)))
    rejected = controller.status(time.monotonic()).rejected
    assert rejected[KEYS.feed_step] == {"duplicate": 1, "out_of_order": 1}
    assert rejected[KEYS.fleet] == {"unknown_charger": 1, "duplicate": 1}
    assert rejected[KEYS.voltages] == {"malformed": 1}
    assert rejected[KEYS.topology] == {"wrong_feeder": 1}
    assert controller.gate.pending is not None and controller.gate.pending.step == 0


def test_agent_state_matches_the_environment_observation(source, world):
    """The observation assembled from messages equals the environment's, bit for bit, step after step."""
    from cpo_agent.service.decision import exogenous

    env = ChargingEnv(source.feeder, n_chargers=CHARGERS)
    observation = env.reset([source.day(0)])
    controller = make_controller(source)
    for step in range(source.n_steps):
        telemetry = codec.decode(codec.encode(world.telemetry()), FleetTelemetry)
        feed = codec.decode(codec.encode(feed_message(source, step, EPOCH)), FeedStep)
        physics = controller.physics.of(telemetry)
        energy = torch.as_tensor(telemetry.energy_kwh)[None, :]
        assembled = physics.observe(energy, exogenous(telemetry, feed, source.feeder.n_buses))
        assert torch.equal(assembled, observation), step
        action = torch.full((1, CHARGERS), 0.3, dtype=torch.float64)
        power, _ = physics.apply_action(energy, action, exogenous(telemetry, feed, source.feeder.n_buses))
        observation = env.step(action).observation
        world.apply(
            Setpoints(
                epoch=EPOCH,
                step=step,
                time=datetime.now(UTC),
                site="site1",
                charger_ids=list(range(CHARGERS)),
                power_kw=power[0].tolist(),
                mode="normal",
                policy="x",
                decision_ms=0.0,
            )
        )
        assert np.allclose(world.applied[-1], power[0].numpy(), rtol=0, atol=1e-12)


def test_scenario_file_must_match_the_stack(tmp_path, source):
    path = tmp_path / "day.npz"
    scenario.save_scenarios(path, [source.day(0)])
    assert ScenarioSource("34bus", chargers=CHARGERS, seed=1, scenario_file=path).n_steps == 40
    with pytest.raises(scenario.ScenarioError, match="chargers"):
        ScenarioSource("34bus", chargers=CHARGERS + 1, seed=1, scenario_file=path)


def test_step_clock_paces_and_wakes_for_stop():
    import threading

    from services.clock import StepClock

    stop = threading.Event()
    clock = StepClock(0.05)
    started = time.monotonic()
    assert all(clock.wait_next(stop) for _ in range(4))
    assert 0.14 <= time.monotonic() - started < 1.0
    slow = StepClock(900.0)
    assert slow.wait_next(stop)
    threading.Timer(0.1, stop.set).start()
    assert not slow.wait_next(stop)
    assert time.monotonic() - started < 2.0


def test_warm_up_payloads_never_reach_the_inbox():
    from services.zenoh_session import WARMUP, ZenohSession

    session = ZenohSession("tcp/127.0.0.1:1")
    samples = []

    class Session:
        def declare_subscriber(self, key, callback):
            samples.append(callback)
            return type("Handle", (), {"undeclare": lambda self: None})()

    session._session = Session()
    session.subscribe("k")

    class Sample:
        def __init__(self, payload):
            self.key_expr = "k"
            self.payload = type("Payload", (), {"to_bytes": lambda _self: payload})()

    samples[0](Sample(WARMUP + bytes(100)))
    samples[0](Sample(b"{}"))
    assert session.inbox.qsize() == 1 and session.next(timeout_s=0).payload == b"{}"


def test_telemetry_reports_each_departure_once_and_is_repeatable(world):
    reported = []
    while not world.done:
        first, again = world.telemetry(), world.telemetry()
        assert first.departures == again.departures  # no hidden state between calls
        reported += [(world.env.t, charger) for charger in first.departures]
        world.apply(None)
    day = world.scenario
    expected = sorted(
        (int(d), int(c)) for c, d in zip(day.session_charger, day.session_departure, strict=True) if d < day.n_steps
    )
    assert sorted(reported) == expected and expected


@pytest.mark.parametrize(
    ("messages", "expected"),
    [
        # (epoch, step) in order -> the verdict on each (None: accepted)
        ([("a", 0), ("a", 1), ("a", 2)], [None, None, None]),
        ([("a", 10), ("a", 10), ("a", 9), ("a", 11)], [None, "duplicate", "out_of_order", None]),
        ([("a", 10), ("a", 1_000_000_000), ("a", 11)], [None, "implausible_step", None]),
        ([("a", 30), ("a", 5), ("a", 31)], [None, "implausible_step", None]),
        ([("a", 10), ("a", 14), ("a", 13), ("a", 19)], [None, None, "out_of_order", "implausible_step"]),
        ([("a", 50), ("b", 0), ("b", 1), ("a", 51)], [None, None, None, "stale_epoch"]),
        ([("a", 50), ("b", 60), ("a", 51)], [None, "implausible_step", None]),
    ],
)
def test_step_window_accepts_only_plausible_steps(messages, expected):
    from services.streams import StepWindow

    window = StepWindow()
    assert [window.check(epoch, step) for epoch, step in messages] == expected


def test_a_window_around_another_stream_follows_its_clock():
    from services.streams import StepWindow

    fleet, feed = StepWindow(), StepWindow()
    assert fleet.check("a", 10) is None and feed.check("a", 10, around=fleet) is None
    for step in range(11, 40):  # the feed was down; the clock went on
        assert fleet.check("a", step) is None
    assert feed.check("a", 40, around=fleet) is None  # back: judged around the clock, not its own last step
    assert feed.check("a", 900, around=fleet) == "implausible_step"


def test_controller_rejects_forged_steps_and_follows_a_new_replay(source, world):
    controller = make_controller(source)
    telemetry = world.telemetry()
    controller.receive(received(KEYS.fleet, codec.encode(telemetry)))
    forged = [telemetry.model_copy(update={"step": step}) for step in (10**9, 0 + 10**6)]
    for message in forged:
        controller.receive(received(KEYS.fleet, codec.encode(message)))
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 10**9, EPOCH))))
    assert controller.gate.rejected[KEYS.fleet] == {"implausible_step": 2}
    assert controller.gate.rejected[KEYS.feed_step] == {"implausible_step": 1}
    assert controller.gate.fleet_window.last == 0  # the forged steps moved nothing
    controller.decide()
    restarted = telemetry.model_copy(update={"epoch": "replay-2"})
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 0, "replay-2"))))
    controller.receive(received(KEYS.fleet, codec.encode(restarted)))
    assert controller.ready(time.monotonic()) and controller.decide().mode == "normal"
    controller.receive(received(KEYS.fleet, codec.encode(telemetry.model_copy(update={"step": 1}))))
    assert controller.gate.rejected[KEYS.fleet]["stale_epoch"] == 1


def test_a_topology_change_puts_the_agent_in_grid_safe_mode_until_it_is_undone(source, world):
    controller = make_controller(source)
    feeder = source.feeder
    switched = topology_message(feeder).model_copy(update={"r_ohm": [float(r) * 2 for r in feeder.r_ohm]})
    controller.receive(received(KEYS.topology, codec.encode(switched)))
    assert "differ" in controller.status(time.monotonic()).topology_change
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH))))
    controller.receive(received(KEYS.fleet, codec.encode(world.telemetry())))
    decided = controller.decide()
    assert decided.mode == "grid_safe" and min(decided.power_kw) >= 0  # the flat fallback, no V2G
    controller.receive(received(KEYS.topology, codec.encode(topology_message(feeder))))
    status = controller.status(time.monotonic())
    assert status.topology_change is None and status.topology_verified


def test_a_flooded_key_drops_its_own_oldest_samples_and_delays_no_other():
    from services.zenoh_session import Inboxes, Received

    inboxes = Inboxes()
    inboxes.add("flooded", capacity=4, max_bytes=100)
    inboxes.add("quiet", capacity=4, max_bytes=100)
    for k in range(1000):
        inboxes.put("flooded", Received("flooded", bytes([k % 256]), 0.0))
    inboxes.put("flooded", Received("flooded", bytes(101), 0.0))
    inboxes.put("quiet", Received("quiet", b"q", 0.0))
    first_two = [inboxes.get(0).key, inboxes.get(0).key]
    assert "quiet" in first_two  # read in turn: the quiet key waits for at most one flooded sample
    assert inboxes.dropped["flooded"] == {"inbox_full": 996, "oversize": 1}
    assert "quiet" not in inboxes.dropped


def test_at_start_the_dsos_topology_must_be_the_policys_feeder(source):
    controller = make_controller(source)
    controller.verify_topology(topology_message(source.feeder))
    assert controller.gate.topology_verified
    feeder = source.feeder
    switched = topology_message(feeder).model_copy(update={"x_ohm": [float(x) * 3 for x in feeder.x_ohm]})
    for wrong, detail in ((topology_message(feeders.load("123bus")), "another feeder"), (switched, "differ")):
        with pytest.raises(codec.MessageError, match=detail) as error:
            make_controller(source).verify_topology(wrong)
        assert error.value.reason == "wrong_topology"


def test_the_feeds_forecast_travels_as_the_model_made_it(source):
    from dso_feed.feed import forecast_message
    from services.schemas import FeedForecast
    from simulator.physics.forecast import dso_forecast

    last = source.n_steps - 6
    message = forecast_message(source, last, EPOCH, horizon_steps=16, error=0.03, seed=0)
    assert message.horizon_steps == 6  # the day's end: its last six steps
    back = codec.decode(codec.encode(message), FeedForecast)
    made = dso_forecast(source.day(0), last, horizon=16, error=0.03, seed=0)
    np.testing.assert_array_equal(back.rows("load_kw"), made.load_kw)
    np.testing.assert_array_equal(back.rows("pv_kw"), made.pv_kw)
    np.testing.assert_array_equal(back.price_charge_eur_mwh, made.price_charge_eur_mwh)
    assert back.error == 0.03 and back.n_buses == source.feeder.n_buses
    short = message.model_dump() | {"load_kw": message.load_kw[:-1]}
    with pytest.raises(codec.MessageError, match="load_kw has"):
        codec.decode(codec.encode(FeedForecast.model_construct(**short)), FeedForecast)
    nan = message.model_dump() | {"pv_kw": np.full(message.pv_kw.size, np.nan)}
    with pytest.raises(codec.MessageError, match="invalid"):
        codec.decode(codec.encode(FeedForecast.model_construct(**nan)), FeedForecast)


def test_a_forecast_policy_waits_for_the_steps_forecast_and_plans_on_it(source, world):
    from dso_feed.feed import forecast_message
    from services.schemas import FeedForecast

    class Recorder(ChargeAsFastAsPossible):
        forecast_horizon, forecast_error = 16, 0.03

        def take_forecasts(self, forecasts):
            self.seen = list(forecasts)

    policy = Recorder(CHARGERS)
    controller = make_controller(source, policy)
    assert controller.gate.wants_forecast
    at = time.monotonic()
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 0, EPOCH)), at=at))
    controller.receive(received(KEYS.fleet, codec.encode(world.telemetry()), at=at))
    assert not controller.ready(at)  # the feed is in, the forecast not yet
    # a feed publishing six hours to a policy that reads four: the policy (and its shield) get the four
    forecast = forecast_message(source, 0, EPOCH, horizon_steps=24, error=0.03, seed=0)
    controller.receive(received(KEYS.forecast, codec.encode(forecast), at=at))
    controller.receive(received(KEYS.forecast, codec.encode(forecast), at=at))  # again: a duplicate
    assert controller.ready(at)
    controller.decide()
    assert policy.seen[0] is not None
    sent = codec.decode(codec.encode(forecast), FeedForecast)
    np.testing.assert_array_equal(policy.seen[0].load_kw, sent.rows("load_kw")[:16])
    assert policy.seen[0].price_charge_eur_mwh.shape == (16,)
    assert controller.status(at).rejected[KEYS.forecast] == {"duplicate": 1}
    # without a forecast the step goes on at its deadline, the policy handed None
    world.apply(None)
    controller.receive(received(KEYS.feed_step, codec.encode(feed_message(source, 1, EPOCH)), at=at))
    controller.receive(received(KEYS.fleet, codec.encode(world.telemetry()), at=at))
    assert not controller.ready(at) and controller.ready(at + 0.6)
    controller.decide()
    assert policy.seen == [None]
    assert controller.status(at).forecast.model_dump() == {"used": 1, "missing": 1}
    # a policy that does not read the forecast neither waits for it nor takes it in
    plain = make_controller(source)
    assert not plain.gate.wants_forecast
    plain.receive(received(KEYS.forecast, codec.encode(forecast), at=at))
    assert plain.status(at).rejected == {} and plain.status(at).forecast is None


def test_the_shield_looks_ahead_only_for_a_policy_that_waits_for_the_dsos_forecast(source):
    """CPO_AGENT_SHIELD_LOOKAHEAD (default `DEFAULT_LOOKAHEAD`, 1.25) weighs the shield's look-ahead where the
    policy waits for the forecast (the MPC on it here, the shipped brain in the stack tests); a policy that reads
    none is shielded step by step, whatever the setting: a forecast that happened to arrive would decide a step two
    ways."""
    from cpo_agent.algorithms.lookahead import DEFAULT_LOOKAHEAD
    from cpo_agent.algorithms.registry import load_policy
    from cpo_agent.service.config import AgentSettings

    def controller(policy, weight):
        return Controller(keys=KEYS, feeder=source.feeder, n_chargers=CHARGERS, policy=policy,
                          limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2),
                          shield=True, shield_lookahead=weight)  # fmt: skip

    reads = load_policy("mpc", feeder=source.feeder, n_chargers=CHARGERS, forecast="dso")
    assert AgentSettings(insecure=True, router="tcp/127.0.0.1:7447").shield_lookahead == DEFAULT_LOOKAHEAD == 1.25
    for wrong in (float("nan"), float("inf"), -1.0, 1e300):  # refused at start, with the setting named
        with pytest.raises(ValueError, match="shield_lookahead"):
            AgentSettings(insecure=True, router="tcp/127.0.0.1:7447", shield_lookahead=wrong)
    assert controller(reads, 0.5).shield_lookahead == 0.5 and controller(reads, 0.0).shield_lookahead == 0.0
    blind = controller(ChargeAsFastAsPossible(CHARGERS), 1.0)
    assert blind.shield_lookahead == 0.0
    physics = blind.physics.of(SimpleNamespace(**{"step_minutes": 15} | vars(source.day(0).ev)))
    assert blind._shield_of(physics).lookahead == 0.0
