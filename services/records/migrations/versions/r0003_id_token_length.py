"""An idToken as long as OCPP 2.1 allows (IdTokenType.idToken: 255 characters; 2.0.1: 36, 1.6: 20): the column
was 64, so PostgreSQL refused a longer one and with it the whole transaction's row.

Revision ID: 0003
Revises: 0002
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Widen transactions.id_token to 255 (SQLite: the table rebuilt by Alembic's batch mode, rows kept)."""
    with op.batch_alter_table("transactions") as batch:
        batch.alter_column("id_token", existing_type=sa.String(64), type_=sa.String(255), existing_nullable=True)


def downgrade() -> None:
    """Back to 64 (a longer idToken then stored makes this fail on PostgreSQL rather than cut it)."""
    with op.batch_alter_table("transactions") as batch:
        batch.alter_column("id_token", existing_type=sa.String(255), type_=sa.String(64), existing_nullable=True)
