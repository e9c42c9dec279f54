"""The DSO's OpenADR 3 limits through the whole stack (``--dso-interface openadr3``), and the VTN under load.

    python -m benchmarks.openadr --json docs/benchmarks/openadr.json

1. A limit published by the DSO -> profiles at the chargers. The stack replays a day (34-bus, 150 OCPP charge
   points, limits only) at a pace, and every ``--every`` steps the DSO publishes a new version of the site's event
   (its limit for the whole day alternating between two levels). Per change: the time from the VTN's stamp of the
   new version to the agent's setpoints under it (the agent's ledger, ``reach_s``; the VTN and the agent on one
   host, one clock), plus the CSMS's time from those setpoints to every SetChargingProfile answered (its own
   ``published_to_answered_ms`` of that step); p50, p99 and max. Cases: with the VTN's webhook, and by polling alone
   (``CPO_AGENT_VTN_POLL_S`` 30 s, the default), at an accelerated pace; and with the webhook at a slower pace (a
   change lands inside a step: the agent cuts the running step again, so the step's length does not enter).
   The bar of the issue is p99 <= 120 s at the real pace (15 min per step); a real-paced day takes 24 h and is not
   run here.
2. Requests per second the VTN serves: ``--clients`` VEN threads, each with its own keep-alive HTTPS connection,
   read their events (``GET /events`` of their grid connection: the day's event of 96 intervals) for
   ``--seconds``; the rate and the p50/p99 latency per request.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import httpx
import numpy as np
import typer

from benchmarks.common import free_port, machine, write_json
from simulator.physics.runtime import set_threads
from stack import openadr
from stack.local import LocalStack, StackConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
BAR_S = 120.0


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50_s": None, "p99_s": None, "max_s": None}
    found = np.asarray(values)
    return {"p50_s": round(float(np.percentile(found, 50)), 3), "p99_s": round(float(np.percentile(found, 99)), 3),
            "max_s": round(float(found.max()), 3)}  # fmt: skip


def day(out: Path, *, steps: int, step_seconds: float, every: int, webhook: bool) -> dict[str, Any]:
    """One replayed day with a new limit every ``every`` steps; the reach of each change."""
    config = StackConfig(
        out=out, steps=steps, step_seconds=step_seconds, dso_interface="openadr3", router_port=free_port(),
        http_port=free_port(), csms_port=free_port(), vtn_port=free_port(), vtn_base_kw=1000.0, vtn_cut_kw=300.0,
        extra={"cpo_agent": {"vtn_webhook": webhook}},
    )  # fmt: skip
    published = 0
    started = time.monotonic()
    with LocalStack(config) as stack:
        stack.start_all()
        dso, _ = openadr.publisher(openadr.OpenAdrFiles(config.openadr_folder))
        event_id = stack.published["sites"]["site1"]["event"]
        initial = datetime.fromisoformat(dso.get_event(event_id)["modificationDateTime"].replace("Z", "+00:00"))
        last = -1
        while stack.processes["simulator"].poll() is None:
            step = stack.get_json("/status")["step"]
            if step >= 0 and step // every != last // every and step < steps - every:
                last = step
                dso.new_limits(event_id, 200.0 if published % 2 == 0 else 500.0)
                published += 1
            stack.supervise()
            time.sleep(0.05)
        stack.wait_simulator(timeout_s=60)
        time.sleep(1.0)  # the last step's meter reading and ledger row
        rows = stack.get_json("/dso/compliance")["rows"]
    csms = json.loads((out / "csms_summary.json").read_text())
    answered: dict[int, float] = {}
    for entry in csms["steps"]:  # the last answer of each step: a re-cut step's is the re-cut's
        if entry["published_to_answered_ms"] is not None:
            answered[entry["step"]] = entry["published_to_answered_ms"] / 1000.0

    def changed(row: dict[str, Any]) -> bool:  # under a version the DSO published during the day, not at its start
        stamp = row.get("event_modified_at")
        return row["reach_s"] is not None and stamp is not None and datetime.fromisoformat(stamp) > initial

    changes = [r for r in rows if changed(r)]
    to_setpoints = [r["reach_s"] for r in changes]
    to_chargers = [r["reach_s"] + answered.get(r["step"], 0.0) for r in changes]
    return {
        "feeder": "34bus", "charge_points": 150, "steps": steps, "step_seconds": step_seconds,
        "webhook": webhook, "poll_s": 30.0, "limits_published": published, "changes_measured": len(changes),
        "exceeded_steps": sum(1 for r in rows if r["margin_kw"] is not None and r["margin_kw"] < -0.01),
        "day_wall_s": round(time.monotonic() - started, 1),
        "to_setpoints": percentiles(to_setpoints), "to_chargers": percentiles(to_chargers),
    }  # fmt: skip


def vtn_load(work: Path, *, clients: int, seconds: float) -> dict[str, Any]:
    """The VTN as its own process over HTTPS; ``clients`` VENs reading their events as fast as it answers."""
    port = free_port()
    files = openadr.prepare(work / "openadr", sites=["site1"], vtn_url=f"https://127.0.0.1:{port}", insecure=False)
    settings = openadr.vtn_settings(files.folder, port=port, insecure=False) | {"check_two_days": False}
    environment = {f"VTN_{k.upper()}": str(v) for k, v in settings.items() if v is not None}
    process = subprocess.Popen([sys.executable, "-m", "dso_feed.vtn"], env={**os.environ, **environment},
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(f"https://127.0.0.1:{port}/auth/server", verify=str(files.ca), timeout=1.0)
                break
            except httpx.HTTPError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        starts = {"site1": datetime(2026, 12, 24, tzinfo=UTC)}
        openadr.publish(files, starts=starts, steps=96, base_kw={"site1": 1000.0}, cut_kw={"site1": 300.0},
                        safe_kw={"site1": 300.0})  # fmt: skip
        ven = json.loads(files.ven.read_text())
        token = httpx.post(f"https://127.0.0.1:{port}/auth/token", verify=str(files.ca), data={
            "grant_type": "client_credentials", "client_id": ven["client_id"],
            "client_secret": ven["client_secret"]}).json()["access_token"]  # fmt: skip
        latencies: list[list[float]] = [[] for _ in range(clients)]
        errors = [0] * clients
        stop_at = time.monotonic() + seconds

        def read(k: int) -> None:
            with httpx.Client(verify=str(files.ca), headers={"Authorization": f"Bearer {token}"}) as http:
                while time.monotonic() < stop_at:
                    began = time.perf_counter()
                    answer = http.get(f"https://127.0.0.1:{port}/events",
                                      params={"targetType": "POWER_SERVICE_LOCATION",
                                              "targetValues": ven["connections"]["site1"]})  # fmt: skip
                    if answer.status_code != 200 or not answer.json():
                        errors[k] += 1
                    latencies[k].append(time.perf_counter() - began)

        threads = [threading.Thread(target=read, args=(k,)) for k in range(clients)]
        began = time.monotonic()
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
        elapsed = time.monotonic() - began
    finally:
        process.terminate()
        process.wait(timeout=20)
    every = [x for found in latencies for x in found]
    return {
        "clients": clients, "seconds": round(elapsed, 1), "requests": len(every), "errors": sum(errors),
        "requests_per_s": round(len(every) / elapsed, 1),
        "p50_ms": round(float(np.percentile(every, 50)) * 1000, 2),
        "p99_ms": round(float(np.percentile(every, 99)) * 1000, 2),
    }  # fmt: skip


@app.command()
def main(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    steps: Annotated[int, typer.Option(help="steps of each replayed day")] = 96,
    every: Annotated[int, typer.Option(help="a new limit every this many steps")] = 8,
    polling_every: Annotated[int, typer.Option(help="the same when polling alone (longer than its 30 s)")] = 40,
    step_seconds: Annotated[float, typer.Option(help="the accelerated pace [s per step]")] = 1.0,
    slow_step_seconds: Annotated[float, typer.Option(help="the slower pace of the third case [s per step]")] = 10.0,
    slow_steps: Annotated[int, typer.Option(help="steps of the slower day")] = 24,
    clients: Annotated[int, typer.Option(help="VEN threads reading the VTN at once")] = 8,
    seconds: Annotated[float, typer.Option(help="how long they read")] = 10.0,
) -> None:
    """Time a DSO's new limit to the chargers, and the VTN's rate of answers."""
    set_threads(1)
    results: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as work:
        # Polling alone: a new version less often than the 30 s poll, so that no version is replaced unseen.
        cases = [(steps, step_seconds, True, every), (steps, step_seconds, False, polling_every),
                 (slow_steps, slow_step_seconds, True, 4)]  # fmt: skip
        for k, (n, pace, webhook, period) in enumerate(cases):
            r = day(Path(work) / f"day{k}", steps=n, step_seconds=pace, every=period, webhook=webhook)
            results.append(r)
            print(f"{pace:g} s/step, {'webhook' if webhook else 'polling every 30 s'}: {r['changes_measured']} "
                  f"changes, to the chargers p50 {r['to_chargers']['p50_s']} s, p99 {r['to_chargers']['p99_s']} s, "
                  f"max {r['to_chargers']['max_s']} s; steps over a limit {r['exceeded_steps']}")  # fmt: skip
        load = vtn_load(Path(work), clients=clients, seconds=seconds)
        print(f"VTN: {load['requests_per_s']} requests/s with {clients} VENs (p50 {load['p50_ms']} ms, p99 "
              f"{load['p99_ms']} ms, {load['errors']} errors)")  # fmt: skip
    write_json(str(json_path) if json_path else None,
               {"machine": machine(), "bar_p99_s": BAR_S, "days": results, "vtn": load})  # fmt: skip


if __name__ == "__main__":
    app()
