"""The router mesh: latency through one router against two, and how many steps a fail-over costs.

    python -m benchmarks.mesh --json docs/benchmarks/mesh.json

- **One hop against two**: a ping-pong of a feed-sized payload (2 kB) between two client sessions over mutual
  TLS with access control, both on one router (one hop), and on two routers of a mesh (two hops: client, router,
  router, client); half the round trip is the one-way latency. The peer in the same run is the one-hop case:
  ``two_over_one_hop_p50`` is the ratio.
- **Fail-over, in steps**: a two-site stack at 0.25 s per step (`--routers 2`, then `--standby-agent`), killed
  mid-day (the router the agent and the simulator are on; the deciding agent): the steps that went without
  setpoints at each site, and for the agent the seconds from the kill until the standby decided.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.common import free_port, machine, write_json
from services import certs
from services.keys import ChargersVia
from services.router import RouterSettings, open_router
from services.zenoh_session import TlsFiles, ZenohSession
from stack.local import LocalStack, StackConfig

PAYLOAD = bytes(2048)
PING, PONG = "sim/site1/evs", "cpo/site1/setpoints"
"""Keys the two identities may use: the simulator puts its telemetry, the agent answers with setpoints."""


def ping_pong_ms(folder: Path, ports: tuple[int, int], rounds: int) -> np.ndarray:
    """One-way latencies [ms] (half round trips) between a simulator session on the first router and an agent
    session on the second (the same router when the ports are equal)."""
    simulator = ZenohSession(f"tls/127.0.0.1:{ports[0]}", tls=TlsFiles.of(folder, "simulator")).__enter__()
    agent = ZenohSession(f"tls/127.0.0.1:{ports[1]}", tls=TlsFiles.of(folder, "cpo_agent")).__enter__()
    try:
        agent.subscribe(PING)
        simulator.subscribe(PONG)
        time.sleep(1.0)
        times = []
        for k in range(rounds + 10):
            started = time.perf_counter()
            simulator.publish(PING, PAYLOAD)
            if agent.next(timeout_s=2.0) is None:
                raise RuntimeError("no ping arrived")
            agent.publish(PONG, PAYLOAD)
            if simulator.next(timeout_s=2.0) is None:
                raise RuntimeError("no pong arrived")
            if k >= 10:  # the first messages of a route open it
                times.append((time.perf_counter() - started) * 1000 / 2)
        return np.array(times)
    finally:
        simulator.close()
        agent.close()


def hops(work: Path, rounds: int) -> dict[str, Any]:
    folder = certs.issue(work / "certs").folder
    first, second = free_port(), free_port()
    routers = [
        open_router(RouterSettings(listen=f"tls/127.0.0.1:{first}", certs=folder, mesh=True)),
        open_router(RouterSettings(listen=f"tls/127.0.0.1:{second}", certs=folder, peers=[f"tls/127.0.0.1:{first}"])),
    ]
    try:
        time.sleep(1.5)
        one, two = ping_pong_ms(folder, (first, first), rounds), ping_pong_ms(folder, (first, second), rounds)
    finally:
        for router in routers:
            router.close()
    stats = {
        name: {"p50_ms": round(float(np.percentile(v, 50)), 3), "p99_ms": round(float(np.percentile(v, 99)), 3)}
        for name, v in (("one_hop", one), ("two_hops", two))
    }
    ratio = stats["two_hops"]["p50_ms"] / stats["one_hop"]["p50_ms"]
    return {"rounds": rounds, "payload_bytes": len(PAYLOAD), **stats, "two_over_one_hop_p50": round(ratio, 2)}


def fail_over(work: Path, what: str, trial: int) -> dict[str, Any]:
    """One day of two sites killed mid-day: ``what`` is "router" or "agent"."""
    config = StackConfig(
        out=work / f"{what}-{trial}", sites="34bus:2", steps=64, chargers_via=ChargersVia.ZENOH, step_seconds=0.25,
        routers=2 if what == "router" else 1, standby_agent=what == "agent",
        router_port=free_port(), http_port=free_port(),
    )  # fmt: skip
    with LocalStack(config) as stack:
        stack.start_all()
        while stack.get_json("/status")["step"] < 16:
            time.sleep(0.05)
        killed = time.monotonic()
        if what == "router":
            # The second router: the agent's and the second simulator's nearest (StackConfig.routers_of).
            stack.kill("router@2")
            took = None
        else:
            stack.kill("cpo_agent")
            standby = config.http_port + 1
            while not all(s["role"] == "active" for s in stack.get_json("/sites", port=standby, timeout_s=5)):
                time.sleep(0.02)
            took = round(time.monotonic() - killed, 2)
        summary = stack.wait_simulator(timeout_s=180)
    missed = {site: day["missed_setpoints"] for site, day in summary["sites"].items()}
    return {"killed": what, "step_seconds": 0.25, "missed_setpoints": missed, "standby_active_after_s": took}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.mesh", description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=500, help="ping-pong rounds per case")
    parser.add_argument("--trials", type=int, default=3, help="days per fail-over case")
    parser.add_argument("--json", dest="json_path", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as work:
        latency = hops(Path(work), args.rounds)
        print(
            f"one hop p50 {latency['one_hop']['p50_ms']} ms (p99 {latency['one_hop']['p99_ms']}), two hops p50 "
            f"{latency['two_hops']['p50_ms']} ms (p99 {latency['two_hops']['p99_ms']}): "
            f"{latency['two_over_one_hop_p50']}x"
        )
        failovers = []
        for what in ("router", "agent"):
            for trial in range(args.trials):
                result = fail_over(Path(work), what, trial)
                failovers.append(result)
                print(f"{what} killed: missed setpoints {result['missed_setpoints']}, standby after "
                      f"{result['standby_active_after_s']} s")  # fmt: skip
    write_json(
        str(args.json_path) if args.json_path else None,
        {"benchmark": "mesh", "command": "python -m benchmarks.mesh", "machine": machine(), "latency": latency,
         "fail_over": failovers},
    )  # fmt: skip


if __name__ == "__main__":
    main()
