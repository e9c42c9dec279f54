"""End-to-end latency of the stack over Zenoh: DSO feed published -> setpoints received, per step, over an
accelerated replayed day (each step starts as soon as the previous one is done), measured by a probe client
on the same router and the same machine clock.

    python -m benchmarks.stack_latency --json docs/benchmarks/stack_latency.json

The first two messages of every new zenoh route take 10-30 ms (measured with a bare publisher/subscriber pair
through the router too), so the first two steps of a replay are slow; ``p99_ms_after_first_2_steps`` is the
steady state. Cases: 34-bus with 150 chargers (the shipped PI-TD3) and 123-bus with 500 chargers (the shipped
PI-TD3 of that shape if there is one, otherwise an untrained PI-TD3 actor of that shape: latency does not depend
on training). Each case runs twice in the same run, over mutual TLS with access control (the default) and over
plain TCP (``--insecure``), and ``tls_over_insecure_p99`` is the ratio of their steady-state p99s.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from benchmarks.common import machine, stack_ports, write_json
from cpo_agent.algorithms import checkpoints
from cpo_agent.algorithms.networks import build_networks
from cpo_agent.algorithms.pi_td3 import PITD3Config
from cpo_agent.algorithms.policies import takes_forecasts
from cpo_agent.algorithms.progress import progress
from cpo_agent.algorithms.registry import load_policy, shipped_checkpoint
from cpo_agent.service.controller import Controller, Limits
from dso_feed.config import FeedSettings
from dso_feed.feed import feed_message, forecast_message
from services import codec
from services.keys import ChargersVia, Keys
from services.schemas import FeedStep, Setpoints
from services.zenoh_session import Received
from simulator.physics import feeders
from simulator.physics.env import ChargingEnv
from simulator.physics.layout import ObservationLayout
from simulator.physics.runtime import set_threads
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay
from stack.local import LocalStack, StackConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def untrained_checkpoint(path: Path, feeder: feeders.Feeder, chargers: int) -> Path:
    config = PITD3Config()
    layout = ObservationLayout(feeder.n_buses, chargers)
    actor, _ = build_networks(config.architecture, layout, tuple(config.hidden), config.port_width)
    checkpoints.save(
        path,
        {
            "algo": "pi_td3",
            "config": asdict(config),
            "feeder": feeder.name,
            "n_chargers": chargers,
            "n_buses": feeder.n_buses,
            "actor": actor.state_dict(),
            "seed": 0,
            "training_time_s": 0.0,
            "command": "untrained (benchmarks.stack_latency)",
        },
    )
    return path


def in_process_ms(config: StackConfig, checkpoint: Path) -> np.ndarray:
    """The peer: the same step without processes or zenoh, per step in ms: the fleet telemetry and feed (and the
    DSO's forecast, for a brain that reads it) encoded, decoded and checked by the agent's controller, the decision
    (through the shield when the stack's agent has it), the setpoints encoded."""
    source = ScenarioSource(**config.stack_settings().replay_case())
    env = ChargingEnv(source.feeder, n_chargers=config.chargers)
    world = SiteDay(env, source.day(0), site="site1", first_step=0, epoch="in-process")
    policy = load_policy("pi_td3", feeder=source.feeder, n_chargers=config.chargers, checkpoint=checkpoint)
    keys = Keys(config.feeder, "site1")
    controller = Controller(
        keys=keys,
        feeder=source.feeder,
        n_chargers=config.chargers,
        policy=policy,
        limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=4),
        shield=config.shield,
    )
    times = []
    # the DSO feed's forecast as the stack's feed publishes it: the stack's horizon and error, the feed's seed
    horizon, error = config.forecast_horizon_steps, config.forecast_error
    seed = FeedSettings.model_fields["forecast_seed"].default
    for step in range(source.n_steps):
        started = time.perf_counter()
        feed = codec.encode(feed_message(source, step, world.epoch))
        fleet = codec.encode(world.telemetry())
        controller.receive(Received(keys.feed_step, feed, time.monotonic()))
        if takes_forecasts(policy):  # a brain that reads the forecast waits for it in the stack: the same work here
            made = forecast_message(source, step, world.epoch, horizon_steps=horizon, error=error, seed=seed)
            controller.receive(Received(keys.forecast, codec.encode(made), time.monotonic()))
        controller.receive(Received(keys.fleet, fleet, time.monotonic()))
        setpoints = controller.decide()
        codec.encode(setpoints)
        times.append((time.perf_counter() - started) * 1000)
        world.apply(setpoints)
    return np.array(times)


def collect(
    feed_probe: Any,
    setpoints_probe: Any,
    keys: Keys,
    steps: int,
    published: dict[int, int],
    received: dict[int, int],
    *,
    quiet_s: float = 60.0,
) -> None:
    """Read both probes until every step has both ends (its feed's publication time, its setpoints' arrival), or
    until ``quiet_s`` pass without a message; what is still missing is then reported, not raised on."""
    wanted, quiet_since = set(range(steps)), time.monotonic()
    while not wanted <= published.keys() & received.keys():
        message = feed_probe.next(timeout_s=0.01) or setpoints_probe.next(timeout_s=0.01)
        if message is None:
            if time.monotonic() - quiet_since > quiet_s:
                return
            continue
        quiet_since = time.monotonic()
        if message.key == keys.feed_step:
            feed = codec.decode(message.payload, FeedStep)
            published[feed.step] = feed.published_ns
        else:
            received[codec.decode(message.payload, Setpoints).step] = message.wall_ns


def measure(
    feeder_name: str,
    chargers: int,
    steps: int,
    work: Path,
    ports: tuple[int, int, int],
    *,
    insecure: bool,
    records: bool = True,
) -> dict[str, Any]:
    feeder = feeders.load(feeder_name)
    shipped = shipped_checkpoint("pi_td3", feeder_name, chargers)
    checkpoint = shipped if shipped.exists() else untrained_checkpoint(work / f"{feeder_name}.pt", feeder, chargers)
    config = StackConfig(
        out=work / f"{feeder_name}-{'tcp' if insecure else 'tls'}-{'records' if records else 'no-records'}",
        insecure=insecure,
        records=records,
        feeder=feeder_name,
        chargers=chargers,
        steps=steps,
        checkpoint=checkpoint,
        router_port=ports[0],
        http_port=ports[1],
        csms_port=ports[2],
        chargers_via=ChargersVia.ZENOH,  # the direct path; benchmarks.ocpp measures the OCPP one
    )
    keys = Keys(feeder_name, "site1")
    published: dict[int, int] = {}
    received: dict[int, int] = {}
    with LocalStack(config) as stack:
        stack.start("router")
        time.sleep(0.5)
        # Over TLS each probe holds the certificate of an identity allowed to read its key (services.acl).
        feed_probe, setpoints_probe = stack.enter_session("cpo_agent"), stack.enter_session("simulator")
        feed_probe.subscribe(keys.feed_step, capacity=steps + 16)  # a collector: keep every step of the day
        setpoints_probe.subscribe(keys.setpoints, capacity=steps + 16)
        for service in ("dso_feed", "cpo_agent"):
            stack.start(service)
        stack.wait_healthy(timeout_s=120)
        stack.start("simulator")
        collect(feed_probe, setpoints_probe, keys, steps, published, received)
        summary = stack.wait_simulator(timeout_s=600)
        # The probes read on after the simulator's day: a step's feed may reach a probe after its setpoints did.
        collect(feed_probe, setpoints_probe, keys, steps, published, received, quiet_s=2.0)
    both = [t for t in range(steps) if t in published and t in received]
    if not both:
        raise RuntimeError(f"no step was seen at both ends; logs in {config.out}")
    latency_ms = np.array([(received[t] - published[t]) / 1e6 for t in both])
    peer_ms = in_process_ms(config, checkpoint)
    day_wall_s = (received[both[-1]] - published[both[0]]) / 1e9
    return {
        "feeder": feeder_name,
        "chargers": chargers,
        "link": "tcp (insecure)" if insecure else "mutual TLS + access control",
        "records": records,
        "steps": steps,
        "p50_ms": round(float(np.percentile(latency_ms, 50)), 3),
        "p99_ms": round(float(np.percentile(latency_ms, 99)), 3),
        "max_ms": round(float(latency_ms.max()), 3),
        "p99_ms_after_first_2_steps": round(float(np.percentile(latency_ms[2:], 99)), 3),
        "first_2_steps_ms": [round(float(v), 3) for v in latency_ms[:2]],
        "day_wall_s": round(day_wall_s, 2),
        "in_process_p50_ms": round(float(np.percentile(peer_ms, 50)), 3),
        "in_process_p99_ms": round(float(np.percentile(peer_ms, 99)), 3),
        "p50_over_in_process": round(float(np.percentile(latency_ms, 50) / np.percentile(peer_ms, 50)), 2),
        "policy_checkpoint": "shipped" if checkpoint == shipped else "untrained, same shape",
        "missed_setpoints": summary["missed_setpoints"],
        "steps_measured": len(both),
        "steps_without_feed_seen": sorted(set(range(steps)) - set(published)),
        "steps_without_setpoints_seen": sorted(set(range(steps)) - set(received)),
    }


@app.command()
def main(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    steps: Annotated[int, typer.Option(help="steps of the replayed day")] = 96,
    port: Annotated[
        int, typer.Option(help="first of the loopback ports used; 0: free ones at each run (another stack beside)")
    ] = 0,
) -> None:
    set_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as work:
        for k, (feeder, chargers) in enumerate((("34bus", 150), ("123bus", 500))):
            pair = {}
            for j, insecure in enumerate(progress((False, True), desc=f"stack {feeder}/{chargers}", unit="runs")):
                ports = stack_ports(port, 4 * k + 2 * j)
                result = measure(feeder, chargers, steps, Path(work), ports, insecure=insecure)
                r = pair[insecure] = result
                print(
                    f"{feeder}/{chargers} over {r['link']}: p50 {r['p50_ms']} ms, p99 {r['p99_ms']} ms (steps 2+: "
                    f"{r['p99_ms_after_first_2_steps']} ms; first two {r['first_2_steps_ms']} ms), max "
                    f"{r['max_ms']} ms; accelerated day {r['day_wall_s']} s ({r['policy_checkpoint']}); the same "
                    f"step in one process: p50 {r['in_process_p50_ms']} ms, p99 {r['in_process_p99_ms']} ms"
                )
                results.append(result)
            ratio = pair[False]["p99_ms_after_first_2_steps"] / max(pair[True]["p99_ms_after_first_2_steps"], 1e-9)
            pair[False]["tls_over_insecure_p99"] = round(ratio, 2)
            print(f"{feeder}/{chargers}: TLS / TCP steady-state p99 = {ratio:.2f}")
            # The same TLS day with the records off: what writing decisions costs the decision path.
            ports = stack_ports(port, 4 * k + 40)
            off = measure(feeder, chargers, steps, Path(work), ports, insecure=False, records=False)
            results.append(off)
            ratio = pair[False]["p99_ms_after_first_2_steps"] / max(off["p99_ms_after_first_2_steps"], 1e-9)
            pair[False]["records_on_over_off_p99"] = round(ratio, 2)
            print(f"{feeder}/{chargers}: records on / off steady-state p99 = {ratio:.2f} "
                  f"(off: {off['p99_ms_after_first_2_steps']} ms)")  # fmt: skip
    write_json(str(json_path) if json_path else None, {"machine": machine(), "results": results})


if __name__ == "__main__":
    app()
