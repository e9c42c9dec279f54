"""The OCPP path under load: the whole stack with the chargers behind the CSMS gateway, one emulated OCPP charge
point per charger on loopback, an accelerated replayed day.

    python -m benchmarks.ocpp --json docs/benchmarks/ocpp.json

Per step with at least one running transaction: the time from the agent publishing its setpoints (their
``published_ns``) to every SetChargingProfile of that step answered (the CSMS's own clock on the same machine;
``csms_summary.json``), p50 and p99; the gateway's peak resident memory (VmHWM) and the day's wall time. Cases:
34-bus with 150 charge points and 123-bus with 500 on OCPP 2.1, and 34-bus with 150 on OCPP 1.6, each twice in the
same run, over ``wss://`` (TLS, basic auth, the default) and over plain ``ws://`` (``--insecure``):
``tls_over_plain_p99`` is their ratio. Every frame goes through the charge-point boundary's checks (schema, physics,
rate limit), as in production. The bar of the issue is p99 <= 100 ms at 500 charge points; the numbers say whether
this machine meets it.
"""

from __future__ import annotations

import json
import tempfile
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from benchmarks.common import machine, process_memory_mib, stack_ports, write_json
from benchmarks.profiling import Sampler
from cpo_agent.algorithms.progress import progress
from services.keys import ChargersVia
from simulator.physics.runtime import set_threads
from stack.local import LocalStack, StackConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def measure(
    feeder: str,
    chargers: int,
    steps: int,
    work: Path,
    ports: tuple[int, int, int],
    *,
    insecure: bool,
    versions: tuple[str, ...] = ("2.1",),
    records: bool = True,
    profile: Path | None = None,
) -> dict[str, Any]:
    config = StackConfig(
        out=work / f"{feeder}-{chargers}-{'-'.join(versions)}-{'ws' if insecure else 'wss'}-{int(records)}",
        ocpp_versions=versions,
        records=records,
        insecure=insecure,
        feeder=feeder,
        chargers=chargers,
        steps=steps,
        chargers_via=ChargersVia.OCPP,
        router_port=ports[0],
        http_port=ports[1],
        csms_port=ports[2],
        extra={"simulator": {"setpoint_timeout_s": 10.0}, "csms": {"profile_timeout_s": 10.0}},
    )
    with LocalStack(config) as stack:
        stack.start_all()
        started = time.monotonic()
        pids = {name: stack.processes[name].pid for name in ("csms", "simulator")}
        with Sampler(pids, profile) if profile is not None else nullcontext():
            summary = stack.wait_simulator(timeout_s=1800)
        day_wall_s = time.monotonic() - started
        memory_mb = process_memory_mib(stack.processes["csms"].pid, "VmHWM")
    csms = json.loads((config.out / "csms_summary.json").read_text())
    steered = [s for s in csms["steps"] if s["profiles"] > 0 and s["published_to_answered_ms"] is not None]
    result: dict[str, Any] = {
        "feeder": feeder,
        "charge_points": chargers,
        "ocpp_versions": list(versions),
        "link": "ws:// (insecure)" if insecure else "wss:// (TLS, basic auth)",
        "records": records,
        "records_written": (csms.get("records") or {}).get("written", 0),
        "records_lost": (csms.get("records") or {}).get("lost", 0),
        "steps": steps,
        "steered_steps": len(steered),
        "profiles_not_accepted": sum(csms["profile_failures"].values()),
        "gateway_peak_rss_mib": round(memory_mb, 1),
        "day_wall_s": round(day_wall_s, 1),
        "missed_setpoints": summary["missed_setpoints"],
    }
    if profile is not None:
        result["profile"] = Sampler.summary(profile)
    return result | latency_stats(steered)


LATENCY_FIELDS = (
    "profiles_per_step_median",
    "profiles_per_step_max",
    "p50_ms",
    "p99_ms",
    "max_ms",
    "steer_only_p50_ms",
    "steer_only_p99_ms",
)


def latency_stats(steered: list[dict[str, Any]]) -> dict[str, Any]:
    """Percentiles over the steered steps; every field None when no step had a running transaction (a short day
    that ends before the first EV arrives)."""
    if not steered:
        return dict.fromkeys(LATENCY_FIELDS)
    latency = np.array([s["published_to_answered_ms"] for s in steered])
    steer = np.array([s["steer_ms"] for s in steered])
    profiles = np.array([s["profiles"] for s in steered])
    return {
        "profiles_per_step_median": int(np.median(profiles)),
        "profiles_per_step_max": int(profiles.max()),
        "p50_ms": round(float(np.percentile(latency, 50)), 2),
        "p99_ms": round(float(np.percentile(latency, 99)), 2),
        "max_ms": round(float(latency.max()), 2),
        "steer_only_p50_ms": round(float(np.percentile(steer, 50)), 2),
        "steer_only_p99_ms": round(float(np.percentile(steer, 99)), 2),
    }


CASES = ("34bus:150", "123bus:500", "34bus:150:1.6")
"""The default cases: OCPP 2.1 at both sizes, and the installed base (every charge point on OCPP 1.6)."""


def parse_case(text: str) -> tuple[str, int, tuple[str, ...]]:
    """``34bus:150`` -> ("34bus", 150, ("2.1",)); ``34bus:150:1.6+2.0.1`` names the versions (dealt out in turn);
    a clear error for anything else."""
    parts = text.split(":")
    feeder, chargers = [*parts, ""][:2]
    versions = tuple(parts[2].split("+")) if len(parts) == 3 else ("2.1",)
    if (
        len(parts) not in (2, 3)
        or feeder not in ("34bus", "123bus")
        or not chargers.isdigit()
        or int(chargers) < 1
        or not set(versions) <= {"1.6", "2.0.1", "2.1"}
    ):
        raise typer.BadParameter(
            f"expected FEEDER:CHARGE_POINTS[:VERSIONS] like 34bus:150 or 34bus:150:1.6+2.1, got {text!r}",
            param_hint="--case",
        )
    return feeder, int(chargers), versions


def describe(r: dict[str, Any]) -> str:
    """One line per measured run."""
    records = (
        f"records on ({r['records_written']} facts written, {r['records_lost']} lost)"
        if r["records"]
        else "records off"
    )
    head = f"{r['charge_points']} charge points (OCPP {'/'.join(r['ocpp_versions'])}) over {r['link']}, {records}: "
    tail = f"gateway peak RSS {r['gateway_peak_rss_mib']} MiB; day {r['day_wall_s']} s"
    if r["p99_ms"] is None:
        return (
            head
            + f"no step of the {r['steps']} had a running transaction, nothing to time (the day starts at "
            + ("05:00 with no EV plugged in: use --steps 40 or more); " + tail)
        )
    return head + (
        f"setpoints published -> every profile answered p50 {r['p50_ms']} ms, p99 {r['p99_ms']} ms "
        f"(max {r['max_ms']}; steering alone p99 {r['steer_only_p99_ms']} ms) over {r['steered_steps']} steps of up "
        f"to {r['profiles_per_step_max']} profiles; " + tail
    )


@app.command()
def main(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    steps: Annotated[int, typer.Option(help="steps of the replayed day (the first EVs arrive after ~20)")] = 96,
    port: Annotated[
        int, typer.Option(help="first of the loopback ports used; 0: free ones at each run (another stack beside)")
    ] = 0,
    case: Annotated[
        list[str] | None,
        typer.Option(help="FEEDER:CHARGE_POINTS[:VERSIONS], repeatable (default: 34bus:150 123bus:500 34bus:150:1.6)"),
    ] = None,
    profile: Annotated[
        Path | None,
        typer.Option(
            help="also sample the CSMS and the simulator with py-spy in one more wss:// run per case "
            "(its raw stacks in this folder, a summary in the JSON; pip install -e '.[profile]')"
        ),
    ] = None,
) -> None:
    """Time the OCPP path of the whole stack: setpoints published -> every SetChargingProfile answered."""
    cases = [parse_case(text) for text in (case or CASES)]
    set_threads(1)
    results = []
    with tempfile.TemporaryDirectory() as work:
        for k, (feeder, chargers, versions) in enumerate(cases):
            pair = {}
            label = f"ocpp {feeder}/{chargers} {'/'.join(versions)}"
            for j, insecure in enumerate(progress((False, True), desc=label, unit="runs")):
                ports = stack_ports(port, 8 * k + 4 * j)
                r = pair[insecure] = measure(
                    feeder, chargers, steps, Path(work), ports, insecure=insecure, versions=versions
                )
                print(describe(r))
                results.append(r)
            # The same wss:// day with the records off: what recording costs the steering.
            ports = stack_ports(port, 8 * k + 40)
            off = measure(feeder, chargers, steps, Path(work), ports, insecure=False, versions=versions, records=False)
            print(describe(off))
            results.append(off)
            if profile is not None:  # apart from the timed runs: sampling costs the processes a little
                folder = profile / f"{feeder}-{chargers}-{'-'.join(versions)}"
                ports = stack_ports(port, 8 * k + 60)
                sampled = measure(feeder, chargers, steps, Path(work), ports, insecure=False, versions=versions,
                                  profile=folder)  # fmt: skip
                print(describe(sampled) + " (sampled by py-spy)")
                for process, where in sampled["profile"].items():
                    ours = list(where["pct_by_project_function"].items())[:5]
                    print(f"  {process}: {where['samples']} samples; " + ", ".join(f"{n} {p} %" for n, p in ours))
                results.append(sampled | {"sampled": True})
            if off["p99_ms"] is not None and pair[False]["p99_ms"] is not None:
                pair[False]["records_on_over_off_p99"] = round(pair[False]["p99_ms"] / max(off["p99_ms"], 1e-9), 2)
                print(f"{chargers} charge points: records on / off p99 = {pair[False]['records_on_over_off_p99']}")
            if pair[False]["p99_ms"] is None or pair[True]["p99_ms"] is None:
                pair[False]["tls_over_plain_p99"] = None
                continue
            ratio = pair[False]["p99_ms"] / max(pair[True]["p99_ms"], 1e-9)
            pair[False]["tls_over_plain_p99"] = round(ratio, 2)
            print(f"{chargers} charge points: wss / ws p99 = {ratio:.2f}")
    write_json(
        str(json_path) if json_path else None, {"machine": machine(), "bar_p99_ms_at_500": 100, "results": results}
    )


if __name__ == "__main__":
    app()
