"""An accelerated week of the main job through OCPP with the records on: does anything grow that should not?

    python -m benchmarks.soak --days 7 --json docs/benchmarks/soak.json

Each day is a different generated day of the demo's seed, replayed as fast as the stack runs. At every day's end
it reads each service's resident memory (VmRSS), the records database's size, and the day's decisions and
transactions from the records; at the end the facts lost (written by the CSMS and the agent: both must be 0).
``rss_growth_after_day_1`` is each service's RSS at the end over its RSS after the first day, minus 1: flat
within 10 % is the bar.
"""

from __future__ import annotations

import json
import tempfile
import time
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any

import typer
from sqlalchemy import func, select

from benchmarks.common import machine, process_memory_mib, write_json
from services.keys import ChargersVia
from services.records import TABLES, Records, connect, utc
from stack.local import LocalStack, StackConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)


def database_mib(out: Path) -> float:
    return sum(p.stat().st_size for p in out.glob("records.sqlite*")) / 2**20


def per_day(url: str, *, steps: int, days: int) -> list[dict[str, int]]:
    """Decisions, transactions (by start), meter values and profiles of each replayed day, from the records. The
    generated days are not consecutive dates, so a day's time window is that of its steps' decisions."""
    engine = connect(url)
    d, t, m, p = (TABLES[n] for n in ("decisions", "transactions", "meter_values", "charging_profiles"))
    naive = engine.dialect.name == "sqlite"  # SQLite keeps UTC times without their zone
    rows = []
    with engine.connect() as connection:

        def count(table: Any, column: Any, low: Any, high: Any) -> int:
            query = select(func.count()).select_from(table).where(column >= low, column < high)
            return int(connection.execute(query).scalar() or 0)

        for day in range(days):
            in_day = (d.c.step >= day * steps, d.c.step < (day + 1) * steps)
            begin, last = connection.execute(select(func.min(d.c.time), func.max(d.c.time)).where(*in_day)).one()
            begin, end = utc(begin), utc(last)
            assert begin is not None and end is not None, f"no decision recorded on day {day}"
            end += timedelta(minutes=15)
            if naive:
                begin, end = begin.replace(tzinfo=None), end.replace(tzinfo=None)
            rows.append({
                "decisions": count(d, d.c.step, day * steps, (day + 1) * steps),
                "transactions": count(t, t.c.started_at, begin, end),
                "meter_values": count(m, m.c.measured_at, begin, end),
                "charging_profiles": count(p, p.c.step, day * steps, (day + 1) * steps),
            })  # fmt: skip
    engine.dispose()
    return rows


@app.command()
def main(
    days: Annotated[int, typer.Option(help="days replayed back to back")] = 7,
    chargers: Annotated[int, typer.Option(help="charge points (OCPP 2.1, emulated)")] = 150,
    json_path: Annotated[Path | None, typer.Option("--json", help="write the results here")] = None,
    port: Annotated[int, typer.Option(help="first of the loopback ports used")] = 7700,
) -> None:
    """Replay days back to back through OCPP with the records on; memory, database size and counts per day."""
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as work:
        config = StackConfig(
            out=Path(work) / "soak", chargers=chargers, days=days, chargers_via=ChargersVia.OCPP, scenario_index=1,
            router_port=port, http_port=port + 1, csms_port=port + 2,
        )  # fmt: skip
        url = config.records_url
        assert url is not None
        started = time.monotonic()
        with LocalStack(config) as stack:
            stack.start_all()
            steps = config.steps
            day = 0
            while day < days and stack.processes["simulator"].poll() is None:
                # Sampled two steps before each day's end (the simulator ends with the last day).
                if stack.get_json("/status")["step"] >= (day + 1) * steps - 2:
                    alive = {s: p.pid for s, p in stack.processes.items() if p.poll() is None}
                    rows.append({
                        "day": day,
                        "wall_s": round(time.monotonic() - started, 1),
                        "rss_mib": {s: round(process_memory_mib(pid), 1) for s, pid in alive.items()},
                        "database_mib": round(database_mib(config.out), 2),
                    })  # fmt: skip
                    print(json.dumps(rows[-1]))
                    day += 1
                stack.supervise()
                time.sleep(0.05)
            summary = stack.wait_simulator(timeout_s=3600)
            agent = stack.get_json("/status")["records"]
        csms = json.loads((config.out / "csms_summary.json").read_text())["records"]
        sessions = Records(connect(url)).sessions()
        for row, found in zip(rows, per_day(url, steps=config.steps, days=len(rows)), strict=True):
            row["per_day"] = found
    first, last = rows[0]["rss_mib"], rows[-1]["rss_mib"]
    growth = {s: round(last[s] / first[s] - 1.0, 3) for s in first if s in last}
    result = {
        "machine": machine(),
        "days": len(rows),
        "charge_points": chargers,
        "per_day": rows,
        "rss_growth_after_day_1": growth,
        "flat_within_10_percent": all(abs(g) <= 0.10 for g in growth.values()),
        "database_mib_per_day": round(rows[-1]["database_mib"] / len(rows), 2),
        "lost": {"csms": csms["lost"], "cpo_agent": agent["lost"]},
        "sessions": len(sessions),
        "missed_setpoints": summary["missed_setpoints"],
        "restarts": summary["restarts"],
    }
    print(f"RSS growth after day 1: {growth}; database {result['database_mib_per_day']} MiB/day; lost {result['lost']}")
    write_json(str(json_path) if json_path else None, result)


if __name__ == "__main__":
    app()
