"""Datasets: named, immutable train/test splits of demonstrations (by whole trajectory)."""

from __future__ import annotations

import hashlib
from collections.abc import Iterable

from sqlalchemy import select
from sqlalchemy.orm import Session

from backend.core.errors import Conflict
from backend.store.audit import add_audited
from backend.store.demonstrations import DemonstrationFilter
from backend.tables import Dataset, DatasetMember, Demonstration


def split_ids(ids: Iterable[int], *, test_fraction: float, seed: int) -> dict[int, str]:
    """Deterministic train/test split by whole trajectory: ``{id: "train" | "test"}``.

    Ids are ordered by SHA-256 of ``"<seed>:<id>"`` and the first ``round(n * fraction)`` go
    to test (at least one when the fraction is positive and there are two or more), so the
    split depends only on the ids, the fraction and the seed.
    """
    ordered = sorted(set(ids), key=lambda i: hashlib.sha256(f"{seed}:{i}".encode()).digest())
    n_test = int(round(len(ordered) * test_fraction))
    if test_fraction > 0 and len(ordered) >= 2:
        n_test = min(max(n_test, 1), len(ordered) - 1)
    test = set(ordered[:n_test])
    return {i: ("test" if i in test else "train") for i in ordered}


def create_dataset(
    session: Session,
    *,
    name: str,
    selection: DemonstrationFilter,
    test_fraction: float,
    split_seed: int,
    description: str = "",
    created_by: int | None = None,
    both_splits: bool = False,
) -> Dataset:
    """A named, immutable dataset of the demonstrations matching ``selection``, split.

    ``both_splits`` refuses a split that leaves train or test empty (``409 empty_split``):
    training jobs need both, and an immutable dataset cannot be fixed later.
    """
    if session.scalar(select(Dataset.id).where(Dataset.name == name)) is not None:
        raise Conflict(f"A dataset named {name!r} exists already; datasets are immutable.")
    ids = list(session.scalars(selection.apply(select(Demonstration.id))))
    if not ids:
        raise Conflict(
            "No demonstrations match these filters yet; relax them.", code="empty_dataset"
        )
    split = split_ids(ids, test_fraction=test_fraction, seed=split_seed)
    filters = {
        "variants": list(selection.variants),
        "contractor_ids": list(selection.contractor_ids),
        "safe_only": selection.safe_only,
        "include_incomplete": selection.include_incomplete,
        "min_length": selection.min_length,
        "min_apples": selection.min_apples,
        "ids": list(selection.ids),
    }
    n_test = sum(1 for s in split.values() if s == "test")
    if both_splits and (n_test == 0 or n_test == len(split)):
        raise Conflict(
            f"These filters give {len(split) - n_test} train and {n_test} test "
            f"demonstrations (test fraction {test_fraction:g}); both splits need at least one. "
            "Record more demonstrations, relax the filters, or raise the test fraction above 0.",
            code="empty_split",
            details={"n_match": len(split), "n_train": len(split) - n_test, "n_test": n_test},
        )
    dataset = Dataset(
        name=name,
        description=description,
        filters=filters,
        test_fraction=test_fraction,
        split_seed=split_seed,
        n_train=len(split) - n_test,
        n_test=n_test,
        created_by=created_by,
    )
    add_audited(
        session,
        dataset,
        actor_id=created_by,
        action="dataset.create",
        target="dataset",
        details={"name": name, "filters": filters, "n_train": dataset.n_train, "n_test": n_test},
    )
    session.add_all(
        DatasetMember(dataset_id=dataset.id, demonstration_id=i, split=s) for i, s in split.items()
    )
    session.flush()
    return dataset
