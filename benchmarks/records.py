"""Rows written per second into the records, SQLite (the embedded default) against PostgreSQL (a throwaway
server on this machine) in the same run, with a site's step as the batch: per step, every charge point's
last-seen row, transaction row, meter value and charging profile, and one decision.

    python -m benchmarks.records --json docs/benchmarks/records.json

Also how long `RecordWriter.submit` takes on the caller's thread (the steering and decision paths): it only
queues, so it is the same on both.
"""

from __future__ import annotations

import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from benchmarks.common import machine, write_json
from benchmarks.postgres import throwaway_server
from services.records import RecordWriter, connect, migrate, sqlite_url

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
T0 = datetime(2020, 8, 3, tzinfo=UTC)


def step_facts(step: int, chargers: int) -> list[tuple[str, dict[str, Any]]]:
    at = T0 + timedelta(minutes=15 * step)
    facts: list[tuple[str, dict[str, Any]]] = []
    for c in range(chargers):
        cp, tx = f"CP{c:04d}", f"tx-{c}-{step // 32}"
        facts += [
            ("charge_points", {"charge_point_id": cp, "charger_id": c, "ocpp_version": "ocpp2.1", "last_seen_at": at}),
            (
                "transactions",
                {
                    "transaction_id": tx,
                    "charge_point_id": cp,
                    "evse_id": 1,
                    "id_token": "T",
                    "authorized": True,
                    "bidirectional": True,
                    "started_at": T0,
                    "energy_charged_kwh": 1.0 * step,
                    "energy_discharged_kwh": 0.0,
                    "import_wh": 1000.0 * step,
                    "updated_at": at,
                },
            ),
            (
                "meter_values",
                {
                    "transaction_id": tx,
                    "charge_point_id": cp,
                    "measured_at": at,
                    "energy_import_wh": 1000.0 * step,
                    "power_kw": 7.0,
                    "soc_pct": 50.0,
                },
            ),
            (
                "charging_profiles",
                {
                    "epoch": "e",
                    "step": step,
                    "charge_point_id": cp,
                    "transaction_id": tx,
                    "limit_kw": 7.0,
                    "status": "Accepted",
                    "sent_at": at,
                },
            ),
        ]
    facts.append(
        (
            "decisions",
            {
                "epoch": "e",
                "step": step,
                "site": "s",
                "time": at,
                "mode": "normal",
                "policy": "p",
                "decision_ms": 1.0,
                "charge_kw": 1.0,
                "discharge_kw": 0.0,
                "sessions": chargers,
            },
        )
    )
    return facts


def measure(url: str, *, steps: int, chargers: int, kind: str) -> dict[str, Any]:
    engine = connect(url)
    migrate(engine)
    writer = RecordWriter(engine, service="benchmark")
    submit_us: list[float] = []
    per_step_s: list[float] = []
    rows = 0
    started = time.perf_counter()
    for step in range(steps):
        facts = step_facts(step, chargers)
        for table, row in facts:
            t = time.perf_counter()
            writer.submit(table, row)
            submit_us.append((time.perf_counter() - t) * 1e6)
        rows += len(facts)
        t = time.perf_counter()
        assert writer.wait_written(120), "the writer did not keep up"
        per_step_s.append(time.perf_counter() - t)
    wall_s = time.perf_counter() - started
    writer.close()
    return {
        "database": kind,
        "steps": steps,
        "charge_points": chargers,
        "facts": rows,
        "facts_per_s": round(rows / sum(per_step_s), 0),
        "step_write_p50_ms": round(float(np.percentile(per_step_s, 50)) * 1000, 2),
        "step_write_p99_ms": round(float(np.percentile(per_step_s, 99)) * 1000, 2),
        "submit_p99_us": round(float(np.percentile(submit_us, 99)), 2),
        "wall_s": round(wall_s, 2),
        "lost": writer.counts.lost,
    }


@app.command()
def main(
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    steps: Annotated[int, typer.Option(help="steps written (96 is a day)")] = 96,
    chargers: Annotated[int, typer.Option(help="charge points per step")] = 150,
) -> None:
    """Rows per second into SQLite and PostgreSQL, batched per step as the services write them."""
    results = []
    with tempfile.TemporaryDirectory() as work:
        results.append(
            measure(sqlite_url(Path(work) / "records.sqlite"), steps=steps, chargers=chargers, kind="sqlite")
        )
    with throwaway_server() as url:
        results.append(measure(url, steps=steps, chargers=chargers, kind="postgresql"))
    for r in results:
        print(
            f"{r['database']}: {r['facts_per_s']:.0f} facts/s, a step of {chargers} charge points written in "
            f"p50 {r['step_write_p50_ms']} ms / p99 {r['step_write_p99_ms']} ms; submit() p99 {r['submit_p99_us']} µs; "
            f"{r['lost']} lost"
        )
    ratio = results[0]["facts_per_s"] / max(results[1]["facts_per_s"], 1e-9)
    print(f"sqlite / postgresql facts per second = {ratio:.2f}")
    write_json(
        str(json_path) if json_path else None,
        {"machine": machine(), "sqlite_over_postgresql_facts_per_s": round(ratio, 2), "results": results},
    )


if __name__ == "__main__":
    app()
