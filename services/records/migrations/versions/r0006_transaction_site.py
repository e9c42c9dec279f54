"""The site a transaction's station belongs to (the CSMS's site; ``GET /sessions?site=``). Rows of earlier
revisions have none.

Revision ID: 0006
Revises: 0005
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Add the column and its index."""
    op.add_column("transactions", sa.Column("site", sa.String(64), nullable=True))
    op.create_index("ix_transactions_site", "transactions", ["site"])


def downgrade() -> None:
    """Drop them."""
    op.drop_index("ix_transactions_site", table_name="transactions")
    with op.batch_alter_table("transactions") as batch:
        batch.drop_column("site")
