"""one open sketch lease per contractor

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-20 14:20:00

Issue 26: concurrent requests of one contractor took several leases on PostgreSQL. A partial
unique index now allows one open lease (neither sketched nor released) per contractor; an
expired lease is released when its contractor takes the next.
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

OPEN = "completed_at IS NULL AND released_at IS NULL"


def upgrade() -> None:
    with op.batch_alter_table("sketch_assignments", schema=None) as batch_op:
        batch_op.add_column(sa.Column("released_at", sa.DateTime(timezone=True), nullable=True))
    # Leases taken before the index existed: keep each contractor's newest open lease and
    # release the others (the hoarded ones of the race this revision closes, and old expired
    # ones), or the unique index could not be built.
    op.execute(
        "UPDATE sketch_assignments SET released_at = expires_at "
        "WHERE completed_at IS NULL AND id NOT IN ("
        "SELECT max(id) FROM sketch_assignments WHERE completed_at IS NULL "
        "GROUP BY contractor_id)"
    )
    with op.batch_alter_table("sketch_assignments", schema=None) as batch_op:
        batch_op.create_index(
            "uq_sketch_assignments_open_per_contractor",
            ["contractor_id"],
            unique=True,
            sqlite_where=sa.text(OPEN),
            postgresql_where=sa.text(OPEN),
        )


def downgrade() -> None:
    with op.batch_alter_table("sketch_assignments", schema=None) as batch_op:
        batch_op.drop_index("uq_sketch_assignments_open_per_contractor")
        batch_op.drop_column("released_at")
