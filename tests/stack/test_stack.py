"""The stack as real processes on loopback (router, DSO feed, simulator, CPO agent), driven by frozen replays:
online equals offline, bad input is rejected and counted, faults are survived, shutdown is clean."""

import signal
import socket
import time
import urllib.request
from datetime import UTC, datetime, timedelta

import numpy as np
import orjson
import pytest
import torch

from benchmarks.common import free_port
from cpo_agent.algorithms.registry import load_policy
from dso_feed.feed import feed_message, topology_message
from services import codec
from services.keys import Keys
from services.lifecycle import EXIT_FORCED, SHUTDOWN_DEADLINE_S
from services.records import Records, connect, sqlite_url
from services.schemas import Clock, FeedStep, FleetTelemetry
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.scenario_source import ScenarioSource
from stack.local import LocalStack, StackConfig, StackError
from tests.stack.once import run_once

CHARGERS = 150
pytestmark = pytest.mark.stack

KEYS = Keys("34bus", "site1")


def morning():
    """A 40-step morning with arrivals (the same on every call)."""
    return scenario.generate(feeders.load("34bus"), seed=17, n_chargers=CHARGERS, n_steps=40, start="2020-08-03 05:00")


@pytest.fixture(scope="module")
def replay(tmp_path_factory):
    """A frozen 40-step morning with arrivals, saved the way an operator would replay one."""
    day = morning()
    path = tmp_path_factory.mktemp("replay") / "day.npz"
    scenario.save_scenarios(path, [day])
    return path, day


def stack_config(tmp_path, replay_path, **options):
    """The replay's stack; the chargers on the direct zenoh path unless a test asks for OCPP."""
    options.setdefault("chargers_via", "zenoh")
    return StackConfig(
        out=tmp_path / "stack", scenario_file=replay_path, router_port=free_port(), http_port=free_port(), **options
    )


def offline(day, policy_name="pi_td3", *, watts_to_one_decimal=False, shield=True, forecast="persistence", horizon=16):
    """The day offline; ``watts_to_one_decimal``: each command rounded to 0.1 W first, as OCPP carries it;
    ``shield``: through the voltage shield, as the agent runs by default (the shipped PI-TD3 behind the in-band
    departure floor of the feeder's validated margin, as the agent's default too); ``forecast``: the mpc's (dso:
    drawn as the DSO feed draws it by default, seed 0); ``horizon``: the mpc's window."""
    from cpo_agent.algorithms.departure_floor import VALIDATED_MARGIN_STEPS, DepartureFloor, act_on
    from cpo_agent.algorithms.policies import ForecastPolicy
    from cpo_agent.algorithms.shield import VoltageShield
    from simulator.physics.forecast import dso_forecast
    from simulator.physics.layout import ObservationLayout

    feeder = feeders.load("34bus")
    policy = load_policy(policy_name, feeder=feeder, n_chargers=CHARGERS, forecast=forecast, horizon=horizon)
    if shield and policy_name == "pi_td3" and day.homogeneous:  # the agent floors a fleet of one battery size
        layout = ObservationLayout(feeder.n_buses, CHARGERS)
        policy = DepartureFloor(policy, layout, day.ev, step_minutes=day.step_minutes, in_band=True,
                                margin_steps=VALIDATED_MARGIN_STEPS["34bus"])  # fmt: skip
    env = ChargingEnv(feeder, n_chargers=CHARGERS)
    observation, done, power = env.reset([day]), False, []
    assert env.physics is not None
    guard = VoltageShield(env.physics) if shield else None
    while not done:
        made = None
        if isinstance(policy, ForecastPolicy):
            h, error = policy.forecast_horizon, policy.forecast_error
            made = [dso_forecast(day, env.t, horizon=h, error=error, seed=0)]
            policy.take_forecasts(made)
        action = act_on(policy, observation, env.physics, env.energy, env.exo_now)
        command, _ = env.physics.apply_action(env.energy, action.clamp(-1.0, 1.0), env.exo_now)
        if guard is not None:  # looking ahead on the forecast the policy read, as the agent's shield does
            command = guard.project(env.energy, command, env.exo_now, forecasts=made)
        if watts_to_one_decimal:
            command = torch.tensor(
                [[round(kw * 1000.0, 1) / 1000.0 for kw in command[0].tolist()]], dtype=torch.float64
            )
        result = env.step_setpoints(command.to(torch.float64))
        observation, done = result.observation, result.done
        power.append(result.info["power_kw"][0].numpy())
    return np.array(power), env.metrics.per_scenario()[0], guard.stats if guard is not None else None


def assert_same_metrics(online, expected):
    for key, value in expected.items():
        assert online[key] == pytest.approx(value, rel=1e-9, abs=1e-9), key


def test_online_equals_offline(tmp_path, replay):
    path, day = replay
    with LocalStack(stack_config(tmp_path, path)) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=120)
        status = stack.get_json("/status")
        latest = stack.get_json("/setpoints/latest")
    power, metrics, _ = offline(day)
    assert summary["missed_setpoints"] == 0 and summary["rejected"] == {}
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)
    assert status["decisions"] == {"normal": day.n_steps} and status["topology_verified"]
    assert status["violations"]["steps_measured"] == day.n_steps
    assert latest["step"] == day.n_steps - 1
    assert np.allclose(latest["power_kw"], power[-1], atol=1e-9)


@pytest.fixture(scope="module")
def demo_day(tmp_path_factory):
    """The demo's day (seed 1, scenario 1, 96 steps), on which PI-TD3 alone leaves buses below the band."""
    from simulator.physics.scenario_source import ScenarioSource

    day = ScenarioSource("34bus", chargers=CHARGERS, seed=1, steps=96, scenario_index=1).day(0)
    path = tmp_path_factory.mktemp("demo_day") / "day.npz"
    scenario.save_scenarios(path, [day])
    return path, day


def test_online_with_the_shield_equals_offline_with_the_shield(tmp_path, demo_day):
    """The agent's default: every decision through the voltage shield. On the demo's day it changes the setpoints
    of some steps, and the online day equals the offline one through the same shield, step by step; it leaves
    less violation than the policy alone."""
    path, day = demo_day
    with LocalStack(stack_config(tmp_path, path)) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
        metrics_text = urllib.request.urlopen(stack.url("/metrics"), timeout=5).read().decode()
        latest = stack.get_json("/setpoints/latest")
    power, metrics, stats = offline(day)
    _, unshielded, _ = offline(day, shield=False)
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)
    assert stats.activations > 0 and status["shield"]["activations"] == stats.activations
    assert status["shield"]["lookahead"] == 1.25  # the shipped brain waits for the forecast: its shield looks ahead
    assert status["shield"]["removed_violation_pu"] == pytest.approx(stats.removed_violation_pu, abs=1e-6)
    assert f'v2g_shield_activations_total{{site="site1"}} {float(stats.activations)}' in metrics_text
    assert latest["policy"] == "pi_td3+floor+shield" and status["shield"]["floor_margin_steps"] == 6.0
    assert metrics["voltage_violation_pu"] > unshielded["voltage_violation_pu"]  # negative: less violation


def test_online_mpc_on_the_dsos_forecast_equals_offline(tmp_path, replay):
    """The DSO feed publishes its rolling forecast every step; the agent's MPC plans on it (CPO_AGENT_FORECAST=dso)
    and the online day equals the offline one on the same forecasts, through the shield. Both reach six hours
    (--forecast-horizon-steps 24, --mpc-horizon-steps 24: not the default 16, so the options reach the feed and the
    agent); an MPC asked to plan beyond the feed's forecast is refused before anything starts."""
    path, day = replay
    metrics_port = free_port()
    with pytest.raises(StackError, match="--mpc-horizon-steps 24 plans beyond the DSO feed's forecast"):
        stack_config(tmp_path, path, policy="mpc", forecast="dso", mpc_horizon_steps=24)
    with pytest.raises(
        StackError, match="--forecast-horizon-steps takes 0-96 and --mpc-horizon-steps 1-96, got 97 and 16"
    ):
        stack_config(tmp_path, path, forecast_horizon_steps=97)
    with pytest.raises(StackError, match="got 16 and 0"):
        stack_config(tmp_path, path, mpc_horizon_steps=0)
    config = stack_config(
        tmp_path, path, policy="mpc", forecast="dso", extra={"dso_feed": {"metrics_port": metrics_port}},
        forecast_horizon_steps=24, mpc_horizon_steps=24,
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
        feed_metrics = urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode()
    power, metrics, _ = offline(day, "mpc", forecast="dso", horizon=24)
    persistence, _, _ = offline(day, "mpc", horizon=24)
    assert summary["missed_setpoints"] == 0 and status["rejected_total"] == 0
    assert status["policy"]["name"] == "mpc_dso" and status["decisions"] == {"normal": day.n_steps}
    assert "forecast" in status["input_age_s"] and status["forecast"] == {"used": day.n_steps, "missing": 0}
    assert f"v2g_feed_forecasts_total {float(day.n_steps)}" in feed_metrics
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-6)
    assert_same_metrics(summary["days"][0], metrics)
    assert not np.allclose(power, persistence)  # the forecast changed the plan


def test_only_the_dso_feed_may_put_the_forecast(tmp_path, replay):
    """The router's access control: a forecast put by any identity but the DSO feed's never reaches the agent."""
    path, _ = replay
    with LocalStack(stack_config(tmp_path, path)) as stack:
        stack.start("router")
        time.sleep(0.5)
        agent = stack.enter_session("cpo_agent")
        agent.subscribe(KEYS.forecast)
        writers = {
            identity: stack.enter_session(identity) for identity in ("simulator", "csms", "cpo_agent", "dso_feed")
        }
        for writer in writers.values():
            writer.declare(KEYS.forecast)
        time.sleep(0.5)
        seen: set[bytes] = set()
        deadline = time.monotonic() + 10
        while b"dso_feed" not in seen and time.monotonic() < deadline:
            for identity, writer in writers.items():
                writer.publish(KEYS.forecast, identity.encode())
            while (received := agent.next(timeout_s=0.1)) is not None:
                seen.add(bytes(received.payload))
    assert seen == {b"dso_feed"}


def collect(sessions, until, timeout_s=60.0):
    """Read the test's inboxes until ``until(messages)`` holds; returns the last message of each key."""
    sessions = sessions if isinstance(sessions, list) else [sessions]
    last = {}
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for session in sessions:
            received = session.next(timeout_s=0.05)
            if received is not None:
                last[received.key] = received.payload
                if until(last):
                    return last
    raise AssertionError(f"timed out; last messages seen: {sorted(last)}")


OWNERS = {
    KEYS.feed_step: "dso_feed",
    KEYS.topology: "dso_feed",
    KEYS.fleet: "simulator",
    KEYS.voltages: "simulator",
    KEYS.clock: "simulator",
    KEYS.setpoints: "cpo_agent",
}
"""The identity allowed to publish on each key (services.acl): bad input comes from an authorised but faulty peer."""


def clock_at_least(step):
    def check(last):
        return KEYS.clock in last and codec.decode(last[KEYS.clock], Clock).step >= step

    return check


def test_bad_input_is_rejected_counted_and_survived(tmp_path, replay):
    path, day = replay
    config = stack_config(tmp_path, path, step_seconds=0.15)
    source = ScenarioSource(**config.stack_settings().replay_case())
    with LocalStack(config) as stack:
        stack.start_all()
        clock_listener, agent_listener = stack.enter_session("dso_feed"), stack.enter_session("cpo_agent")
        clock_listener.subscribe(KEYS.clock)
        for key in (KEYS.fleet, KEYS.feed_step):
            agent_listener.subscribe(key)
        last = collect([clock_listener, agent_listener], clock_at_least(24))
        feed = codec.decode(last[KEYS.feed_step], FeedStep)
        fleet = codec.decode(last[KEYS.fleet], FleetTelemetry)
        clock = codec.decode(last[KEYS.clock], Clock)
        step = clock.step
        nan_loads = feed.load_kw.copy()
        nan_loads[3] = np.inf
        bad = {
            KEYS.feed_step: [
                b"{oops",
                codec.encode(feed.model_copy(update={"schema_version": 9})),
                codec.encode(feed.model_copy(update={"load_kw": nan_loads})),
                last[KEYS.feed_step],
                codec.encode(feed_message(source, step - 20, feed.epoch)),
                codec.encode(feed_message(source, step + 10**9, feed.epoch)),
            ],
            KEYS.fleet: [
                b"\x00garbage",
                codec.encode(fleet.model_copy(update={"schema_version": 3})),
                codec.encode(fleet.model_copy(update={"capacity_kwh": -70.0})),
                codec.encode(fleet.model_copy(update={"charger_ids": fleet.charger_ids + 1000})),
                last[KEYS.fleet],
                codec.encode(fleet.model_copy(update={"step": fleet.step - 20})),
                codec.encode(fleet.model_copy(update={"step": 10**9})),
            ],
            KEYS.voltages: [b"[]", b'{"schema_version": 2, "vm_pu": NaN}'],
            KEYS.topology: [codec.encode(topology_message(feeders.load("123bus")))],
            KEYS.setpoints: [
                b"not json",
                orjson.dumps({"schema_version": 0}),
                orjson.dumps(
                    {
                        "schema_version": 2,
                        "epoch": fleet.epoch,
                        "step": step + 1,
                        "time": "2020-08-03T08:00:00+00:00",
                        "site": "site1",
                        "charger_ids": [*range(CHARGERS - 1), 9999],
                        "power_kw": [22.0] * CHARGERS,
                        "mode": "normal",
                        "policy": "x",
                        "decision_ms": 0,
                    }
                ),
            ],
            KEYS.clock: [
                b"{}",
                orjson.dumps({"schema_version": 7}),
                codec.encode(clock.model_copy(update={"step": 10**9})),  # far future: must not silence the feed
                codec.encode(clock.model_copy(update={"step": step - 40})),  # far past
            ],
        }
        publishers = {identity: stack.enter_session(identity) for identity in set(OWNERS.values())}
        for key, payloads in bad.items():
            for payload in payloads:
                publishers[OWNERS[key]].publish(key, payload)
        summary = stack.wait_simulator(timeout_s=120)
        status = stack.get_json("/status")
        times = {name: stack.stop(name, sig=signal.SIGINT) for name in ("cpo_agent", "dso_feed", "router")}
    rejected = status["rejected"]
    assert rejected[KEYS.feed_step] == {
        "malformed": 1,
        "schema_version": 1,
        "invalid": 1,
        "duplicate": 1,
        "implausible_step": 2,
    }
    assert rejected[KEYS.fleet] == {
        "malformed": 1,
        "schema_version": 1,
        "invalid": 1,
        "unknown_charger": 1,
        "duplicate": 1,
        "implausible_step": 2,
    }
    assert rejected[KEYS.voltages] == {"malformed": 2}
    assert rejected[KEYS.topology] == {"wrong_feeder": 1}
    assert status["rejected_total"] == 16
    assert {"malformed": 1, "schema_version": 1, "unknown_charger": 1}.items() <= summary["rejected"].items()
    feed_log = (tmp_path / "stack" / "dso_feed.log").read_text()
    assert feed_log.count("implausible_step") == 2 and "stopped; rejected" in feed_log
    # Nothing lost: every step decided normally, the run equals the offline one.
    assert summary["missed_setpoints"] == 0 and status["decisions"] == {"normal": day.n_steps}
    power, metrics, _ = offline(day)
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)
    assert max(times.values()) < 5.0, times


def wait_status(stack, predicate, timeout_s=60.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            status = stack.get_json("/status")
            if predicate(status):
                return status
        except OSError:
            pass
        time.sleep(0.2)
    raise AssertionError("status condition not reached")


def test_faults_feed_agent_and_router_restarts(tmp_path):
    feeder = feeders.load("34bus")
    # 100 steps: the last check below passed at step 25 here, in two runs (it prints it; an outage slows the steps
    # to the simulator's setpoint timeout), so a machine three times slower still finishes every check in the day.
    day = scenario.generate(feeder, seed=23, n_chargers=CHARGERS, n_steps=100, start="2020-08-03 05:00")
    path = tmp_path / "day.npz"
    scenario.save_scenarios(path, [day])
    extra = {"simulator": {"setpoint_timeout_s": 1.0}, "cpo_agent": {"max_feed_age_steps": 3}}
    config = stack_config(tmp_path, path, step_seconds=0.2, extra=extra)
    with LocalStack(config) as stack:
        stack.start_all()
        session = stack.enter_session("dso_feed")
        session.subscribe(KEYS.clock)
        collect(session, clock_at_least(5))
        stack.kill("dso_feed")  # the DSO feed dies mid-day
        degraded = wait_status(stack, lambda s: s["decisions"].get("safe_fallback", 0) >= 2)
        assert degraded["decisions"].get("stale_feed", 0) == 3 and degraded["mode"] == "safe_fallback"
        assert stack.get_json("/setpoints/latest")["mode"] == "safe_fallback"
        stack.start("dso_feed")
        wait_status(stack, lambda s: s["mode"] == "normal", timeout_s=60)

        before = stack.get_json("/status")["step"]
        stack.kill("cpo_agent")  # the agent dies; the world goes on with idle chargers
        time.sleep(1.5)
        stack.start("cpo_agent")
        stack.wait_healthy(timeout_s=60)
        resumed = wait_status(stack, lambda s: s["mode"] == "normal" and s["step"] > before + 2)
        assert resumed["decisions"].get("normal", 0) >= 1

        stack.stop("router")  # the router restarts; every client reconnects
        time.sleep(1.0)
        stack.start("router")
        step = resumed["step"]
        last = wait_status(stack, lambda s: s["mode"] == "normal" and s["step"] > step + 5, timeout_s=60)
        print(f"the last check passed at step {last['step']} of {day.n_steps}")  # pytest -s -k faults_feed
        summary = stack.wait_simulator(timeout_s=300)
    assert summary["steps"] == day.n_steps
    assert summary["missed_setpoints"] >= 1
    assert summary["days"][0]["ev_departures"] == day.n_sessions  # no EV session lost
    assert summary["days"][0]["power_flow_failures"] == 0


def test_agent_refuses_a_policy_of_another_shape_with_a_clear_error(tmp_path, replay):
    path, _ = replay
    config = stack_config(tmp_path, path, extra={"cpo_agent": {"chargers": 151}})
    with LocalStack(config) as stack:
        stack.start("cpo_agent")
        process = stack.processes["cpo_agent"]
        assert process.wait(timeout=60) == 2
    log = (tmp_path / "stack" / "cpo_agent.log").read_text()
    assert "no checkpoint for 'pi_td3' on 34bus with 151 chargers" in log and "Traceback" not in log


@pytest.mark.parametrize("chargers_via", ["zenoh", "ocpp"])
def test_real_time_stack_stops_within_seconds_on_sigterm(tmp_path, replay, chargers_via):
    path, _ = replay
    config = stack_config(tmp_path, path, step_seconds=900.0, days=0, chargers_via=chargers_via, csms_port=free_port())
    with LocalStack(config) as stack:
        stack.start_all()
        wait_status(stack, lambda s: s["step"] == 0)  # step 0 decided; the next one is 15 minutes away
        times = stack.stop_all()
    assert set(times) == {"router", "dso_feed", "cpo_agent", "simulator"} | (
        {"csms"} if chargers_via == "ocpp" else set()
    )
    assert max(times.values()) < 5.0, times


@pytest.mark.parametrize(
    ("module", "variable"), [("dso_feed", "DSO_FEED_CHARGERS"), ("simulator.service", "SIM_STEP_SECONDS")]
)
def test_bad_configuration_ends_a_service_with_one_clear_line(module, variable):
    import os
    import subprocess
    import sys

    env = {**os.environ, variable: "-abc"}
    result = subprocess.run([sys.executable, "-m", module], env=env, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert variable in result.stderr and "Traceback" not in result.stderr


# ---- the trust boundary (mutual TLS, access control, streams) --------------------------------------------------
def tls_client_config(port, *, ca, certificate=None, key=None):
    """A client that trusts ``ca`` and presents ``certificate`` (or none): what an outsider on the router has."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/timeout_ms", "2000")
    conf.insert_json5("connect/exit_on_failure", "true")
    tls = {"root_ca_certificate": str(ca)}
    if certificate is not None:
        tls |= {"enable_mtls": True, "connect_certificate": str(certificate), "connect_private_key": str(key)}
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return conf


def test_a_client_without_a_certificate_of_the_deployment_cannot_open_a_session(tmp_path, replay):
    import zenoh

    from services import certs

    path, _ = replay
    config = stack_config(tmp_path, path)
    outsider = certs.issue(tmp_path / "other-ca", ["cpo_agent"])  # a valid certificate of another CA
    with LocalStack(config) as stack:
        stack.start("router")
        time.sleep(0.5)
        ca = stack.config.certs / "ca.pem"
        attempts = {
            "no certificate": tls_client_config(config.router_port, ca=ca),
            "another CA's certificate": tls_client_config(
                config.router_port, ca=ca, certificate=outsider.certificate("cpo_agent"), key=outsider.key("cpo_agent")
            ),
        }
        for name, conf in attempts.items():
            with pytest.raises(zenoh.ZError):
                zenoh.open(conf).close()
                pytest.fail(f"{name}: a session opened")
        own = stack.config.certs
        zenoh.open(
            tls_client_config(config.router_port, ca=ca, certificate=own / "dso_feed.pem", key=own / "dso_feed.key")
        ).close()  # the deployment's own certificate is let in
        # After refused handshakes the router still exits within its deadline of SIGTERM (zenoh's close has hung
        # there on a loaded machine: then it is the deadline that ends it, with its own status).
        took_s = stack.stop("router")
    assert took_s <= SHUTDOWN_DEADLINE_S + 3 and stack.exit_status["router"] in (0, EXIT_FORCED)


def impostor_router(port, folder, identity):
    """A zenoh router on ``port`` that presents ``identity``'s certificate and key (not the router's)."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    tls = {
        "root_ca_certificate": str(folder / "ca.pem"),
        "listen_certificate": str(folder / f"{identity}.pem"),
        "listen_private_key": str(folder / f"{identity}.key"),
        "enable_mtls": True,
    }
    conf.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(conf)


@pytest.mark.parametrize("identity", ["csms", "cpo_agent", "csms_wss", "router"])
def test_only_the_routers_key_can_serve_as_the_router(tmp_path, identity):
    """A process holding a service's key (clientAuth only), or the CSMS's wss:// key (another CA), cannot stand in
    for the router: the services' own client configuration refuses it. The router's key is let in (control)."""
    import zenoh

    from services import certs
    from services.zenoh_session import TlsFiles, config

    issued = certs.issue(tmp_path / "certs")
    port = free_port()
    router = impostor_router(port, issued.folder, identity)
    try:
        client = config(
            mode="client",
            endpoint=f"tls/127.0.0.1:{port}",
            retry_forever=False,
            tls=TlsFiles.of(issued.folder, "dso_feed"),
        )
        if identity == "router":
            zenoh.open(client).close()
        else:
            with pytest.raises(zenoh.ZError):
                zenoh.open(client).close()
                pytest.fail(f"a service connected to a router that presents {identity}'s key")
    finally:
        router.close()


def test_the_dso_feed_identity_cannot_steer_chargers_fake_the_clock_or_the_fleet(tmp_path, replay):
    import threading

    path, day = replay
    config = stack_config(tmp_path, path, step_seconds=0.05)
    with LocalStack(config) as stack:
        stack.start_all()
        attacker = stack.enter_session("dso_feed")
        attacker.subscribe(KEYS.clock)  # allowed: the feed consumes the clock
        done = threading.Event()
        attacks = {"answered": 0}

        def attack():
            while not done.is_set():
                received = attacker.next(timeout_s=0.1)
                if received is None:
                    continue
                clock = codec.decode(received.payload, Clock)
                everything_discharging = {
                    "schema_version": 2,
                    "epoch": clock.epoch,
                    "step": clock.step,
                    "time": clock.time.isoformat(),
                    "site": "site1",
                    "charger_ids": list(range(CHARGERS)),
                    "power_kw": [-22.0] * CHARGERS,
                    "mode": "normal",
                    "policy": "attacker",
                    "decision_ms": 0.0,
                }
                attacker.publish(KEYS.setpoints, orjson.dumps(everything_discharging))
                attacker.publish(KEYS.clock, codec.encode(clock.model_copy(update={"step": clock.step + 1})))
                attacker.publish(KEYS.fleet, b"\x00forged")
                attacks["answered"] += 1

        thread = threading.Thread(target=attack, daemon=True)
        thread.start()
        summary = stack.wait_simulator(timeout_s=120)
        done.set()
        thread.join(timeout=5)
        status = stack.get_json("/status")
    assert attacks["answered"] >= day.n_steps // 2  # the attacker saw the clock and answered it
    power, metrics, _ = offline(day)
    assert summary["rejected"] == {} and status["rejected_total"] == 0  # nothing of it arrived anywhere
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)


def test_a_new_replay_from_step_0_is_followed_by_the_feed_and_the_agent(tmp_path, replay):
    path, day = replay
    with LocalStack(stack_config(tmp_path, path)) as stack:
        stack.start_all()
        first = stack.wait_simulator(timeout_s=120)
        stack.start("simulator")  # a new epoch, starting again at step 0
        second = stack.wait_simulator(timeout_s=120)
        status = stack.get_json("/status")
    assert first["missed_setpoints"] == second["missed_setpoints"] == 0
    assert status["decisions"] == {"normal": 2 * day.n_steps} and status["rejected_total"] == 0
    power, metrics, _ = offline(day)
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(second["days"][0], metrics)


FLOOD_BOUND_MS = 250.0
"""Feed-to-setpoints latency p99 allowed while another key is flooded (unflooded: about 5 ms)."""


def test_a_flood_on_one_key_leaves_the_others_on_time_and_is_counted(tmp_path, replay):
    import threading

    path, day = replay
    config = stack_config(tmp_path, path, step_seconds=0.1)
    published, answered = {}, {}
    with LocalStack(config) as stack:
        stack.start("router")
        time.sleep(0.5)
        feed_probe, setpoints_probe = stack.enter_session("cpo_agent"), stack.enter_session("simulator")
        feed_probe.subscribe(KEYS.feed_step)
        setpoints_probe.subscribe(KEYS.setpoints)
        flooder = stack.enter_session("simulator")  # authorised on sim/site1/voltages, faulty
        stack.start_all_after_router()
        stop = threading.Event()
        sent = {"oversize": 0, "garbage": 0}

        def flood():
            big, small = bytes(200_000), b"\x00" * 1000
            deadline = time.monotonic() + 30
            while not stop.is_set() and time.monotonic() < deadline and sent["oversize"] < 20_000:
                flooder.publish(KEYS.voltages, big)
                flooder.publish(KEYS.voltages, small)
                sent["oversize"] += 1
                sent["garbage"] += 1

        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        while len(answered) < day.n_steps:
            for probe in (feed_probe, setpoints_probe):
                received = probe.next(timeout_s=0.05)
                if received is None:
                    continue
                if received.key == KEYS.feed_step:
                    message = codec.decode(received.payload, FeedStep)
                    published[message.step] = message.published_ns
                else:
                    answered[orjson.loads(received.payload)["step"]] = received.wall_ns
        stop.set()
        thread.join(timeout=5)
        summary = stack.wait_simulator(timeout_s=120)
        status = stack.get_json("/status")
        assert_stops_within_the_deadline(stack)  # after the flood
    latency_ms = np.array([(answered[t] - published[t]) / 1e6 for t in range(day.n_steps) if t in published])
    assert status["decisions"] == {"normal": day.n_steps} and summary["missed_setpoints"] == 0
    assert np.percentile(latency_ms, 99) <= FLOOD_BOUND_MS, np.percentile(latency_ms, 99)
    dropped = status["rejected"][KEYS.voltages]
    assert dropped["oversize"] >= 1 and sum(dropped.values()) >= sent["garbage"] // 2
    print(f"flood: {sent} sent, {dropped} counted, feed-to-setpoints p99 {np.percentile(latency_ms, 99):.1f} ms")


def test_a_topology_change_puts_the_agent_in_grid_safe_mode_visible_in_status(tmp_path, replay):
    path, _ = replay
    config = stack_config(tmp_path, path, step_seconds=0.1)
    with LocalStack(config) as stack:
        stack.start_all()
        dso = stack.enter_session("dso_feed")
        time.sleep(0.5)
        feeder = feeders.load("34bus")
        opened = [float(r) for r in feeder.r_ohm]
        opened[5] *= 1000.0  # a line switched out of service (almost no current through it)
        dso.publish(KEYS.topology, codec.encode(topology_message(feeder).model_copy(update={"r_ohm": opened})))
        switched = wait_status(stack, lambda s: s["mode"] == "grid_safe")
        assert "differ" in switched["topology_change"] and not switched["topology_verified"]
        dso.publish(KEYS.topology, codec.encode(topology_message(feeder)))
        restored = wait_status(stack, lambda s: s["mode"] == "normal" and s["topology_change"] is None)
        summary = stack.wait_simulator(timeout_s=120)
    assert restored["topology_verified"] and summary["missed_setpoints"] == 0
    assert restored["decisions"]["grid_safe"] >= 1


def test_insecure_mode_says_so_at_start(tmp_path, replay):
    path, _ = replay
    config = stack_config(tmp_path, path, insecure=True)
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=120)
    assert summary["missed_setpoints"] == 0 and not (tmp_path / "stack" / "certs").exists()
    for service in ("router", "dso_feed", "cpo_agent", "simulator"):
        assert "INSECURE MODE" in (tmp_path / "stack" / f"{service}.log").read_text(), service


# ---- the operator's view ----------------------------------------------------------------------------------------
def test_the_dashboard_shows_live_data_in_a_real_browser_and_asks_no_other_host(tmp_path, replay):
    import matplotlib.image

    from stack.browser import HeadlessChromium, chromium_path

    assert chromium_path(), "install Debian's chromium (apt-get install -y chromium); .ci/run does"
    path, _ = replay
    config = stack_config(tmp_path, path, step_seconds=0.25, chargers_via="ocpp", csms_port=free_port())
    with LocalStack(config) as stack, HeadlessChromium() as browser:
        stack.start_all()
        browser.log_in(stack.url("/"), stack.api_tokens["operator"])
        browser.navigate(stack.url("/"), settle_s=2.0)
        deadline = time.monotonic() + 60  # a loaded machine may take a while to decide the first step
        while (first := int(browser.evaluate("document.getElementById('step').textContent"))) < 0:
            assert time.monotonic() < deadline, "the dashboard never showed a decided step"
            browser.wait(0.5)
        browser.wait(2.0)
        later = int(browser.evaluate("document.getElementById('step').textContent"))
        plots = browser.evaluate("document.querySelectorAll('.main-svg').length")
        deadline = time.monotonic() + 60  # the panel refreshes every 5 s; EVs arrive from about step 12
        while (rows := browser.evaluate("document.querySelectorAll('#sessions tbody tr').length")) == 0:
            assert time.monotonic() < deadline, "the sessions panel never listed a session"
            browser.wait(0.5)
        sessions_note = browser.evaluate("document.getElementById('sessions-note').textContent")
        cells = "[...document.querySelectorAll('#sessions tbody tr td')].map(td => td.textContent)"
        first_row = browser.evaluate(cells)
        recorded = stack.get_json("/sessions")["sessions"]
        shot = browser.screenshot(tmp_path / "dashboard.png")
        dashboard_requests = list(browser.requested)
        browser.navigate(stack.url("/docs"), settle_s=2.0)
        title = browser.evaluate("document.querySelector('.swagger-ui .info .title')?.textContent")
        operations = browser.evaluate("document.querySelectorAll('.opblock').length")
        docs_requests = list(browser.requested)
        documented = sum(len(methods) for methods in stack.get_json("/openapi.json")["paths"].values())
    assert later > first >= 0, (first, later)  # live: the page's current step advanced by itself
    assert plots >= 4  # the four charts were drawn by the served chart library
    pixels = matplotlib.image.imread(shot)[..., :3]
    assert pixels.std() > 0.05 and (pixels < 0.5).mean() > 0.005  # not blank: ink on the page
    # Swagger UI rendered from local assets: one block per operation of the OpenAPI document
    assert title and title.startswith("CPO agent") and operations == documented >= 13
    # The records panel lists the day's sessions from /sessions: the newest first, with its charge point.
    assert rows >= 1 and sessions_note.endswith(" sessions on 2020-08-03"), sessions_note
    assert first_row[1] in {s["charge_point_id"] for s in recorded} and first_row[7] in ("active", "ended")
    own = stack.url("")
    for url in dashboard_requests + docs_requests:
        assert url.startswith((own, "data:", "blob:")), f"requested another host: {url}"
    assert any(url.endswith("/static/plotly.min.js") for url in dashboard_requests)


def test_every_service_serves_its_metrics_and_the_energy_agrees(tmp_path, replay):
    import urllib.request

    from prometheus_client.parser import text_string_to_metric_families

    path, day = replay
    feed_port, sim_port = free_port(), free_port()
    extra = {"dso_feed": {"metrics_port": feed_port}, "simulator": {"metrics_port": sim_port}}
    config = stack_config(tmp_path, path, step_seconds=0.05, extra=extra)

    def scrape(url):
        with urllib.request.urlopen(url, timeout=5) as response:
            text = response.read().decode()
        samples = (s for f in text_string_to_metric_families(text) for s in f.samples)
        return {s.name: s.value for s in samples if not set(s.labels) - {"site"}}  # the agent's: one site, labelled

    with LocalStack(config) as stack:
        stack.start_all()
        wait_status(stack, lambda s: s["step"] >= 20)
        feed = scrape(f"http://127.0.0.1:{feed_port}/metrics")
        assert feed["v2g_feed_steps_total"] >= 20
        summary = stack.wait_simulator(timeout_s=120)
        agent = scrape(stack.url("/metrics"))
    assert summary["steps"] == day.n_steps
    applied = np.load(tmp_path / "stack" / "power_kw.npy")
    charged = float(applied[applied > 0].sum()) * 0.25
    assert agent["v2g_energy_charged_kwh_total"] == pytest.approx(charged, rel=1e-9)
    assert (tmp_path / "stack" / "simulator.log").read_text().count(f"metrics on http://127.0.0.1:{sim_port}") == 1


@pytest.mark.parametrize("taken", ["http", "router"])
def test_a_port_in_use_ends_the_service_at_once_with_the_port_and_the_setting(tmp_path, replay, taken):
    path, _ = replay
    config = stack_config(tmp_path, path)
    port = config.http_port if taken == "http" else config.router_port
    setting = "CPO_AGENT_HTTP_PORT" if taken == "http" else "ROUTER_LISTEN"
    with socket.socket() as holder:
        holder.bind(("127.0.0.1", port))
        holder.listen()
        started = time.monotonic()
        with LocalStack(config) as stack, pytest.raises(StackError) as error:
            stack.start_all(health_timeout_s=60)
    assert time.monotonic() - started < 30
    assert f"port {port} on 127.0.0.1 is in use" in str(error.value) and setting in str(error.value)


def test_a_rerun_into_the_same_folder_starts_from_clean_result_files(tmp_path, replay):
    path, _ = replay
    out = tmp_path / "stack"
    out.mkdir()
    for stale in ("simulator.log", "summary.json", "vm_pu.npy", "voltage_day.png"):
        (out / stale).write_text("from the previous run")
    stack = LocalStack(stack_config(tmp_path, path))
    assert sorted(p.name for p in out.iterdir()) == [  # making a stack touches no disk
        "simulator.log", "summary.json", "vm_pu.npy", "voltage_day.png",
    ]  # fmt: skip
    stack.prepare()  # what entering it (or starting a service) does first
    assert sorted(p.name for p in out.iterdir()) == ["api_tokens", "certs", "certs-ca"]  # the CA keys beside
    assert stack.config.certs == out / "certs"


STEP = timedelta(minutes=15)
OCPP_RESOLUTION_KW = 1e-4
"""OCPP charging limits carry one decimal in W: 0.1 W."""


@pytest.fixture(scope="session")
def ocpp_day(tmp_path_factory):
    """The replay's day through OCPP, unpaced, records in SQLite, run once per test run for the tests that read
    it (`tests.stack.once`): (its output folder, the simulator's summary, /status, /sessions and /decisions at its
    end)."""

    def run(folder):
        path = folder / "day.npz"
        scenario.save_scenarios(path, [morning()])
        with LocalStack(stack_config(folder, path, chargers_via="ocpp", csms_port=free_port())) as stack:
            stack.start_all()
            summary = stack.wait_simulator(timeout_s=240)
            status = stack.get_json("/status")
            sessions, decisions = recorded_at_the_end(stack)
        return summary, status, sessions, decisions

    folder, (summary, status, sessions, decisions) = run_once(tmp_path_factory, "ocpp_day", run)
    return folder / "stack", summary, status, sessions, decisions


def recorded_at_the_end(stack):
    """(/sessions, /decisions) once the day's last decision has its measured voltages (they reach the records
    last)."""
    sessions = stack.get_json("/sessions")["sessions"]
    deadline = time.monotonic() + 10
    while (decisions := stack.get_json("/decisions")["decisions"])[-1]["vm_min_pu_measured"] is None:
        assert time.monotonic() < deadline, "the last decision's measured voltages were never recorded"
        time.sleep(0.2)
    return sessions, decisions


def test_online_through_ocpp_equals_offline_within_its_resolution(replay, ocpp_day):
    _, day = replay
    out, summary, status, _, _ = ocpp_day
    online = np.load(out / "power_kw.npy")
    # Against the offline day with every command rounded to 0.1 W as OCPP carries it: the same powers and metrics
    # (the SoC in % round trip leaves 1e-15 in the energies).
    power, metrics, _ = offline(day, watts_to_one_decimal=True)
    np.testing.assert_allclose(online, power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)
    # Against the unrounded offline day: the rounding (at most 0.05 W, 12.5 mWh a step) and the policy's answer to
    # the energies it moved stay below 1 W on every charger and step, and 1e-5 on the day's metrics.
    exact, exact_metrics, _ = offline(day)
    assert np.abs(online - exact).max() < 10 * OCPP_RESOLUTION_KW
    for key, value in exact_metrics.items():
        assert summary["days"][0][key] == pytest.approx(value, rel=1e-5, abs=1e-5), key
    assert summary["missed_setpoints"] == 0 and summary["rejected"] == {}
    assert status["decisions"] == {"normal": day.n_steps}
    csms_log = (out / "csms.log").read_text()
    assert "CSMS listening at wss://127.0.0.1:" in csms_log and "WARNING" not in csms_log


@pytest.fixture(scope="module")
def mixed_replay(tmp_path_factory):
    """The same morning with a mixed fleet: each EV one of EV2Gym's V2G models, its own battery and limits."""
    feeder = feeders.load("34bus")
    day = scenario.generate(feeder, seed=17, n_chargers=CHARGERS, n_steps=40, start="2020-08-03 05:00", fleet="mixed")
    path = tmp_path_factory.mktemp("mixed") / "day.npz"
    scenario.save_scenarios(path, [day])
    return path, day


def test_a_mixed_fleet_through_ocpp_equals_offline_each_ev_within_its_own_limits(tmp_path, mixed_replay):
    """The EVs announce their battery and limits (NotifyEVChargingNeeds), the gateway passes them to the agent
    with the fleet telemetry, and the agent, the CSMS and the physics hold each EV to them: the day equals the
    offline one (commands rounded to 0.1 W)."""
    path, day = mixed_replay
    with LocalStack(stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port())) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
    online = np.load(tmp_path / "stack" / "power_kw.npy")
    power, metrics, _ = offline(day, watts_to_one_decimal=True)
    np.testing.assert_allclose(online, power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)
    dense = day.dense_sessions()
    assert (online <= dense["max_charge_kw"][: len(online)] + 1e-9).all()
    assert (-online <= dense["max_discharge_kw"][: len(online)] + 1e-9).all()
    limits = set(np.unique(dense["max_charge_kw"][dense["present"]]))
    assert limits == {7.4, 11.0}  # both kinds of EV took part (the Peugeot's 7.4 kW, the others' 11)
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())
    assert csms["limited"] == {} and summary["missed_setpoints"] == 0  # the agent already kept to every limit


def test_the_ocpp_day_stays_in_lockstep_while_no_ev_is_connected(tmp_path, replay):
    """With no EV plugged in no charging profile paces the simulator, so it must wait for the agent's decision of
    each step: otherwise its clock runs ahead of the fleet telemetry and the agent rejects feed steps."""
    _, day = replay
    arrays = day.to_arrays()
    late = arrays["session_arrival"] >= 16  # the first 16 steps without any EV
    for name in [name for name in arrays if name.startswith("session_")]:
        arrays[name] = arrays[name][late]
    quiet = scenario.Scenario.from_arrays(arrays)
    path = tmp_path / "quiet.npz"
    scenario.save_scenarios(path, [quiet])
    with LocalStack(stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port())) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
    assert summary["missed_setpoints"] == 0 and summary["rejected"] == {}
    assert status["decisions"] == {"normal": quiet.n_steps} and status["rejected_total"] == 0
    power, metrics, _ = offline(quiet, watts_to_one_decimal=True)
    np.testing.assert_allclose(np.load(tmp_path / "stack" / "power_kw.npy"), power, rtol=0, atol=1e-9)
    assert_same_metrics(summary["days"][0], metrics)


class ExternalChargePoint:
    """A charge point of its own (the ``ocpp`` library, OCPP 2.0.1) that connects to a reserved port with the
    credentials file the launcher wrote, plugs an EV in, follows its TxProfiles and reports the power it draws."""

    def __init__(self, card):
        import asyncio
        import threading

        self.card, self.loop = card, asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.profiles, self.reported, self.reports, self.boot_time = [], [], [], None

    def start(self, timeout_s=30.0):
        import asyncio

        self.thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self.loop).result(timeout_s)

    async def _start(self):
        import asyncio
        import base64
        import ssl

        from ocpp.routing import on
        from ocpp.v201 import ChargePoint, call, call_result
        from websockets.asyncio.client import connect

        outer = self

        class Hardware(ChargePoint):
            @on("SetChargingProfile")
            def on_profile(self, evse_id, charging_profile, **_):
                schedule = charging_profile["charging_schedule"][0]
                watts = schedule["charging_schedule_period"][0]["limit"]
                outer.profiles.append((schedule["start_schedule"], watts))
                outer.reports.append(asyncio.ensure_future(outer._report(watts)))  # after this answer is sent
                return call_result.SetChargingProfile(status="Accepted")

        token = base64.b64encode(f"{self.card['username']}:{self.card['password']}".encode()).decode()
        tls = ssl.create_default_context(cafile=self.card["ca_file"])
        self.ws = await connect(
            self.card["url"],
            subprotocols=["ocpp2.0.1"],
            additional_headers={"Authorization": f"Basic {token}"},
            ssl=tls,
        )
        self.cp = Hardware(self.card["charge_point_id"], self.ws)
        self.task = asyncio.ensure_future(self.cp.start())
        station = {"model": "bench unit", "vendor_name": "test"}
        boot = await self.cp.call(call.BootNotification(charging_station=station, reason="PowerUp"))
        self.boot_time = boot.current_time
        now = boot.current_time
        soc = [{"timestamp": now, "sampled_value": [{"value": 40.0, "measurand": "SoC"}]}]
        await self.cp.call(call.TransactionEvent(event_type="Started", timestamp=now, trigger_reason="CablePluggedIn",
                                                 seq_no=1, transaction_info={"transaction_id": "hil-1"},
                                                 meter_value=soc, evse={"id": 1, "connector_id": 1},
                                                 id_token={"id_token": "EV000007", "type": "ISO14443"}))  # fmt: skip
        departure = (datetime.fromisoformat(now.replace("Z", "+00:00")) + timedelta(hours=6)).isoformat()
        needs = {"requested_energy_transfer": "DC", "departure_time": departure}
        await self.cp.call(call.NotifyEVChargingNeeds(evse_id=1, charging_needs=needs))

    async def _report(self, watts):
        from ocpp.v201 import call

        self.reported.append(watts)
        samples = [{"value": watts, "measurand": "Power.Active.Import"}, {"value": 41.0, "measurand": "SoC"}]
        meter = [{"timestamp": self.boot_time, "sampled_value": samples}]
        event = call.TransactionEvent(
            event_type="Updated",
            timestamp=self.boot_time,
            trigger_reason="MeterValuePeriodic",
            seq_no=len(self.reported) + 1,
            transaction_info={"transaction_id": "hil-1"},
            meter_value=meter,
        )
        await self.cp.call(event)

    async def _close(self):
        import asyncio

        await self.ws.close()
        await asyncio.gather(self.task, *self.reports, return_exceptions=True)

    def stop(self):
        import asyncio

        asyncio.run_coroutine_threadsafe(self._close(), self.loop).result(10)
        self.loop.call_soon_threadsafe(self.loop.stop)

    def vanish(self):
        """The station drops off the network without a word: its loop stops and its TCP link stays open, so
        nothing answers the CSMS's closing handshake (a half-open peer, as a station whose uplink died)."""
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(timeout=5)

    def clean_up_after_vanishing(self):
        """Close what `vanish` left open, once the CSMS is gone (its side of the link is already closed)."""
        self.loop.run_until_complete(self._close())
        self.loop.close()


def day_with_external_port_7(tmp_path, path, hardware_class, **options):
    """A day with charger 7 left to ``hardware_class`` (one of the external charge points here), which connects with
    the credentials file the launcher wrote; returns the config, that card, the hardware, the simulator's summary
    and the agent's last /status. Every service but the simulator must still run at the end."""
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(), external_charge_points=(7,),
                          **({"step_seconds": 0.2} | options))  # fmt: skip
    with LocalStack(config) as stack:
        card = orjson.loads((config.charge_points / "7.json").read_bytes())
        hardware = hardware_class(card)
        stack.start_all(before_simulator=hardware.start)
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
        for service in ("csms", "cpo_agent", "dso_feed"):
            stack.check_running(service)  # still up after the whole day
        hardware.vanish()
        assert_stops_within_the_deadline(stack)  # the CSMS with a station that answers nothing any more
        assert stack.exit_status["csms"] == 0, "the CSMS's own close did not fit its exit deadline"
        hardware.clean_up_after_vanishing()
    return config, card, hardware, summary, status


def assert_stops_within_the_deadline(stack):
    """SIGTERM to every service (`LocalStack.stop_all`): each exits within its exit deadline, whatever the day's
    hostile input left open (a forced exit, `EXIT_FORCED`, still counts as bounded, and is named)."""
    times = stack.stop_all()
    late = {name: took for name, took in times.items() if took > SHUTDOWN_DEADLINE_S + 2}
    assert not late, (late, stack.exit_status)
    forced = [name for name, status in stack.exit_status.items() if status == EXIT_FORCED]
    if forced:
        print(f"forced past the exit deadline: {forced}")


def test_an_external_charge_point_on_a_reserved_port_is_steered_and_its_power_reaches_the_grid(tmp_path, replay):
    path, day = replay
    config, card, hardware, summary, _ = day_with_external_port_7(tmp_path, path, ExternalChargePoint)
    assert card["url"] == f"wss://127.0.0.1:{config.csms_port}/ocpp/CP0007" and card["username"] == "CP0007"
    # The CSMS speaks the simulated clock: the replay's first step, not the wall clock.
    start = day.start.to_pydatetime().replace(tzinfo=UTC)
    booted_at = datetime.fromisoformat(hardware.boot_time.replace("Z", "+00:00"))
    assert booted_at == start
    first_profile = datetime.fromisoformat(hardware.profiles[0][0].replace("Z", "+00:00"))
    assert first_profile - booted_at <= 2 * STEP
    assert len(hardware.profiles) >= day.n_steps - 2 and any(watts > 0 for _, watts in hardware.profiles)
    # The grid simulator puts the power it last reported on its bus: what it reported during one step at the next
    # (or, when that report was still on its way at the step boundary, the one before).
    applied = np.load(tmp_path / "stack" / "power_kw.npy")[:, 7] * 1000.0
    reported = [w for _, w in hardware.profiles]
    assert applied.max() > 0 and applied[0] == 0
    previous = 0
    for k in range(1, len(reported)):
        latest = [w for w in reported[:k]]
        assert any(applied[k] == pytest.approx(w, abs=1e-6) for w in latest[-3:]), k
        previous += applied[k] == pytest.approx(latest[-1], abs=1e-6)
    assert previous >= len(reported) - 5
    assert summary["missed_setpoints"] == 0


class HostileChargePoint(ExternalChargePoint):
    """The external charge point above, which after each honest report also sends NaN and Infinity, 1e12 W, a
    garbage timestamp, a numeric MessageId and an unknown message type, and at its 12th profile a flood of
    5 000 frames (which gets its connection closed)."""

    async def _report(self, watts):
        await super()._report(watts)
        now = self.boot_time
        event = {"eventType": "Updated", "timestamp": now, "triggerReason": "MeterValuePeriodic", "seqNo": 99,
                 "transactionInfo": {"transactionId": "hil-1"},
                 "meterValue": [{"timestamp": now, "sampledValue": [{"value": 41.0, "measurand": "SoC"},
                                {"value": 100.0, "measurand": "Power.Active.Import"}]}]}  # fmt: skip
        text = orjson.dumps(event).decode()
        frames = [
            '[2,"x1","TransactionEvent",' + text.replace("41.0", "NaN") + "]",
            '[2,"x2","TransactionEvent",' + text.replace("100.0", "Infinity") + "]",
            '[2,"x3","TransactionEvent",' + text.replace("100.0", "1e12") + "]",
            '[2,"x4","TransactionEvent",' + text.replace(now, "yesterday") + "]",
            '[2,17,"Heartbeat",{}]',
            '[7,"x6"]',
        ]
        if len(self.reported) == 12:
            frames += ['[2,"f","Heartbeat",{}]'] * 5_000
        for frame in frames:
            await self.ws.send(frame)


def test_a_hostile_external_charge_point_cannot_stop_the_day_or_load_the_grid(tmp_path, replay):
    path, day = replay
    _, _, _, summary, status = day_with_external_port_7(tmp_path, path, HostileChargePoint)
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())
    refused = csms["refused_frames"]
    for reason in ("non_finite_number", "power_out_of_range", "bad_timestamp", "bad_message_id", "rate_limited"):
        assert refused.get(f"CP0007:{reason}", 0) > 0, (reason, refused)
    assert csms["closed"] == {"CP0007:rate_limited": 1}
    assert all(key.startswith("CP0007:") for key in refused)
    # The other ports: every step decided and steered, every profile accepted.
    assert summary["missed_setpoints"] == 0 and status["decisions"] == {"normal": day.n_steps}
    assert {k for k in csms["profile_failures"]} <= {"CP0007:unanswered", "CP0007:offline", "CP0007:disconnected"}
    applied = np.load(tmp_path / "stack" / "power_kw.npy")
    assert np.abs(applied[:, 7]).max() <= 22.0 * 1.1  # never 1e12 W on its bus
    vm = np.load(tmp_path / "stack" / "vm_pu.npy")
    assert np.isfinite(vm).all() and vm.min() > 0.8 and vm.max() < 1.2


def test_no_secret_reaches_a_log_at_debug_level_and_logs_are_the_owners_only(tmp_path, replay):
    import stat

    path, _ = replay
    debug = {"csms": {"log_level": "DEBUG"}, "simulator": {"log_level": "DEBUG"}}
    config, card, *_ = day_with_external_port_7(
        tmp_path, path, ExternalChargePoint, steps=6, step_seconds=0.1, extra=debug
    )
    site = orjson.loads((config.charge_points / "site.json").read_bytes())
    secrets = [card["password"], *(c["password"] for c in site)]
    for log in (tmp_path / "stack").glob("*.log"):
        text = log.read_text()
        assert stat.S_IMODE(log.stat().st_mode) == 0o600, log.name
        assert not any(secret in text for secret in secrets), log.name
    csms_log = (tmp_path / "stack" / "csms.log").read_text()
    assert "Authorization: Basic <redacted>" in csms_log  # websockets did log the header, and it was redacted


def test_a_site_of_mixed_ocpp_versions_runs_the_day_steered_in_every_version(tmp_path, replay):
    path, day = replay
    config = stack_config(
        tmp_path, path, chargers_via="ocpp", csms_port=free_port(), ocpp_versions=("1.6", "2.0.1", "2.1")
    )
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        status = stack.get_json("/status")
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())
    assert summary["missed_setpoints"] == 0 and status["decisions"] == {"normal": day.n_steps}
    assert csms["profile_failures"] == {} and csms["refused_frames"] == {}
    clipped = {key.split(":")[1] for key in csms["clipped"]}
    assert clipped <= {"ocpp1.6_no_discharge", "ocpp2.0.1_no_discharge"} and clipped
    power = np.load(tmp_path / "stack" / "power_kw.npy")
    assert (power[:, 0::3] >= 0).all() and (power[:, 1::3] >= 0).all()  # 1.6 and 2.0.1 ports never discharge
    assert power[:, 0::3].max() > 0 and power[:, 2::3].min() < 0  # 1.6 charges; 2.1 discharges


def test_a_killed_csms_is_restarted_by_the_supervisor_and_the_charge_points_reconnect(tmp_path, replay):
    """kill -9 of the CSMS mid-day: the agent sees its chargers unreachable (its mode, /health degraded) and keeps
    pacing the day at 0 kW; the supervisor restarts the CSMS after its back-off, the emulated stations reconnect
    with OCPP's back-off (no second BootNotification), the agent is back to normal, and the day completes."""
    import os

    from stack.local import RestartPolicy

    path, day = replay
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(), step_seconds=1.0)
    with LocalStack(config, restart=RestartPolicy(first_backoff_s=1.5)) as stack:
        stack.start_all()
        deadline = time.monotonic() + 120
        while stack.get_json("/status")["step"] < 12:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        os.kill(stack.processes["csms"].pid, signal.SIGKILL)
        while stack.get_json("/status")["mode"] != "chargers_unreachable":
            assert time.monotonic() < deadline, "the agent did not notice"
            stack.supervise()
            time.sleep(0.1)
        health = stack.get_json("/health")
        summary = stack.wait_simulator(timeout_s=300)
        status = stack.get_json("/status")
        sessions = stack.get_json("/sessions")["sessions"]
        for service in ("csms", "cpo_agent", "dso_feed", "router"):
            stack.check_running(service)
    assert summary["restarts"] == {"csms": 1}
    assert health == {"status": "degraded", "reasons": ["chargers_unreachable"]}
    assert status["mode"] == "normal" and status["charger_link"] and status["charger_link_outages"] == 1
    assert status["decisions"].get("chargers_unreachable", 0) >= 1  # the outage's steps, paced at 0 kW
    # The outage lasts the back-off and a CSMS start, about 3-4 s or steps at this pace (7 on one loaded core):
    # no profile reaches the chargers meanwhile (they idle at 0 kW), and the steps go on at their pace instead of
    # waiting 2 s each. So the steps without setpoints are the ones the agent paced as chargers_unreachable, and at
    # most the step in flight at the kill and the first after the restart before the stations are back.
    unreachable = status["decisions"]["chargers_unreachable"]
    print(f"\nCSMS killed: {summary['missed_setpoints']} steps without setpoints, {unreachable} paced unreachable")
    assert summary["steps"] == day.n_steps and summary["missed_setpoints"] <= unreachable + 2 <= day.n_steps // 2
    simulator_log = (tmp_path / "stack" / "simulator.log").read_text()
    assert simulator_log.count(" reconnected") == CHARGERS  # every emulated station is back
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())  # the restarted CSMS's own
    assert csms["steps"] and all(s["accepted"] == s["profiles"] for s in csms["steps"])
    assert "open transactions read back from the records" in (tmp_path / "stack" / "csms.log").read_text()
    assert_records_match_the_simulator(sessions, summary)


def assert_records_match_the_simulator(sessions, summary):
    """The CSMS's records hold every transaction the emulated stations ran, once, each with the energy the
    simulator applied (as the stations metered it) within 0.1 %."""
    truth = summary["transactions"]
    ids = [s["transaction_id"] for s in sessions]
    assert len(ids) == len(set(ids)), "a transaction recorded twice"
    assert set(ids) == set(truth), (set(truth) - set(ids), set(ids) - set(truth))
    assert truth, "the day ran no transaction"
    for session in sessions:
        expected = truth[session["transaction_id"]]
        assert session["charge_point_id"] == expected["charge_point_id"]
        for field in ("energy_charged_kwh", "energy_discharged_kwh"):
            assert session[field] == pytest.approx(expected[field], rel=1e-3, abs=1e-6), (session, field)
        assert session["status"] in ("active", "ended")
        if session["status"] == "ended":  # the SoC it left with, not the empty port's 0
            assert session["soc_end"] is not None and session["soc_end"] > 0, session


@pytest.mark.slow
def test_sqlite_and_postgresql_record_the_same_day_identically(tmp_path, replay, ocpp_day):
    """The same OCPP day on the embedded SQLite file (the shared `ocpp_day`) and on a real PostgreSQL server (a
    throwaway cluster, started as a non-root user): the same /sessions (transaction ids are the stations' own
    random UUIDs, so compared by charge point and start) and the same /decisions, each session's energy the
    stations' own."""
    from benchmarks.postgres import throwaway_server

    path, _ = replay
    sqlite_out, sqlite_summary, _, sqlite_sessions, sqlite_decisions = ocpp_day
    days = {"sqlite": (sqlite_summary, sqlite_sessions, sqlite_decisions)}
    with throwaway_server() as url:
        config = stack_config(tmp_path / "postgresql", path, chargers_via="ocpp", csms_port=free_port(),
                              database_url=url)  # fmt: skip
        with LocalStack(config) as stack:
            stack.start_all()
            summary = stack.wait_simulator(timeout_s=240)
            days["postgresql"] = (summary, *recorded_at_the_end(stack))
    found = {}
    for name, (summary, sessions, decisions) in days.items():
        assert_records_match_the_simulator(sessions, summary)
        assert all(d["vm_min_pu_predicted"] is not None for d in decisions)  # the shield's own power flow
        keyed = {(s["charge_point_id"], s["started_at"]): {k: v for k, v in s.items() if k != "transaction_id"}
                 for s in sessions}  # fmt: skip
        same = [{k: v for k, v in d.items() if k not in ("epoch", "decision_ms")} for d in decisions]
        found[name] = keyed, same
    assert (sqlite_out / "records.sqlite").is_file()
    assert not (tmp_path / "postgresql" / "stack" / "records.sqlite").exists()
    (sqlite_keyed, sqlite_same), (pg_keyed, pg_same) = found["sqlite"], found["postgresql"]
    assert sqlite_keyed == pg_keyed and len(sqlite_keyed) > 0
    assert sqlite_same == pg_same and len(sqlite_same) == replay[1].n_steps


def test_a_records_database_that_cannot_be_reached_degrades_loudly_and_the_day_goes_on(tmp_path, replay):
    """The records on a PostgreSQL server that is not there: every service starts and the OCPP day completes as
    usual, the agent's /health says degraded (records_unavailable), /status and the CSMS's summary count what is
    queued and, at shutdown, lost: nothing silently."""
    path, day = replay
    url = f"postgresql+psycopg://cpo@127.0.0.1:{free_port()}/records"  # nothing listens there
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(), database_url=url)
    with LocalStack(config) as stack:
        stack.start_all()
        summary = stack.wait_simulator(timeout_s=240)
        health = stack.get_json("/health")
        status = stack.get_json("/status")
    assert summary["steps"] == day.n_steps and summary["missed_setpoints"] == 0
    assert status["decisions"] == {"normal": day.n_steps}
    assert health == {"status": "degraded", "reasons": ["records_unavailable"]}
    records = status["records"]
    assert not records["healthy"] and records["queued"] > 0 and "OperationalError" in records["error"]
    csms = orjson.loads((tmp_path / "stack" / "csms_summary.json").read_bytes())["records"]
    assert csms["written"] == 0 and csms["lost"] > 0 and csms["write_errors"] > 0  # counted at shutdown
    for service in ("csms", "cpo_agent"):
        assert "records database" in (tmp_path / "stack" / f"{service}.log").read_text(), service


def current_step(stack):
    """The agent's last decided step, -1 while it does not answer (restarting)."""
    try:
        return int(stack.get_json("/status")["step"])
    except OSError:
        return -1


@pytest.mark.slow
def test_kill_9_of_each_service_in_turn_loses_no_transaction_and_no_energy(tmp_path, replay, ocpp_day):
    """Fault injection over a paced OCPP day under the supervisor: kill -9 of the router, the DSO feed, the agent,
    the CSMS and the simulator, one after another at random steps; the day completes (the simulator resumes it
    from its snapshot), at most 3 steps per kill go without fresh setpoints, the day's metrics are those of a
    world that saw every applied step, and the records hold the same transactions as the stations ran, once,
    each with its energy."""
    import os
    import random

    from stack.local import RestartPolicy

    path, day = replay
    clean = {(s["charge_point_id"], s["started_at"]) for s in ocpp_day[3]}  # the same day without faults
    victims = ("router", "dso_feed", "cpo_agent", "csms", "simulator")
    chosen = random.Random(21).sample(range(4, day.n_steps - 4), len(victims))
    at = dict(zip(victims, sorted(chosen), strict=True))
    config = stack_config(tmp_path, path, chargers_via="ocpp", csms_port=free_port(), step_seconds=1.0)
    with LocalStack(config, restart=RestartPolicy(first_backoff_s=0.5)) as stack:
        stack.start_all()
        deadline = time.monotonic() + 240
        for service, step in at.items():
            while current_step(stack) < step:
                assert time.monotonic() < deadline
                stack.supervise()  # the previous victim comes back meanwhile
                time.sleep(0.1)
            os.kill(stack.processes[service].pid, signal.SIGKILL)
        summary = stack.wait_simulator(timeout_s=240)  # supervising on
        status = wait_status(stack, lambda s: True)  # the agent answers (it may be the last one restarted)
        sessions = stack.get_json("/sessions")["sessions"]
    assert summary["steps"] == day.n_steps and len(summary["days"]) == 1
    assert summary["restarts"] == dict.fromkeys(victims, 1)
    assert "resuming replay" in (tmp_path / "stack" / "simulator.log").read_text()
    # The restarted agent went on from its last recorded decision: the day's decisions counted across both runs.
    assert status["resumed_from"] is not None and status["resumed_from"]["step"] >= at["cpo_agent"] - 1
    assert sum(status["decisions"].values()) >= day.n_steps - summary["missed_setpoints"] - 1
    assert summary["missed_setpoints"] <= 3 * len(victims), summary["missed_setpoints"]
    assert_records_match_the_simulator(sessions, summary)
    # The same transactions as a clean run of the day (the EVs come and go with the scenario, faults or not).
    assert {(s["charge_point_id"], s["started_at"]) for s in sessions} == clean


def test_the_launcher_runs_the_day_through_ocpp_and_prints_the_csms_url(tmp_path, replay):
    import subprocess
    import sys

    path, day = replay
    ports = [free_port() for _ in range(6)]
    command = [
        sys.executable, "-m", "stack.launch", "--out", str(tmp_path / "demo"), "--scenario-file", str(path),
        "--scenario-index", "0", "--router-port", str(ports[0]), "--http-port", str(ports[1]),
        "--csms-port", str(ports[2]), "--csms-metrics-port", str(ports[3]), "--feed-metrics-port", str(ports[4]),
        "--simulator-metrics-port", str(ports[5]), "--supervisor-metrics-port", "0",
    ]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert f"CSMS (OCPP 1.6/2.0.1/2.1) at wss://127.0.0.1:{ports[2]}/ocpp/<charge point id>" in done.stdout
    assert f"replayed {day.n_steps} steps" in done.stdout and "steps without setpoints: 0" in done.stdout
    assert "| pi_td3+floor+shield (online, OCPP) |" in done.stdout
    line = next(line for line in done.stdout.splitlines() if line.startswith("records: "))
    sessions = Records(connect(sqlite_url(tmp_path / "demo" / "records.sqlite"))).sessions()
    assert line.startswith(f"records: {len(sessions)} sessions (") and f"{day.n_steps} decisions in sqlite:///" in line
    assert sessions and all(s["energy_charged_kwh"] >= 0 for s in sessions)
    listed = sorted(p.name for p in (tmp_path / "demo" / "charge_points").iterdir())
    assert listed == ["id_tokens.json", "registry.json", "site.json"]
