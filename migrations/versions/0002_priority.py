"""Sweep priority: sweeps.priority, and runs.priority (a copy of its sweep's), which the queue
claims by, higher first, then the oldest. Existing rows get 0, the order they were claimed in.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-22 14:50:00
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("sweeps", sa.Column("priority", sa.Integer(), server_default="0", nullable=False))
    op.add_column("runs", sa.Column("priority", sa.Integer(), server_default="0", nullable=False))


def downgrade() -> None:
    # SQLite drops a column by copying its table (batch mode)
    with op.batch_alter_table("runs") as batch:
        batch.drop_column("priority")
    with op.batch_alter_table("sweeps") as batch:
        batch.drop_column("priority")
