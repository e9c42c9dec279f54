"""Per-solve time of the fixed-point power flow against pandapower Newton-Raphson, in the same run.

    python -m benchmarks.power_flow [--json PATH] [--batches 1 100 1000 10000] [--pandapower-scenarios 30]

Random scenarios: every bus load drawn uniformly in [0.5, 1.25] x nominal (P and Q independently), seed 0.
pandapower solves the first ``--pandapower-scenarios`` scenarios one by one (numba on, flat start, NR,
tolerance 1e-10 MVA, one core); its time per solve does not depend on the batch, so it is measured once per
feeder and each batch's ratio is taken against it. Both sides report the best of several rounds. The voltage
difference is the largest |V_ours - V_NR| over those scenarios and all buses. This solver is timed
single-threaded and with the batch split over 2 worker threads
(`simulator.physics.runtime.set_threads(power_flow_workers=2)`; batches under 256 scenarios stay on one thread).
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from benchmarks.common import best_time, machine, write_json
from cpo_agent.algorithms.progress import progress
from simulator.physics import feeders, power_flow
from simulator.physics.runtime import set_threads


def random_loads(feeder: feeders.Feeder, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng_p, rng_q = np.random.default_rng(seed).spawn(2)
    p = feeder.pd_kw * rng_p.uniform(0.5, 1.25, size=(batch, feeder.n_buses))
    q = feeder.qd_kvar * rng_q.uniform(0.5, 1.25, size=(batch, feeder.n_buses))
    return p, q


def _pandapower_us_per_solve(net: object, p: np.ndarray, q: np.ndarray, rounds: int = 3) -> float:
    """Best of ``rounds`` mean per-solve times, the same best-of rule as for this project's solver."""
    from benchmarks.reference import solve_newton_raphson

    best = float("inf")
    for _ in range(rounds):
        started = time.perf_counter()
        solve_newton_raphson(net, p, q)
        best = min(best, (time.perf_counter() - started) / p.shape[0])
    return best * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 100, 1000, 10000])
    parser.add_argument("--pandapower-scenarios", type=int, default=30)
    parser.add_argument("--feeders", nargs="+", default=list(feeders.FEEDER_NAMES))
    args = parser.parse_args(argv)
    set_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from benchmarks.reference import build_net, solve_newton_raphson

    results = []
    for name in progress(args.feeders, desc="power_flow", unit="feeders"):
        feeder = feeders.load(name)
        net = build_net(feeder)
        p_ref, q_ref = random_loads(feeder, args.pandapower_scenarios)
        v_ref = solve_newton_raphson(net, p_ref, q_ref)
        pandapower_us = _pandapower_us_per_solve(net, p_ref, q_ref)
        for batch in args.batches:
            p, q = random_loads(feeder, max(batch, args.pandapower_scenarios))
            p, q = p[:batch], q[:batch]
            result = power_flow.solve(feeder, p, q)
            timings = {}

            def solve_batch(feeder: feeders.Feeder = feeder, p: np.ndarray = p, q: np.ndarray = q) -> None:
                power_flow.solve(feeder, p, q)

            for workers in (1, 2):
                set_threads(1, power_flow_workers=workers)
                timings[workers] = best_time(solve_batch) / batch * 1e6
            set_threads(1)
            ours_us = timings[1]
            compared = min(batch, args.pandapower_scenarios)
            dv = float(np.abs(result.v_pu.numpy()[:compared] - v_ref[:compared]).max())
            row = {
                "feeder": name,
                "batch": batch,
                "us_per_solve": round(ours_us, 3),
                "pandapower_us_per_solve": round(pandapower_us, 1),
                "speedup_vs_pandapower": round(pandapower_us / ours_us, 1),
                "us_per_solve_2_workers": round(timings[2], 3),
                "speedup_vs_pandapower_2_workers": round(pandapower_us / timings[2], 1),
                "max_abs_dv_pu": dv,
                "max_iterations": int(result.iterations.max()),
                "all_converged": result.all_converged,
            }
            results.append(row)
    print(
        "| feeder | batch | ours, 1 thread [µs/solve] | speed-up | ours, 2 worker threads [µs/solve] | speed-up | "
        "pandapower NR [µs/solve] | max abs dV vs NR [p.u.] | iterations |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(
            f"| {r['feeder']} | {r['batch']} | {r['us_per_solve']:.2f} | {r['speedup_vs_pandapower']:.0f}x | "
            f"{r['us_per_solve_2_workers']:.2f} | {r['speedup_vs_pandapower_2_workers']:.0f}x | "
            f"{r['pandapower_us_per_solve']:.0f} | {r['max_abs_dv_pu']:.1e} | {r['max_iterations']} |"
        )
    write_json(args.json, {"benchmark": "power_flow", "machine": machine(), "results": results})


if __name__ == "__main__":
    main()
