"""The compliance ledger of the DSO's OpenADR 3 limits: per site and decided step, the limit in force, the
setpoints before and after it, the measured import and how long a new limit took to reach the setpoints.

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Create the table and its index by time."""
    op.create_table(
        "dso_limits",
        sa.Column("site", sa.String(64), primary_key=True),
        sa.Column("epoch", sa.String(64), primary_key=True),
        sa.Column("step", sa.Integer, primary_key=True),
        sa.Column("time", sa.DateTime(timezone=True), nullable=False),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("event_id", sa.String(64), nullable=True),
        sa.Column("event_modified_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("import_limit_kw", sa.Double, nullable=True),
        sa.Column("export_limit_kw", sa.Double, nullable=True),
        sa.Column("import_limit_before_kw", sa.Double, nullable=True),
        sa.Column("policy_kw", sa.Double, nullable=False),
        sa.Column("setpoints_kw", sa.Double, nullable=False),
        sa.Column("measured_kw", sa.Double, nullable=True),
        sa.Column("reach_s", sa.Double, nullable=True),
    )
    op.create_index("ix_dso_limits_time", "dso_limits", ["time"])


def downgrade() -> None:
    """Drop them."""
    op.drop_index("ix_dso_limits_time", table_name="dso_limits")
    op.drop_table("dso_limits")
