"""The system of record's tables (SQLAlchemy Core): what the site did, written by the service that learned it.

Times are UTC in the simulated clock of the site (the charge points' and the replay's timestamps). Energy in kWh
or Wh and power in kW as the column names say. No foreign keys: each service writes its own facts on its own
schedule (the CSMS its charge points, transactions, meter values and profiles; the agent its decisions and the
DSO feed steps it used), so no write waits for another service's.

The tables are created and changed only by the Alembic migrations next to this module (`services.records.migrate`);
a test checks that the migrated database matches these definitions.
"""

from __future__ import annotations

from collections.abc import Mapping
from datetime import datetime
from numbers import Real
from typing import Any

from sqlalchemy import (
    Boolean,
    Column,
    DateTime,
    Double,
    Integer,
    MetaData,
    String,
    Table,
    UniqueConstraint,
)

metadata = MetaData()

ID = String(64)
"""OCPP identifiers (charge point id, transaction id) are at most 36 to 48 characters."""
ID_TOKEN = String(255)
"""An idToken: at most 255 characters in OCPP 2.1 (36 in 2.0.1, 20 in 1.6); migration 0003."""


def stamp(name: str, *, nullable: bool = True) -> Column[object]:
    return Column(name, DateTime(timezone=True), nullable=nullable)


charge_points = Table(
    "charge_points",
    metadata,
    Column("charge_point_id", ID, primary_key=True),
    Column("charger_id", Integer, nullable=True),
    Column("ocpp_version", String(16), nullable=True),
    stamp("last_boot_at"),
    stamp("last_seen_at"),
)

transactions = Table(
    "transactions",
    metadata,
    # A transaction is its charge point's: OCPP 2.x ids are unique per station only (migration 0004).
    Column("transaction_id", ID, primary_key=True),
    Column("charge_point_id", ID, primary_key=True, index=True),
    Column("site", ID, nullable=True, index=True),  # the CSMS's site of the station (migration 0006; None before)
    Column("evse_id", Integer, nullable=False),
    Column("id_token", ID_TOKEN, nullable=True),
    Column("authorized", Boolean, nullable=False),
    Column("bidirectional", Boolean, nullable=False),
    stamp("started_at", nullable=False),
    stamp("ended_at"),
    Column("stop_reason", String(32), nullable=True),
    Column("soc_start", Double, nullable=True),
    Column("soc_end", Double, nullable=True),
    Column("requested_energy_kwh", Double, nullable=True),
    stamp("departure_at"),
    Column("capacity_kwh", Double, nullable=True),
    Column("max_charge_kw", Double, nullable=True),
    Column("max_discharge_kw", Double, nullable=True),
    Column("import_start_wh", Double, nullable=True),
    Column("import_wh", Double, nullable=True),
    Column("export_start_wh", Double, nullable=True),
    Column("export_wh", Double, nullable=True),
    Column("energy_charged_kwh", Double, nullable=False),
    Column("energy_discharged_kwh", Double, nullable=False),
    Column("last_seq_no", Integer, nullable=True),
    stamp("updated_at"),
)

transaction_events = Table(
    "transaction_events",
    metadata,
    Column("transaction_id", ID, primary_key=True),
    Column("seq_no", Integer, primary_key=True),
    Column("charge_point_id", ID, primary_key=True),
    Column("event_type", String(16), nullable=False),
    Column("trigger_reason", String(32), nullable=True),
    stamp("timestamp", nullable=False),
    Column("offline", Boolean, nullable=False),
)

meter_values = Table(
    "meter_values",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("transaction_id", ID, nullable=False, index=True),
    Column("charge_point_id", ID, nullable=False),
    stamp("measured_at", nullable=False),
    Column("energy_import_wh", Double, nullable=True),
    Column("energy_export_wh", Double, nullable=True),
    Column("power_kw", Double, nullable=True),
    Column("soc_pct", Double, nullable=True),
    UniqueConstraint("transaction_id", "charge_point_id", "measured_at", name="uq_meter_values_transaction_time"),
)

charging_profiles = Table(
    "charging_profiles",
    metadata,
    Column("id", Integer, primary_key=True, autoincrement=True),
    Column("epoch", ID, nullable=False),
    Column("step", Integer, nullable=False),
    Column("charge_point_id", ID, nullable=False),
    Column("transaction_id", ID, nullable=False, index=True),
    Column("limit_kw", Double, nullable=False),
    Column("status", String(32), nullable=False),
    stamp("sent_at", nullable=False),
)

decisions = Table(
    "decisions",
    metadata,
    Column("epoch", ID, primary_key=True),
    Column("step", Integer, primary_key=True),
    Column("site", ID, nullable=False),
    Column("time", DateTime(timezone=True), nullable=False, index=True),
    Column("mode", String(32), nullable=False),
    Column("policy", String(32), nullable=False),
    Column("decision_ms", Double, nullable=False),
    Column("charge_kw", Double, nullable=False),
    Column("discharge_kw", Double, nullable=False),
    Column("sessions", Integer, nullable=False),
    Column("vm_min_pu_predicted", Double, nullable=True),
    Column("vm_max_pu_predicted", Double, nullable=True),
    Column("vm_min_pu_measured", Double, nullable=True),
    Column("vm_max_pu_measured", Double, nullable=True),
    Column("decider", Integer, nullable=False, server_default="0"),  # migration 0008: `FENCED`
)

feed_steps = Table(
    "feed_steps",
    metadata,
    Column("epoch", ID, primary_key=True),
    Column("step", Integer, primary_key=True),
    stamp("time", nullable=False),
    Column("feeder", String(32), nullable=False),
    Column("price_charge_eur_mwh", Double, nullable=False),
    Column("price_discharge_eur_mwh", Double, nullable=False),
    Column("load_kw_total", Double, nullable=False),
    Column("load_kvar_total", Double, nullable=False),
    Column("pv_kw_total", Double, nullable=False),
)

dso_limits = Table(
    "dso_limits",
    metadata,
    # The compliance ledger (migration 0007): per site and decided step, the DSO's limit in force (OpenADR 3), the
    # setpoints before and after it, the connection's measured import, and how long a new limit took to reach them.
    Column("site", ID, primary_key=True),
    Column("epoch", ID, primary_key=True),
    Column("step", Integer, primary_key=True),
    Column("time", DateTime(timezone=True), nullable=False, index=True),
    Column("source", String(16), nullable=False),  # event, safe_mode or none
    Column("event_id", ID, nullable=True),
    stamp("event_modified_at"),
    Column("import_limit_kw", Double, nullable=True),
    Column("export_limit_kw", Double, nullable=True),
    Column("import_limit_before_kw", Double, nullable=True),  # the step's first limit, when it changed mid-step
    Column("policy_kw", Double, nullable=False),
    Column("setpoints_kw", Double, nullable=False),
    Column("measured_kw", Double, nullable=True),
    Column("reach_s", Double, nullable=True),
    Column("decider", Integer, nullable=False, server_default="0"),  # migration 0008: `FENCED`
)

decider_leases = Table(
    "decider_leases",
    metadata,
    # One decider per site (`services.records.leases`): written by the agents themselves, never through the writer.
    Column("site", ID, primary_key=True),
    Column("holder", String(128), nullable=False),
    Column("epoch", Integer, nullable=False),
    Column("renewals", Integer, nullable=False),
    Column("ttl_s", Double, nullable=False),
    stamp("renewed_at", nullable=False),
)

TABLES = {table.name: table for table in metadata.sorted_tables}
"""Every table by name (what a fact names)."""
UPSERT = frozenset({"charge_points", "transactions", "decisions", "feed_steps", "dso_limits"})
"""Tables whose rows a later fact updates (by primary key: the columns it gives, the others kept)."""
ONCE = {
    "transaction_events": ("transaction_id", "seq_no", "charge_point_id"),
    "meter_values": ("transaction_id", "charge_point_id", "measured_at"),
}
"""Tables whose rows are written once: a fact again (a late or repeated OCPP message) is ignored, by these keys."""
FENCED = {"decisions": "decider", "dso_limits": "decider"}
"""Upsert tables whose rows carry the writing decider's lease epoch (`services.records.leases`; 0: no lease) in
this column: a fact replaces or updates a row only if its epoch is at least the row's, so a stale decider woken after
its site was taken over (its setpoints refused where they are applied) cannot overwrite the new decider's record of
the same step. A fact without the column is not fenced (the measured voltages: those of the setpoints applied)."""
UPDATE_PREFIX = "update:"
"""A fact for table ``UPDATE_PREFIX + name`` changes columns of a row that exists (`RecordWriter.update`)."""


def fact_problems(table: str, row: Mapping[str, Any]) -> list[str]:
    """Every reason the database would refuse ``row`` for ``table`` (or its driver fail on it), named by column and
    never with the value (an idToken is personal data): an unknown column, a missing primary key, text that is not
    text, not encodable as UTF-8 (a lone surrogate), holds NUL (PostgreSQL refuses it) or is longer than its
    column, a time that is not a time, a number that is not a number. An update names a subset of columns; an
    insert may too (the database then checks its NOT NULL columns, `RecordWriter` drops the fact alone)."""
    name = table.removeprefix(UPDATE_PREFIX)
    if name not in TABLES:
        return [f"no table {name!r}"]
    columns = TABLES[name].c
    problems = [f"unknown column {key!r}" for key in row if key not in columns]
    for column in TABLES[name].primary_key.columns:
        if column.name not in row and column.autoincrement is not True:
            problems.append(f"{column.name}: missing (primary key)")
    for key, value in row.items():
        if key not in columns or value is None:
            continue
        kind = columns[key].type
        if isinstance(kind, String):
            if not isinstance(value, str):
                problems.append(f"{key}: {type(value).__name__}, not text")
            elif "\x00" in value:
                problems.append(f"{key}: holds NUL")
            elif not _utf8(value):
                problems.append(f"{key}: not encodable as UTF-8")
            elif kind.length is not None and len(value) > kind.length:
                problems.append(f"{key}: {len(value)} characters, more than {kind.length}")
        elif isinstance(kind, DateTime) and not isinstance(value, datetime):
            problems.append(f"{key}: {type(value).__name__}, not a time")
        elif isinstance(kind, Double | Integer) and not isinstance(value, Real):
            problems.append(f"{key}: {type(value).__name__}, not a number")
    return problems


def _utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


__all__ = ["FENCED", "ONCE", "TABLES", "UPDATE_PREFIX", "UPSERT", "fact_problems", "metadata"]
