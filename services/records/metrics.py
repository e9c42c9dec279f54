"""The writer's Prometheus metrics (``v2g_records_*``), the same for every service that writes records."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from .writer import RecordWriter


class RecordsCollector:
    """Facts written, lost, refused and queued, failed batches, unexpected errors, and whether the writer is
    healthy, of one writer."""

    def __init__(self, writer: RecordWriter) -> None:
        self.writer = writer

    def collect(self) -> Iterator[Any]:
        """The families, read at scrape time."""
        writer, counts = self.writer, self.writer.counts
        written = CounterMetricFamily(
            "v2g_records_written", "Facts written to the records, by table.", labels=["table"]
        )
        for table, n in sorted(counts.by_table.items()):
            written.add_metric([table], n)
        yield written
        lost = CounterMetricFamily("v2g_records_lost", "Facts dropped: queue full while the database was away.")
        lost.add_metric([], counts.lost)
        yield lost
        errors = CounterMetricFamily("v2g_records_write_errors", "Record batches that failed (each retried).")
        errors.add_metric([], counts.write_errors)
        yield errors
        invalid = CounterMetricFamily(
            "v2g_records_invalid", "Facts refused as such (at submit or by the database) and dropped.", labels=["table"]
        )
        for table, n in sorted(counts.invalid_by_table.items()):
            invalid.add_metric([table], n)
        yield invalid
        unexpected = CounterMetricFamily(
            "v2g_records_unexpected_errors", "Writer errors that were neither an outage nor a refused fact."
        )
        unexpected.add_metric([], counts.unexpected_errors)
        yield unexpected
        queued = GaugeMetricFamily("v2g_records_queued", "Facts waiting to be written.")
        queued.add_metric([], writer.queued)
        yield queued
        healthy = GaugeMetricFamily("v2g_records_healthy", "1 while the last write succeeded.")
        healthy.add_metric([], float(writer.healthy))
        yield healthy


__all__ = ["RecordsCollector"]
