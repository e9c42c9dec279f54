"""Many sites decided by one agent process: how the cost of a site-step and the latency grow with the sites.

    python -m benchmarks.sites --sites 1 5 20 50 --json docs/benchmarks/sites.json

For each fleet size N, the real agent (`python -m cpo_agent.service` with ``CPO_AGENT_SITES``, the shipped
PI-TD3 through the voltage shield, records on) runs behind a real router over mutual TLS with access control,
and this process plays every site's world: at each step it publishes the N DSO feed steps (as the DSO feed's
identity) and the N fleet telemetries (as the simulator's) in one burst, waits for the N setpoints, applies them
to each site's own day (`simulator.service.site_day.SiteDay`, the simulator's own code) and publishes the
measured voltages, as the simulator does. The sites step in lockstep, the hardest case for one agent: every
site's inputs arrive at once.

Each fleet size runs ``--repeats`` days (3): the cost per site-step is the least of them, the latencies and the
memory the worst. Measured per N: each site's feed -> setpoints latency (setpoints received minus the later of the
site's two inputs published, on one machine clock), its p99 over all site-steps and the worst site's p99; the agent's
own per-site decision p99 (its /sites/<site>/status); the agent's CPU seconds per site-step (/proc/<pid>/stat over
the day) and its resident memory (VmRSS after the day, VmHWM its peak). The peer, in the same run: the same N
sites decided in one process without zenoh (`cpo_agent.service.sites.SiteFleet`), CPU seconds per site-step;
``cost_over_one_site`` is each N's cost per site-step over N = 1's.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import free_port, machine, process_memory_mib, write_json
from cpo_agent.algorithms.progress import progress
from cpo_agent.service.config import AgentSettings
from cpo_agent.service.main import build_fleet
from dso_feed.feed import feed_message
from services import codec
from services.keys import ChargersVia
from services.schemas import Setpoints
from services.sites import SiteSpec
from services.zenoh_session import Received
from simulator.physics.env import ChargingEnv
from simulator.physics.runtime import set_threads
from simulator.physics.scenario_source import ScenarioSource
from simulator.service.site_day import SiteDay
from stack.local import LocalStack, StackConfig

SEED = 1


def worlds(specs: list[SiteSpec], steps: int) -> dict[str, tuple[ScenarioSource, SiteDay]]:
    """Site k replays scenario k of seed 1 (as the launcher's --sites does)."""
    out = {}
    for k, spec in enumerate(specs):
        source = ScenarioSource(spec.feeder, chargers=spec.chargers, seed=SEED, steps=steps, scenario_index=k)
        env = ChargingEnv(source.feeder, n_chargers=spec.chargers)
        out[spec.site] = (source, SiteDay(env, source.day(0), site=spec.site, first_step=0, epoch=f"bench-{k}"))
    return out


def cpu_seconds(pid: int) -> float:
    """User plus system CPU time of a process so far [s] (Linux /proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def over_zenoh(n_sites: int, steps: int, work: Path) -> dict[str, Any]:
    config = StackConfig(
        out=work / f"sites-{n_sites}", sites=f"34bus:{n_sites}", steps=steps, chargers_via=ChargersVia.ZENOH,
        router_port=free_port(), http_port=free_port(),
        extra={"cpo_agent": {"topology_timeout_s": 0}},  # no DSO feed process answers the topology query here
    )  # fmt: skip
    specs = config.site_specs
    sites = worlds(specs, steps)
    latencies: dict[str, list[float]] = {spec.site: [] for spec in specs}
    with LocalStack(config) as stack:
        stack.start("router")
        time.sleep(0.5)
        dso, world = stack.enter_session("dso_feed"), stack.enter_session("simulator")
        for spec in specs:
            world.subscribe(spec.keys.setpoints, capacity=4 * n_sites + 16)
            world.announce(spec.keys.alive("simulator"))
        stack.start("cpo_agent")
        stack.wait_healthy(timeout_s=180)
        time.sleep(1.0)  # the agent's routes to every site's keys are declared
        pid = stack.processes["cpo_agent"].pid
        cpu_before = cpu_seconds(pid)
        for step in progress(range(steps), desc=f"{n_sites} sites over zenoh", unit="steps"):
            sent = {}
            for spec in specs:
                source, day = sites[spec.site]
                feed, fleet = feed_message(source, step, day.epoch), day.telemetry()
                dso.publish(spec.keys.feed_step, codec.encode(feed))
                world.publish(spec.keys.fleet, codec.encode(fleet))
                sent[spec.site] = time.time_ns()
            decided: dict[str, Received] = {}
            deadline = time.monotonic() + 30
            while len(decided) < n_sites:
                received = world.next(timeout_s=0.5)
                if received is None:
                    if time.monotonic() > deadline:
                        raise RuntimeError(f"step {step}: setpoints of {n_sites - len(decided)} sites missing")
                    continue
                decided[codec.decode(received.payload, Setpoints).site] = received
            for site, received in decided.items():
                latencies[site].append((received.wall_ns - sent[site]) / 1e6)
                setpoints = codec.decode(received.payload, Setpoints)
                voltages = sites[site][1].apply(setpoints)
                world.publish(next(s for s in specs if s.site == site).keys.voltages, codec.encode(voltages))
        cpu_s = cpu_seconds(pid) - cpu_before
        rss, peak = process_memory_mib(pid), process_memory_mib(pid, "VmHWM")
        decision_p99 = [stack.get_json(f"/sites/{s.site}/status")["latency_ms"]["p99_decision"] for s in specs]
    every = np.concatenate([np.array(v[2:]) for v in latencies.values()])  # the first two steps open routes
    return {
        "sites": n_sites,
        "chargers_per_site": specs[0].chargers,
        "chargers": sum(s.chargers for s in specs),
        "steps": steps,
        "feed_to_setpoints_p50_ms": round(float(np.percentile(every, 50)), 2),
        "feed_to_setpoints_p99_ms": round(float(np.percentile(every, 99)), 2),
        "worst_site_feed_to_setpoints_p99_ms": round(
            max(float(np.percentile(v[2:], 99)) for v in latencies.values()), 2
        ),
        "decision_p99_ms_mean_over_sites": round(float(np.mean(decision_p99)), 2),
        "decision_p99_ms_worst_site": round(float(np.max(decision_p99)), 2),
        "agent_cpu_s_per_site_step": round(cpu_s / (n_sites * steps), 5),
        "agent_rss_mib": round(rss, 1),
        "agent_peak_rss_mib": round(peak, 1),
    }


def in_process(n_sites: int, steps: int) -> float:
    """The peer: CPU seconds per site-step of the same sites decided in this process (no zenoh, no records)."""
    settings = AgentSettings(insecure=True, router="tcp/127.0.0.1:7447")
    specs = StackConfig(sites=f"34bus:{n_sites}", chargers_via=ChargersVia.ZENOH).site_specs
    fleet, _ = build_fleet(settings.model_copy(update={"sites": specs}))
    sites = worlds(specs, steps)
    spent = 0.0
    for step in range(steps):
        inputs = []
        for controller in fleet.controllers.values():
            source, day = sites[controller.keys.site]
            feed = codec.encode(feed_message(source, step, day.epoch))
            inputs.append((controller, feed, codec.encode(day.telemetry())))
        started = time.process_time()
        for controller, feed, fleet_bytes in inputs:
            now = time.monotonic()
            fleet.receive(Received(controller.keys.feed_step, feed, now))
            fleet.receive(Received(controller.keys.fleet, fleet_bytes, now))
        decided = fleet.decide(fleet.ready(time.monotonic()))
        encoded = [codec.encode(s) for s in decided]
        spent += time.process_time() - started
        assert len(encoded) == n_sites
        for setpoints in decided:
            sites[setpoints.site][1].apply(setpoints)
    return spent / (n_sites * steps)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sites", description=__doc__.split("\n")[0])
    parser.add_argument("--sites", type=int, nargs="+", default=[1, 5, 20], help="fleet sizes (34-bus, 150 chargers)")
    parser.add_argument("--steps", type=int, default=96, help="steps of each site's replayed day")
    parser.add_argument("--repeats", type=int, default=3, help="days per fleet size (the machine is noisy)")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    sites, steps, json_path, repeats = args.sites, args.steps, args.json_path, args.repeats
    set_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as work:
        for n in sites:
            runs = [over_zenoh(n, steps, Path(work) / f"run{k}") for k in range(repeats)]
            # The cost: the least of the days (what the work takes when the machine lets it); the latencies and
            # memory: the worst of them.
            result = min(runs, key=lambda r: r["agent_cpu_s_per_site_step"]) | {
                key: max(r[key] for r in runs)
                for key in ("feed_to_setpoints_p99_ms", "worst_site_feed_to_setpoints_p99_ms",
                            "decision_p99_ms_worst_site", "agent_rss_mib", "agent_peak_rss_mib")
            }  # fmt: skip
            result["agent_cpu_s_per_site_step_runs"] = [r["agent_cpu_s_per_site_step"] for r in runs]
            result["in_process_cpu_s_per_site_step"] = round(min(in_process(n, steps) for _ in range(repeats)), 5)
            results.append(result)
            print(
                f"{n} sites ({result['chargers']} chargers): feed->setpoints p99 {result['feed_to_setpoints_p99_ms']} "
                f"ms (worst site {result['worst_site_feed_to_setpoints_p99_ms']} ms), decision p99 "
                f"{result['decision_p99_ms_worst_site']} ms at the worst site; agent "
                f"{result['agent_cpu_s_per_site_step']} CPU s per site-step (in process "
                f"{result['in_process_cpu_s_per_site_step']}), RSS "
                f"{result['agent_rss_mib']} MiB"
            )
    one = next((r for r in results if r["sites"] == 1), results[0])
    for r in results:
        r["cost_over_one_site"] = round(r["agent_cpu_s_per_site_step"] / one["agent_cpu_s_per_site_step"], 3)
        r["rss_over_one_site"] = round(r["agent_rss_mib"] / one["agent_rss_mib"], 3)
        r["zenoh_over_in_process_cost"] = round(r["agent_cpu_s_per_site_step"] / r["in_process_cpu_s_per_site_step"], 2)
    write_json(
        str(json_path) if json_path else None,
        {"benchmark": "sites",
         "command": f"python -m benchmarks.sites --sites {' '.join(map(str, sites))} --repeats {repeats}",
         "machine": machine() | {"cpus": os.cpu_count()}, "results": results},
    )  # fmt: skip


if __name__ == "__main__":
    main()
