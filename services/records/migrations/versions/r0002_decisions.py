"""The agent's decisions and the DSO feed steps it used (what the agent learns).

Revision ID: 0002
Revises: 0001
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Create the tables."""
    op.create_table(
        "decisions",
        sa.Column("epoch", sa.String(64), primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True),
        sa.Column("site", sa.String(64), nullable=False),
        sa.Column("time", sa.DateTime(timezone=True), nullable=False),
        sa.Column("mode", sa.String(32), nullable=False),
        sa.Column("policy", sa.String(32), nullable=False),
        sa.Column("decision_ms", sa.Double, nullable=False),
        sa.Column("charge_kw", sa.Double, nullable=False),
        sa.Column("discharge_kw", sa.Double, nullable=False),
        sa.Column("sessions", sa.Integer, nullable=False),
        sa.Column("vm_min_pu_predicted", sa.Double, nullable=True),
        sa.Column("vm_max_pu_predicted", sa.Double, nullable=True),
        sa.Column("vm_min_pu_measured", sa.Double, nullable=True),
        sa.Column("vm_max_pu_measured", sa.Double, nullable=True),
    )
    op.create_table(
        "feed_steps",
        sa.Column("epoch", sa.String(64), primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True),
        sa.Column("time", sa.DateTime(timezone=True), nullable=False),
        sa.Column("feeder", sa.String(32), nullable=False),
        sa.Column("price_charge_eur_mwh", sa.Double, nullable=False),
        sa.Column("price_discharge_eur_mwh", sa.Double, nullable=False),
        sa.Column("load_kw_total", sa.Double, nullable=False),
        sa.Column("load_kvar_total", sa.Double, nullable=False),
        sa.Column("pv_kw_total", sa.Double, nullable=False),
    )
    op.create_index("ix_decisions_time", "decisions", ["time"])


def downgrade() -> None:
    """Drop them."""
    op.drop_index("ix_decisions_time", table_name="decisions")
    op.drop_table("feed_steps")
    op.drop_table("decisions")
