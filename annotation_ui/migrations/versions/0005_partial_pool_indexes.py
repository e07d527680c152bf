"""The open-slot order and the lapsing leases as partial indexes (``WHERE status = ...``).

``ix_assignments_open_order`` (kind, status, slot, item_id) held an entry for every
slot, open or not, so each answer's two status changes wrote two entries into it
that no claim would read. ``ix_assignments_open`` holds the open slots alone and
``ix_assignments_lapsing`` the leased ones by expiry (the claim of a lease that ran
out, and the counts of what is left). A query uses them only where it says the
status as a literal; the statements in ``annotation_ui.allocation`` do.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-14 02:15:00
"""
import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    is_open, is_leased = sa.text("status = 'open'"), sa.text("status = 'leased'")
    op.create_index("ix_assignments_open", "assignments", ["kind", "slot", "item_id"],
                    postgresql_where=is_open, sqlite_where=is_open)
    op.create_index("ix_assignments_lapsing", "assignments", ["kind", "lease_expires_at"],
                    postgresql_where=is_leased, sqlite_where=is_leased)
    op.drop_index("ix_assignments_open_order", table_name="assignments")


def downgrade() -> None:
    op.create_index("ix_assignments_open_order", "assignments", ["kind", "status", "slot", "item_id"])
    op.drop_index("ix_assignments_lapsing", table_name="assignments")
    op.drop_index("ix_assignments_open", table_name="assignments")
