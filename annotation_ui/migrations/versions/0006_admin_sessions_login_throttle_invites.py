"""Server-side state for the admin sign-in, the login throttle, and self-hosted invites.

- ``admin_accounts``: one row per admin account with its session *generation*.
  Every admin session cookie carries the generation it was issued under; sign-out
  (and a password change) moves the generation on, so every copy of an older
  cookie stops working at once, in every app process.
- ``login_throttle``: failed sign-ins per account and per client address, shared
  by all gunicorn workers; each failure past the free ones doubles the wait.
- ``invites``: every invite link issued (its id travels signed in the token), so a
  single invite can be revoked and every invite has an expiry.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17 06:00:00
"""
import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "admin_accounts",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("generation", sa.Integer(), nullable=False),
        sa.Column("password_fingerprint", sa.String(length=64), nullable=True),
        sa.Column("changed_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("name"),
    )
    op.create_table(
        "login_throttle",
        sa.Column("key", sa.String(length=200), nullable=False),
        sa.Column("failures", sa.Integer(), nullable=False),
        sa.Column("last_failure_at", sa.DateTime(), nullable=False),
        sa.Column("next_allowed_at", sa.DateTime(), nullable=False),
        sa.PrimaryKeyConstraint("key"),
    )
    op.create_table(
        "invites",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("worker_id", sa.String(length=180), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.Column("expires_at", sa.DateTime(), nullable=True),
        sa.Column("revoked_at", sa.DateTime(), nullable=True),
        sa.Column("note", sa.Text(), nullable=True),
        sa.PrimaryKeyConstraint("id"),
    )
    op.create_index("ix_invites_worker_id", "invites", ["worker_id"])


def downgrade() -> None:
    op.drop_index("ix_invites_worker_id", table_name="invites")
    op.drop_table("invites")
    op.drop_table("login_throttle")
    op.drop_table("admin_accounts")
