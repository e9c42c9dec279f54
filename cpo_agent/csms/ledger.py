"""What the CSMS learns, as facts for the system of record (`services.records`): charge points (boots, last
seen), transactions with their events and meter values, every charging profile sent and how it was answered;
and, at start, the open transactions read back so that a restarted CSMS steers the sessions it had.

Every write goes through `RecordWriter.submit` (queued, written by its own thread once a step): the OCPP
handlers and the steering never wait for the database.
"""

from __future__ import annotations

import asyncio
import logging
from datetime import datetime

from services.ocpp.messages import TransactionEvent
from services.records import RecordWriter

from .state import SESSION_COLUMNS, EVSession, Port

log = logging.getLogger("csms.records")


class Ledger:
    """The CSMS's side of the records; every method does nothing without a writer (records off)."""

    def __init__(self, writer: RecordWriter | None = None, *, site: str | None = None) -> None:
        self.writer, self.site = writer, site
        """``site``: the CSMS's site of these stations, on every transaction (``GET /sessions?site=``)."""

    def boot(self, port: Port, at: datetime) -> None:
        if self.writer is not None:
            self.writer.submit("charge_points", {
                "charge_point_id": port.cp_id, "charger_id": port.entry.charger_id,
                "ocpp_version": port.version, "last_boot_at": at, "last_seen_at": at,
            })  # fmt: skip

    def seen(self, ports: list[Port], at: datetime) -> None:
        """The charge points connected at a step (one row each, updated in place)."""
        if self.writer is not None:
            for port in ports:
                self.writer.submit("charge_points", {
                    "charge_point_id": port.cp_id, "charger_id": port.entry.charger_id,
                    "ocpp_version": port.version, "last_seen_at": at,
                })  # fmt: skip

    def transaction(self, port: Port, session: EVSession, at: datetime) -> None:
        """The transaction's row as the CSMS now knows it (written whole; the last write wins)."""
        if self.writer is None:
            return
        row = {column: getattr(session, name) for name, column in SESSION_COLUMNS.items()}
        self.writer.submit("transactions", row | {
            "transaction_id": session.transaction_id, "charge_point_id": port.cp_id, "site": self.site, "evse_id": 1,
            "bidirectional": port.bidirectional, "started_at": session.started or at, "ended_at": session.ended,
            "stop_reason": session.stop_reason, "soc_end": session.soc_pct if session.ended is not None else None,
            "energy_charged_kwh": session.energy_charged_kwh, "energy_discharged_kwh": session.energy_discharged_kwh,
            "updated_at": at,
        })  # fmt: skip

    def event(self, port: Port, event: TransactionEvent) -> None:
        """A TransactionEvent, once per (transaction, seqNo): a repeated or late one is not written again."""
        if self.writer is not None:
            self.writer.submit("transaction_events", {
                "transaction_id": event.transaction_id, "seq_no": event.seq_no, "charge_point_id": port.cp_id,
                "event_type": event.kind, "trigger_reason": event.trigger, "timestamp": event.timestamp,
                "offline": event.offline,
            })  # fmt: skip

    def meter(self, port: Port, session: EVSession, timestamps: tuple[datetime, ...]) -> None:
        """One row per sampled moment of a transaction (once per (transaction, time))."""
        if self.writer is None:
            return
        for moment in timestamps:
            self.writer.submit("meter_values", {
                "transaction_id": session.transaction_id, "charge_point_id": port.cp_id, "measured_at": moment,
                "energy_import_wh": session.import_wh, "energy_export_wh": session.export_wh,
                "power_kw": session.power_kw, "soc_pct": session.soc_pct,
            })  # fmt: skip

    def profile(
        self, port: Port, transaction_id: str, *, epoch: str, step: int, limit_kw: float, status: str, at: datetime
    ) -> None:
        if self.writer is not None:
            self.writer.submit("charging_profiles", {
                "epoch": epoch, "step": step, "charge_point_id": port.cp_id,
                "transaction_id": transaction_id, "limit_kw": limit_kw, "status": status, "sent_at": at,
            })  # fmt: skip

    async def durable(self, *, timeout_s: float = 1.0) -> None:
        """Wait until what was submitted so far is written (before a TransactionEvent is answered: a CSMS killed
        right after answering must not have lost what the station now takes as delivered). Skipped while the
        database is away: the facts stay queued, the answer is not held up."""
        writer = self.writer
        if writer is None or not writer.reachable:
            return
        seq = writer.last_seq
        if not await asyncio.to_thread(writer.wait_for, seq, timeout_s):
            log.warning("records: facts not written within %.1f s; answered anyway (they stay queued)", timeout_s)

    def step_done(self) -> None:
        if self.writer is not None:
            self.writer.flush()


__all__ = ["Ledger"]
