"""Charge points, transactions with their events and meter values, charging profiles (what the CSMS learns).

Revision ID: 0001
Revises:
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def stamp(name: str, *, nullable: bool = True) -> sa.Column[object]:
    """A UTC time column."""
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def upgrade() -> None:
    """Create the tables."""
    op.create_table(
        "charge_points",
        sa.Column("charge_point_id", sa.String(64), primary_key=True),
        sa.Column("charger_id", sa.Integer, nullable=True),
        sa.Column("ocpp_version", sa.String(16), nullable=True),
        stamp("last_boot_at"),
        stamp("last_seen_at"),
    )
    op.create_table(
        "transactions",
        sa.Column("transaction_id", sa.String(64), primary_key=True),
        sa.Column("charge_point_id", sa.String(64), nullable=False),
        sa.Column("evse_id", sa.Integer, nullable=False),
        sa.Column("id_token", sa.String(64), nullable=True),
        sa.Column("authorized", sa.Boolean, nullable=False),
        sa.Column("bidirectional", sa.Boolean, nullable=False),
        stamp("started_at", nullable=False),
        stamp("ended_at"),
        sa.Column("stop_reason", sa.String(32), nullable=True),
        sa.Column("soc_start", sa.Double, nullable=True),
        sa.Column("soc_end", sa.Double, nullable=True),
        sa.Column("requested_energy_kwh", sa.Double, nullable=True),
        stamp("departure_at"),
        sa.Column("capacity_kwh", sa.Double, nullable=True),
        sa.Column("max_charge_kw", sa.Double, nullable=True),
        sa.Column("max_discharge_kw", sa.Double, nullable=True),
        sa.Column("import_start_wh", sa.Double, nullable=True),
        sa.Column("import_wh", sa.Double, nullable=True),
        sa.Column("export_start_wh", sa.Double, nullable=True),
        sa.Column("export_wh", sa.Double, nullable=True),
        sa.Column("energy_charged_kwh", sa.Double, nullable=False),
        sa.Column("energy_discharged_kwh", sa.Double, nullable=False),
        sa.Column("last_seq_no", sa.Integer, nullable=True),
        stamp("updated_at"),
    )
    op.create_index("ix_transactions_charge_point_id", "transactions", ["charge_point_id"])
    op.create_table(
        "transaction_events",
        sa.Column("transaction_id", sa.String(64), primary_key=True),
        sa.Column("seq_no", sa.Integer, primary_key=True),
        sa.Column("charge_point_id", sa.String(64), nullable=False),
        sa.Column("event_type", sa.String(16), nullable=False),
        sa.Column("trigger_reason", sa.String(32), nullable=True),
        stamp("timestamp", nullable=False),
        sa.Column("offline", sa.Boolean, nullable=False),
    )
    op.create_table(
        "meter_values",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("transaction_id", sa.String(64), nullable=False),
        sa.Column("charge_point_id", sa.String(64), nullable=False),
        stamp("measured_at", nullable=False),
        sa.Column("energy_import_wh", sa.Double, nullable=True),
        sa.Column("energy_export_wh", sa.Double, nullable=True),
        sa.Column("power_kw", sa.Double, nullable=True),
        sa.Column("soc_pct", sa.Double, nullable=True),
        sa.UniqueConstraint("transaction_id", "measured_at", name="uq_meter_values_transaction_time"),
    )
    op.create_index("ix_meter_values_transaction_id", "meter_values", ["transaction_id"])
    op.create_table(
        "charging_profiles",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("epoch", sa.String(64), nullable=False),
        sa.Column("step", sa.Integer, nullable=False),
        sa.Column("charge_point_id", sa.String(64), nullable=False),
        sa.Column("transaction_id", sa.String(64), nullable=False),
        sa.Column("limit_kw", sa.Double, nullable=False),
        sa.Column("status", sa.String(32), nullable=False),
        stamp("sent_at", nullable=False),
    )
    op.create_index("ix_charging_profiles_transaction_id", "charging_profiles", ["transaction_id"])


def downgrade() -> None:
    """Drop them."""
    for table in ("charging_profiles", "meter_values", "transaction_events", "transactions", "charge_points"):
        op.drop_table(table)
