"""Per-solve time of the fixed-point power flow against pandapower Newton-Raphson, in the same run.

    python -m benchmarks.power_flow [--json PATH] [--batches 1 100 1000 10000] [--pandapower-scenarios 30]
                                    [--feeder NAME ...]

``--feeder`` (repeatable) takes any feeder name, ``simbench:<code>`` and ``pandapower:<path.json>`` included; the
default is the paper's two, the largest radial SimBench MV grid (``1-MV-urban--0-sw``, 139 buses once its closed
bus-bus switches join their buses) and one LV grid (``1-LV-semiurb4--0-sw``). An imported grid is compared with
pandapower NR on its own net (`benchmarks.reference.grid_net`): its transformers and line shunts as pandapower
models them, and voltage magnitudes compared, since the power flow drops the transformers' phase shift.

Random scenarios: every bus load drawn uniformly in [0.5, 1.25] x nominal (P and Q independently), seed 0, less
the bus's rated PV times a uniform draw in [0, 1] on an imported grid.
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
from typing import Any

import numpy as np

from benchmarks.common import best_time, machine, write_json
from cpo_agent.algorithms.progress import progress
from simulator.physics import feeders, grids, power_flow
from simulator.physics.runtime import set_threads

DEFAULT_FEEDERS = (*feeders.FEEDER_NAMES, "simbench:1-MV-urban--0-sw", "simbench:1-LV-semiurb4--0-sw")


def random_loads(feeder: feeders.Feeder, batch: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng_p, rng_q, rng_pv = np.random.default_rng(seed).spawn(3)
    p = feeder.pd_kw * rng_p.uniform(0.5, 1.25, size=(batch, feeder.n_buses))
    q = feeder.qd_kvar * rng_q.uniform(0.5, 1.25, size=(batch, feeder.n_buses))
    if feeder.pv_kw is not None:  # an imported grid's own generators (the paper's feeders' draws are unchanged)
        p = p - feeder.pv_kw * rng_pv.uniform(0.0, 1.0, size=(batch, 1))
    return p, q


def _pandapower_us_per_solve(net: object, p: np.ndarray, q: np.ndarray, rounds: int = 3, **options: Any) -> float:
    """Best of ``rounds`` mean per-solve times, the same best-of rule as for this project's solver."""
    from benchmarks.reference import solve_newton_raphson

    best = float("inf")
    for _ in range(rounds):
        started = time.perf_counter()
        solve_newton_raphson(net, p, q, **options)
        best = min(best, (time.perf_counter() - started) / p.shape[0])
    return best * 1e6


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 100, 1000, 10000])
    parser.add_argument("--pandapower-scenarios", type=int, default=30)
    parser.add_argument("--feeders", nargs="+", default=None, help="feeder names (as --feeder, several at once)")
    parser.add_argument("--feeder", action="append", default=None, help="a feeder name; repeat for several")
    args = parser.parse_args(argv)
    names = [*(args.feeders or []), *(args.feeder or [])] or list(DEFAULT_FEEDERS)
    set_threads(1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        from benchmarks.reference import build_net, grid_net, solve_newton_raphson

    results = []
    for name in progress(names, desc="power_flow", unit="feeders"):
        feeder = feeders.load(name)
        imported = grids.is_grid_name(name)
        net = grid_net(name) if imported else build_net(feeder)
        options: dict[str, Any] = {"buses": feeder.bus_ids, "init": "auto"} if imported else {}
        p_ref, q_ref = random_loads(feeder, args.pandapower_scenarios)
        v_ref = solve_newton_raphson(net, p_ref, q_ref, **options)
        pandapower_us = _pandapower_us_per_solve(net, p_ref, q_ref, **options)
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
            ours_v, reference_v = result.v_pu.numpy()[:compared], v_ref[:compared]
            if imported:  # magnitudes: the transformers' phase shift turns the angles (module doc)
                ours_v, reference_v = np.abs(ours_v), np.abs(reference_v)
            dv = float(np.abs(ours_v - reference_v).max())
            row = {
                "feeder": name,
                "batch": batch,
                "us_per_solve": round(ours_us, 3),
                "pandapower_us_per_solve": round(pandapower_us, 1),
                "speedup_vs_pandapower": round(pandapower_us / ours_us, 1),
                "us_per_solve_2_workers": round(timings[2], 3),
                "speedup_vs_pandapower_2_workers": round(pandapower_us / timings[2], 1),
                "max_abs_dv_pu": dv,
                "compared": "magnitude" if imported else "complex voltage",
                "n_buses": feeder.n_buses,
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
