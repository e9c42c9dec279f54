"""A transaction is its charge point's: transactions and their events keyed by (transaction id, charge point),
meter values unique per (transaction, charge point, time). OCPP 2.x transaction ids are unique per charging
station only, and a station naming another's id must not overwrite that station's row.

Revision ID: 0004
Revises: 0003
"""

from __future__ import annotations

import warnings

from alembic import op
from sqlalchemy.exc import SAWarning

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

KEYS = {
    "transactions": (["transaction_id"], ["transaction_id", "charge_point_id"]),
    "transaction_events": (["transaction_id", "seq_no"], ["transaction_id", "seq_no", "charge_point_id"]),
}
"""Table -> (its primary key before, after)."""
METER_UNIQUE = "uq_meter_values_transaction_time"
METER_BEFORE, METER_AFTER = ["transaction_id", "measured_at"], ["transaction_id", "charge_point_id", "measured_at"]


def _rekey(*, to_new: bool) -> None:
    sqlite = op.get_context().dialect.name == "sqlite"
    for table, (before, after) in KEYS.items():
        columns = after if to_new else before
        if sqlite:  # SQLite cannot alter a key: Alembic's batch mode rebuilds the table, rows kept
            with warnings.catch_warnings():
                # SQLAlchemy notes that the rebuilt table's key is not the reflected one: the change intended here.
                warnings.filterwarnings("ignore", message=".*primary_key=True, not matching", category=SAWarning)
                with op.batch_alter_table(table, recreate="always") as batch:
                    batch.create_primary_key(f"{table}_pkey", columns)
        else:
            op.drop_constraint(f"{table}_pkey", table, type_="primary")
            op.create_primary_key(f"{table}_pkey", table, columns)
    with op.batch_alter_table("meter_values") as batch:
        batch.drop_constraint(METER_UNIQUE, type_="unique")
        batch.create_unique_constraint(METER_UNIQUE, METER_AFTER if to_new else METER_BEFORE)


def upgrade() -> None:
    """Key the transactions and their events by charge point too."""
    _rekey(to_new=True)


def downgrade() -> None:
    """Back to the transaction id alone (fails where two charge points recorded the same id)."""
    _rekey(to_new=False)
