"""Accuracy of the fixed-iteration power-flow mode (``iterations=K``) used inside training rollouts.

    python -m benchmarks.power_flow_fixed_iterations [--json PATH]

For each feeder and uniform load multiplier, the largest |V_K - V_converged| over all buses after exactly K
updates from a flat start, where V_converged is solved to tol 1e-14. Multiplier 1.0 is every bus at its
nominal PD/QD at once (the 34-bus feeder's worst case, min |V| = 0.897 p.u.); 2.24 is every 123-bus bus at the
peak of its default case at once.
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.common import machine, write_json
from simulator.physics import feeders, power_flow
from simulator.physics.runtime import set_threads

ITERATIONS = (3, 5, 7, 10, 15, 20, 30)
MULTIPLIERS = (0.5, 1.0, 1.25, 2.0, 2.24)
"""2.24: the 123-bus case's peak, load x2.8 on series that peak at 0.8 x nominal (`simulator.physics.timeseries`)."""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    set_threads(1)
    results = []
    for name in feeders.FEEDER_NAMES:
        feeder = feeders.load(name)
        scale = torch.tensor(MULTIPLIERS, dtype=torch.float64)[:, None]
        p, q = torch.tensor(feeder.pd_kw) * scale, torch.tensor(feeder.qd_kvar) * scale
        exact = power_flow.solve(feeder, p, q, tol=1e-14).raise_if_not_converged()
        for k in ITERATIONS:
            approx = power_flow.solve(feeder, p, q, iterations=k)
            error = (approx.v_pu - exact.v_pu).abs().max(dim=1).values
            for multiplier, err in zip(MULTIPLIERS, error.tolist(), strict=True):
                results.append({"feeder": name, "load_multiplier": multiplier, "iterations": k, "max_abs_dv_pu": err})
    print("| feeder | load x | " + " | ".join(f"K={k}" for k in ITERATIONS) + " |")
    print("|---|---:|" + "---:|" * len(ITERATIONS))
    for name in feeders.FEEDER_NAMES:
        for multiplier in MULTIPLIERS:
            row = [r for r in results if r["feeder"] == name and r["load_multiplier"] == multiplier]
            print(f"| {name} | {multiplier:g} | " + " | ".join(f"{r['max_abs_dv_pu']:.1e}" for r in row) + " |")
    write_json(args.json, {"benchmark": "power_flow_fixed_iterations", "machine": machine(), "results": results})


if __name__ == "__main__":
    main()
