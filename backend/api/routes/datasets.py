"""Datasets: named, immutable selections of demonstrations with a stored train/test split."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, status
from fastapi.responses import Response
from pydantic import Field
from sqlalchemy import select

from backend.api.deps import (
    Pagination,
    Principal,
    SessionDep,
    StoreDep,
    get_or_404,
    paginate,
    require,
)
from backend.api.files import binary_response, immutable_file
from backend.api.schemas import Body, DbId, IdPath, Out, Page, UtcDatetime
from backend.core.permissions import Permission
from backend.exports import dataset_path
from backend.store.datasets import create_dataset
from backend.store.demonstrations import DemonstrationFilter
from backend.tables import Dataset, DatasetMember, Demonstration

router = APIRouter(prefix="/datasets", tags=["datasets"])
Reader = Depends(require(Permission.datasets_read))


class DatasetFilters(Body):
    """Which demonstrations go in (all conditions hold)."""

    variants: list[str] = Field(default_factory=list, max_length=20)
    contractor_ids: list[DbId] = Field(default_factory=list, max_length=1000)
    safe_only: bool = Field(False, description="Only episodes without a violation.")
    include_incomplete: bool = Field(False, description="Also episodes cut short.")
    min_length: int | None = Field(None, ge=0, le=100_000)
    min_apples: int | None = Field(None, ge=0, le=100)
    demonstration_ids: list[DbId] = Field(
        default_factory=list, max_length=100_000, description="Only these (empty: any)."
    )


class DatasetCreate(Body):
    """A new dataset: a unique name, the filters, and the split."""

    name: str = Field(min_length=1, max_length=128, pattern=r"^[\w .:+-]+$")
    description: str = Field("", max_length=10_000)
    filters: DatasetFilters = Field(default_factory=DatasetFilters)
    test_fraction: float = Field(0.1, ge=0, lt=1)
    split_seed: int = Field(0, ge=0, le=2**31 - 1)


class DatasetOut(Out):
    """A dataset."""

    id: int
    name: str
    description: str
    filters: dict[str, Any]
    test_fraction: float
    split_seed: int
    n_train: int
    n_test: int
    created_by: int | None
    created_at: UtcDatetime


class MemberOut(Out):
    """One demonstration of a dataset and its side of the split."""

    demonstration_id: int
    split: str


@router.get("", response_model=Page[DatasetOut], dependencies=[Reader])
def list_datasets(session: SessionDep, page: Pagination) -> Page[DatasetOut]:
    """List datasets, newest first."""
    query = select(Dataset).order_by(Dataset.id.desc())
    return Page(**paginate(session, query, page, DatasetOut.model_validate))


@router.post("", response_model=DatasetOut, status_code=status.HTTP_201_CREATED)
def add_dataset(
    body: DatasetCreate,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.datasets_write))],
) -> DatasetOut:
    """Create a dataset from filters (both splits non-empty); it never changes afterwards."""
    f = body.filters
    selection = DemonstrationFilter(
        variants=tuple(f.variants),
        contractor_ids=tuple(f.contractor_ids),
        safe_only=f.safe_only,
        include_incomplete=f.include_incomplete,
        min_length=f.min_length,
        min_apples=f.min_apples,
        ids=tuple(f.demonstration_ids),
    )
    dataset = create_dataset(
        session,
        name=body.name,
        selection=selection,
        test_fraction=body.test_fraction,
        split_seed=body.split_seed,
        description=body.description,
        created_by=who.user_id,
        both_splits=True,
    )
    session.commit()
    return DatasetOut.model_validate(dataset)


def _get(session: SessionDep, dataset_id: IdPath) -> Dataset:
    dataset = get_or_404(session, Dataset, dataset_id, "dataset")
    return dataset


@router.get("/{dataset_id}", response_model=DatasetOut, dependencies=[Reader])
def read_dataset(dataset_id: IdPath, session: SessionDep) -> DatasetOut:
    """One dataset."""
    return DatasetOut.model_validate(_get(session, dataset_id))


@router.get("/{dataset_id}/members", response_model=Page[MemberOut], dependencies=[Reader])
def list_members(
    dataset_id: IdPath,
    session: SessionDep,
    page: Pagination,
    split: Annotated[Literal["train", "test"] | None, Query()] = None,
) -> Page[MemberOut]:
    """The demonstrations of a dataset with their split."""
    _get(session, dataset_id)
    query = select(DatasetMember).where(DatasetMember.dataset_id == dataset_id)
    if split is not None:
        query = query.where(DatasetMember.split == split)
    query = query.order_by(DatasetMember.demonstration_id)
    return Page(**paginate(session, query, page, MemberOut.model_validate))


@router.get(
    "/{dataset_id}/export",
    response_class=Response,
    responses=binary_response("application/zip", "Dataset bundle (see docs/api.md)"),
    dependencies=[Depends(require(Permission.datasets_read, Permission.demonstrations_read))],
)
def export_dataset(
    dataset_id: IdPath, request: Request, session: SessionDep, store: StoreDep
) -> Response:
    """Download a dataset as a zip of trajectory npz files (lossless frames) and a manifest."""
    dataset = _get(session, dataset_id)
    members = session.execute(
        select(Demonstration, DatasetMember.split)
        .join(DatasetMember, DatasetMember.demonstration_id == Demonstration.id)
        .where(DatasetMember.dataset_id == dataset_id)
        .order_by(Demonstration.id)
    ).all()
    path = dataset_path(store, dataset, [(d, s) for d, s in members])
    return immutable_file(
        request,
        path,
        etag=path.name,
        media_type="application/zip",
        filename=f"dataset-{dataset.id}.zip",
    )
