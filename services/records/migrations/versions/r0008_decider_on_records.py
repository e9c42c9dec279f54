"""The deciding agent's lease epoch on the rows it writes about its own decisions (decisions and the DSO-limit
ledger): a woken stale decider's rows no longer overwrite those of the agent that took its site over
(`services.records.schema.FENCED`). Rows written before carry 0, below every lease.

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

TABLES = ("decisions", "dso_limits")


def upgrade() -> None:
    """Add the column, 0 on the rows there."""
    for table in TABLES:
        with op.batch_alter_table(table) as batch:
            batch.add_column(sa.Column("decider", sa.Integer, nullable=False, server_default="0"))


def downgrade() -> None:
    """Drop it."""
    for table in TABLES:
        with op.batch_alter_table(table) as batch:
            batch.drop_column("decider")
