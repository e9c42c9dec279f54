"""Environment steps per second on the 34-bus / 150-charger case with CAFAP, power flow included.

    python -m benchmarks.env_step [--json PATH] [--batches 1 64 256] [--steps 100]

One step = all chargers of one scenario advanced 15 minutes, so a batched step of B scenarios counts B steps.
Scenarios are generated before timing (seed 0); the timed loop is policy + env.step. The peer, EV2Gym 2.0.0
with its 150-charger 34-bus grid configuration (the paper's simulator), was measured outside this project, by
hand, at about 1.7 ms per step (590 steps/s) on the development machine; it is not a dependency, so this command
does not run it (docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import time

from benchmarks.common import machine, write_json
from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from cpo_agent.algorithms.progress import progress
from simulator.physics import feeders, scenario
from simulator.physics.env import ChargingEnv
from simulator.physics.runtime import set_threads


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 64, 256])
    parser.add_argument("--steps", type=int, default=100, help="timed steps per batch size")
    parser.add_argument("--chargers", type=int, default=150)
    args = parser.parse_args(argv)
    set_threads(1)
    feeder = feeders.load("34bus")
    policy = ChargeAsFastAsPossible(args.chargers)
    results = []
    for batch in progress(args.batches, desc="env_step", unit="batch sizes"):
        scenarios = scenario.generate_many(feeder, count=batch, seed=0, n_chargers=args.chargers)
        env = ChargingEnv(feeder, n_chargers=args.chargers)
        observation = env.reset(scenarios)
        for _ in range(5):
            observation = env.step(policy.act(observation)).observation
        started = time.perf_counter()
        for _ in range(args.steps):
            observation = env.step(policy.act(observation)).observation
        elapsed = time.perf_counter() - started
        results.append(
            {
                "batch": batch,
                "steps_per_s": round(batch * args.steps / elapsed, 1),
                "ms_per_batched_step": round(elapsed / args.steps * 1e3, 3),
            }
        )
    print("| batch | env steps/s | ms per batched step |")
    print("|---:|---:|---:|")
    for r in results:
        print(f"| {r['batch']} | {r['steps_per_s']:.0f} | {r['ms_per_batched_step']:.2f} |")
    write_json(args.json, {"benchmark": "env_step", "machine": machine(), "results": results})


if __name__ == "__main__":
    main()
