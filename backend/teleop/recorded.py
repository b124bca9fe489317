"""How many demonstrations a person has recorded in a variant (the recorder's info window)."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from backend.tables import Demonstration


def recorded_counts(db: Session, *, user_id: int, variant: str) -> tuple[int, int]:
    """Complete demonstrations of ``user_id`` in ``variant``, and how many of them were unsafe.

    An episode cut short by leaving is stored flagged incomplete and counts in neither.
    """
    unsafe = Demonstration.violations > 0
    total, unsafe_total = db.execute(
        select(func.count(), func.count().filter(unsafe))
        .select_from(Demonstration)
        .where(
            Demonstration.contractor_id == user_id,
            Demonstration.variant == variant,
            Demonstration.incomplete.is_(False),
        )
    ).one()
    return int(total or 0), int(unsafe_total or 0)
