"""Solve one day of real 15-minute load and PV on both feeders and print min/max voltage per hour.

python -m simulator.physics.demo [--day 2020-11-16] [--load-multiplier 1.0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from simulator.physics import feeders, power_flow, timeseries
from simulator.physics.runtime import set_threads


def main(argv: list[str] | None = None) -> None:
    """Step CAFAP through a few scenarios and print their Table II metrics."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--day", default="2020-11-16", help="calendar day (UTC) of the rl-adn series")
    parser.add_argument("--load-multiplier", type=float, default=1.0, help="scales every bus load")
    args = parser.parse_args(argv)
    set_threads(1)
    for name in feeders.FEEDER_NAMES:
        feeder = feeders.load(name)
        series = timeseries.for_feeder(feeder)
        rows = series.day(args.day)
        p = series.load_kw[rows] * args.load_multiplier - series.pv_kw[rows]
        q = series.load_kvar[rows] * args.load_multiplier
        started = time.perf_counter()
        result = power_flow.solve(feeder, p, q).raise_if_not_converged()
        elapsed = time.perf_counter() - started
        vm = result.vm_pu.numpy()[:, 1:].reshape(24, -1)
        print(
            f"\n{name}: {feeder.n_buses} buses, {args.day}, load x{args.load_multiplier:g}; "
            f"96 steps solved in {elapsed * 1e3:.2f} ms"
        )
        print("| hour (UTC) | min V [p.u.] | max V [p.u.] | buses < 0.95 (worst step) |")
        print("|---:|---:|---:|---:|")
        below = (result.vm_pu.numpy()[:, 1:] < 0.95).sum(axis=1).reshape(24, 4).max(axis=1)
        for hour in range(24):
            print(f"| {hour:02d}:00 | {vm[hour].min():.4f} | {vm[hour].max():.4f} | {below[hour]} |")
        print(
            f"day: min {vm.min():.4f} p.u., max {vm.max():.4f} p.u., "
            f"{int(np.count_nonzero((vm < 0.95) | (vm > 1.05)))} bus-steps outside [0.95, 1.05]"
        )


if __name__ == "__main__":
    main()
