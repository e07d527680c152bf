"""The worker's assignments indexed by (worker, status, kind, leased_at), for "does this worker still hold a lease?".

That question is asked on every ranking answer. It used to be answered through
the open-slot order index (kind, status), which on PostgreSQL holds an entry for
every lease handed out since the last vacuum (an update leaves the old entry
behind): thousands of entries to find one live row. This index replaces the
plain ``worker_id`` one (its prefix serves the same lookups); a scan of one
worker's leases from the newest end meets the live ones first.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-13 23:55:00
"""
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_index("ix_assignments_worker_status", "assignments", ["worker_id", "status", "kind", "leased_at"])
    op.drop_index("ix_assignments_worker_id", table_name="assignments")


def downgrade() -> None:
    op.create_index("ix_assignments_worker_id", "assignments", ["worker_id"])
    op.drop_index("ix_assignments_worker_status", table_name="assignments")
