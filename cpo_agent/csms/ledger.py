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
from typing import Any

from services.records import RecordWriter

# The gateway's Port and EVSession (`cpo_agent.csms.gateway`, which imports this module): read, never changed.
Port = Any
EVSession = Any

log = logging.getLogger("csms.records")


class Ledger:
    """The CSMS's side of the records; every method does nothing without a writer (records off)."""

    def __init__(self, writer: RecordWriter | None = None) -> None:
        self.writer = writer

    def boot(self, port: Port, at: datetime) -> None:
        if self.writer is not None:
            self.writer.submit("charge_points", {
                "charge_point_id": port.entry.charge_point_id, "charger_id": port.entry.charger_id,
                "ocpp_version": port.version, "last_boot_at": at, "last_seen_at": at,
            })  # fmt: skip

    def seen(self, ports: list[Port], at: datetime) -> None:
        """The charge points connected at a step (one row each, updated in place)."""
        if self.writer is not None:
            for port in ports:
                self.writer.submit("charge_points", {
                    "charge_point_id": port.entry.charge_point_id, "charger_id": port.entry.charger_id,
                    "ocpp_version": port.version, "last_seen_at": at,
                })  # fmt: skip

    def transaction(self, port: Port, session: EVSession, at: datetime) -> None:
        """The transaction's row as the CSMS now knows it (written whole; the last write wins)."""
        if self.writer is None:
            return
        soc_end = session.soc_pct if session.ended is not None else None
        self.writer.submit("transactions", {
            "transaction_id": session.transaction_id, "charge_point_id": port.entry.charge_point_id, "evse_id": 1,
            "id_token": session.id_token, "authorized": session.authorized, "bidirectional": port.bidirectional,
            "started_at": session.started or at, "ended_at": session.ended, "stop_reason": session.stop_reason,
            "soc_start": session.soc_start_pct, "soc_end": soc_end,
            "requested_energy_kwh": session.energy_amount_kwh, "departure_at": session.departure,
            "capacity_kwh": session.capacity_kwh, "max_charge_kw": session.max_charge_kw,
            "max_discharge_kw": session.max_discharge_kw, "import_start_wh": session.import_start_wh,
            "import_wh": session.import_wh, "export_start_wh": session.export_start_wh, "export_wh": session.export_wh,
            "energy_charged_kwh": session.energy_charged_kwh, "energy_discharged_kwh": session.energy_discharged_kwh,
            "last_seq_no": session.last_seq_no, "updated_at": at,
        })  # fmt: skip

    def event(
        self, port: Port, transaction_id: str, *, seq_no: int, event_type: str, trigger: str | None,
        timestamp: datetime, offline: bool,
    ) -> None:  # fmt: skip
        """A TransactionEvent, once per (transaction, seqNo): a repeated or late one is not written again."""
        if self.writer is not None:
            self.writer.submit("transaction_events", {
                "transaction_id": transaction_id, "seq_no": seq_no, "charge_point_id": port.entry.charge_point_id,
                "event_type": event_type, "trigger_reason": trigger, "timestamp": timestamp, "offline": offline,
            })  # fmt: skip

    def meter(self, port: Port, session: EVSession, meter_value: list[dict[str, Any]], parse: Any) -> None:
        """One row per sampled moment of a transaction (once per (transaction, time))."""
        if self.writer is None:
            return
        for reading in meter_value:
            if not reading.get("timestamp"):
                continue
            self.writer.submit("meter_values", {
                "transaction_id": session.transaction_id, "charge_point_id": port.entry.charge_point_id,
                "measured_at": parse(reading["timestamp"]), "energy_import_wh": session.import_wh,
                "energy_export_wh": session.export_wh, "power_kw": session.power_kw, "soc_pct": session.soc_pct,
            })  # fmt: skip

    def profile(
        self, port: Port, transaction_id: str, *, epoch: str, step: int, limit_kw: float, status: str, at: datetime
    ) -> None:
        if self.writer is not None:
            self.writer.submit("charging_profiles", {
                "epoch": epoch, "step": step, "charge_point_id": port.entry.charge_point_id,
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
