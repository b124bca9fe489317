"""teleop journals: episodes in progress kept outside the host that records them

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-20 23:37:20

Issue 28: a host that died outright lost its teleop episodes in progress (the web process
kept their journal in memory). Each web process now writes it to this table every second
(backend/teleop/keeper.py); any server stores a stale one's episode flagged incomplete.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "teleop_journals",
        sa.Column("episode_key", sa.String(length=64), nullable=False),
        sa.Column("server_id", sa.String(length=32), nullable=False),
        sa.Column("user_id", sa.Integer(), nullable=False),
        sa.Column("variant", sa.String(length=64), nullable=False),
        sa.Column("episode", sa.Integer(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("controller_seed", sa.BigInteger(), nullable=False),
        sa.Column("steps", sa.Integer(), nullable=False),
        sa.Column("keys", sa.LargeBinary(), nullable=False),
        sa.Column("seqs", sa.LargeBinary(), nullable=False),
        sa.Column("apples", sa.Integer(), nullable=False),
        sa.Column("violations", sa.Integer(), nullable=False),
        sa.Column("started_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("outcome", sa.String(length=16), nullable=True),
        sa.Column("demonstration_id", sa.Integer(), nullable=True),
        sa.Column("error", sa.String(length=500), nullable=True),
        sa.ForeignKeyConstraint(
            ["demonstration_id"],
            ["demonstrations.id"],
            name=op.f("fk_teleop_journals_demonstration_id_demonstrations"),
            ondelete="SET NULL",
        ),
        sa.ForeignKeyConstraint(
            ["user_id"],
            ["users.id"],
            name=op.f("fk_teleop_journals_user_id_users"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("episode_key", name=op.f("pk_teleop_journals")),
    )
    with op.batch_alter_table("teleop_journals", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_teleop_journals_server_id"), ["server_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_teleop_journals_updated_at"), ["updated_at"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_teleop_journals_user_id"), ["user_id"], unique=False)


def downgrade() -> None:
    with op.batch_alter_table("teleop_journals", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_teleop_journals_user_id"))
        batch_op.drop_index(batch_op.f("ix_teleop_journals_updated_at"))
        batch_op.drop_index(batch_op.f("ix_teleop_journals_server_id"))

    op.drop_table("teleop_journals")
