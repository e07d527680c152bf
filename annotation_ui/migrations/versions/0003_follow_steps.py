"""The follow task: one row per server-checked step of a worker following an instruction.

Follow items and their assignments live in the existing tables (kind ``follow``;
an assignment with status ``excluded`` keeps a description's author off it), so
only the step log is new.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13 19:00:00
"""
import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "follow_steps",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("assignment_id", sa.String(length=32), nullable=False),
        sa.Column("lease_no", sa.Integer(), nullable=False),
        sa.Column("worker_id", sa.String(length=200), nullable=False),
        sa.Column("n", sa.Integer(), nullable=False),
        sa.Column("action", sa.Integer(), nullable=False),
        sa.Column("from_node", sa.Integer(), nullable=False),
        sa.Column("to_node", sa.Integer(), nullable=False),
        sa.Column("heading_before", sa.Double(), nullable=False),
        sa.Column("heading_after", sa.Double(), nullable=False),
        sa.Column("length_m", sa.Double(), nullable=False),
        sa.Column("server_at", sa.DateTime(), nullable=False),
        sa.Column("t_s", sa.Double(), nullable=False),
        sa.Column("client_ts_ms", sa.BigInteger(), nullable=True),
        sa.ForeignKeyConstraint(["assignment_id"], ["assignments.id"], ondelete="CASCADE"),
        sa.ForeignKeyConstraint(["worker_id"], ["workers.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("assignment_id", "lease_no", "n", name="uq_follow_steps_assignment_lease_n"),
    )
    with op.batch_alter_table("follow_steps", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_follow_steps_worker_id"), ["worker_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("follow_steps", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_follow_steps_worker_id"))
    op.drop_table("follow_steps")
