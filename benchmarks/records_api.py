"""The operator's records API on a year's worth of sessions: one page of /sessions against the whole list, and the
streamed /sessions.csv (its pages, as the route yields them) against the same CSV made in one piece (what the agent
did before), in the same run on the same SQLite file: time and the Python heap's peak; and how late a 10 ms ticker
on another thread (the agent's decisions share the interpreter) wakes while concurrent CSV exports run.

    python -m benchmarks.records_api --sessions 20000 --json docs/benchmarks/records_api.json
"""

from __future__ import annotations

import tempfile
import threading
import time
import tracemalloc
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer
from fastapi.testclient import TestClient

from benchmarks.common import machine, write_json
from cpo_agent.algorithms.policies import ChargeAsFastAsPossible
from cpo_agent.service.auth import Access
from cpo_agent.service.controller import Controller, Limits
from cpo_agent.service.routers.records import CSV_PAGE, cdr_pages, cdr_rows
from cpo_agent.service.routes import build_app
from services.keys import Keys
from services.records import Records, RecordWriter, connect, migrate, sqlite_url
from services.records.queries import Page
from simulator.physics import feeders

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None)
T0 = datetime(2020, 1, 1, tzinfo=UTC)
TICK_S = 0.01
POLICY = {"name": "cafap", "checkpoint": "shipped"}
CHARGERS = 150


def fill(url: str, sessions: int) -> None:
    writer = RecordWriter(connect(url), service="benchmark", flush_interval_s=0.05)
    for k in range(sessions):
        started = T0 + timedelta(minutes=26 * k)  # about 20 000 sessions a year
        writer.submit("transactions", {
            "transaction_id": f"{k:08d}-{'x' * 27}", "charge_point_id": f"CP{k % 150:04d}", "site": "site1",
            "evse_id": 1, "id_token": f"TOKEN{k % 997:05d}", "authorized": True, "bidirectional": True,
            "started_at": started, "ended_at": started + timedelta(hours=5), "stop_reason": "EVDisconnected",
            "energy_charged_kwh": 25.0, "energy_discharged_kwh": 2.5, "soc_start": 30.0, "soc_end": 80.0,
        })  # fmt: skip
    assert writer.wait_written(120)
    writer.close()


def measured(run: Callable[[], int]) -> dict[str, float]:
    """Seconds, response bytes and the Python heap's peak [MiB] of one call."""
    tracemalloc.start()
    started = time.perf_counter()
    size = run()
    seconds = time.perf_counter() - started
    peak = tracemalloc.get_traced_memory()[1] / 2**20
    tracemalloc.stop()
    return {"seconds": round(seconds, 4), "bytes": size, "peak_mib": round(peak, 2)}


def ticker_lateness_ms(load: Callable[[], object], downloads: int) -> dict[str, float]:
    """p50/p99 of how late a 10 ms ticker wakes while ``downloads`` threads run ``load`` (0: alone)."""
    late: list[float] = []
    stop = threading.Event()

    def tick() -> None:
        due = time.perf_counter() + TICK_S
        while not stop.is_set():
            time.sleep(max(0.0, due - time.perf_counter()))
            late.append((time.perf_counter() - due) * 1000.0)
            due += TICK_S

    ticker = threading.Thread(target=tick)
    ticker.start()
    if downloads == 0:
        time.sleep(2.0)
    else:
        workers = [threading.Thread(target=load) for _ in range(downloads)]
        for worker in workers:
            worker.start()
        for worker in workers:
            worker.join()
    stop.set()
    ticker.join()
    return {"p50": round(float(np.percentile(late, 50)), 2), "p99": round(float(np.percentile(late, 99)), 2)}


@app.command()
def main(
    sessions: Annotated[int, typer.Option(help="Ended sessions in the records.")] = 20_000,
    downloads: Annotated[int, typer.Option(help="Concurrent CSV downloads beside the ticker.")] = 4,
    json_path: Annotated[str | None, typer.Option("--json", help="Write the results here.")] = None,
) -> None:
    with tempfile.TemporaryDirectory() as folder:
        url = sqlite_url(Path(folder) / "records.sqlite")
        migrate(connect(url))
        fill(url, sessions)
        records = Records(connect(url))
        client = TestClient(build_app_for(records))

        def streamed() -> int:  # what the route streams, without a client that holds the whole answer
            def fetch(cursor: str | None) -> Page:
                return records.sessions_page(ended_only=True, details=True, limit=CSV_PAGE, cursor=cursor)

            return sum(len(chunk.encode()) for chunk in cdr_pages(fetch(None), fetch))

        def one_piece() -> int:
            return len(cdr_rows(records.sessions(ended_only=True, details=True)).encode())

        results: dict[str, Any] = {
            "sessions": sessions,
            "page": measured(lambda: len(client.get("/sessions").content)),
            "whole_list": measured(lambda: len(client.get("/sessions", params={"limit": 10_000}).content)),
            "csv_route": measured(lambda: len(client.get("/sessions.csv").content)),
            "csv_streamed": measured(streamed),
            "csv_one_piece": measured(one_piece),
            "ticker_late_ms": {
                "alone": ticker_lateness_ms(lambda: None, 0),
                "csv_streamed": ticker_lateness_ms(streamed, downloads),
                "csv_one_piece": ticker_lateness_ms(one_piece, downloads),
            },
            "downloads": downloads,
        }
    streamed_csv, whole_csv = results["csv_streamed"], results["csv_one_piece"]
    results["ratios"] = {
        "csv_peak_memory_streamed_over_one_piece": round(streamed_csv["peak_mib"] / whole_csv["peak_mib"], 3),
        "csv_time_streamed_over_one_piece": round(streamed_csv["seconds"] / whole_csv["seconds"], 3),
    }
    results["machine"] = machine()
    write_json(json_path, results)


def build_app_for(records: Records) -> Any:
    """The agent's app over one site deciding by charge-as-fast-as-possible (only its records routes are asked)."""
    controller = Controller(
        keys=Keys("34bus", "site1"), feeder=feeders.load("34bus"), n_chargers=CHARGERS,
        policy=ChargeAsFastAsPossible(CHARGERS), limits=Limits(feed_timeout_s=0.5, max_feed_age_steps=2),
    )  # fmt: skip
    return build_app(controller, POLICY, access=Access.open(), records=records, writer=None)


if __name__ == "__main__":
    app()
