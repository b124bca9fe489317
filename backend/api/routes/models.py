"""The model registry: list, inspect, download checkpoints with their configs."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response
from sqlalchemy import select

from backend.api.deps import Pagination, SessionDep, StoreDep, get_or_404, paginate, require
from backend.api.files import binary_response, immutable_file
from backend.api.schemas import IdPath, IdQuery, Out, Page, UtcDatetime
from backend.core.errors import NotFound
from backend.core.permissions import Permission
from backend.exports import checkpoint_path
from backend.tables import TrainedModel

router = APIRouter(
    prefix="/models", tags=["models"], dependencies=[Depends(require(Permission.models_read))]
)


class ModelOut(Out):
    """A registered model."""

    id: int
    name: str
    kind: str
    preset: str
    checkpoint_artifact: str
    config: dict[str, Any]
    metrics: dict[str, Any]
    source_dataset_id: int | None
    source_sketches: dict[str, Any] | None
    job_id: int | None
    created_by: int | None
    created_at: UtcDatetime


@router.get("", response_model=Page[ModelOut])
def list_models(
    session: SessionDep,
    page: Pagination,
    kind: Annotated[str | None, Query(max_length=32, description="e.g. dynamics, reward")] = None,
    source_dataset_id: IdQuery = None,
) -> Page[ModelOut]:
    """List models, newest first."""
    query = select(TrainedModel)
    if kind is not None:
        query = query.where(TrainedModel.kind == kind)
    if source_dataset_id is not None:
        query = query.where(TrainedModel.source_dataset_id == source_dataset_id)
    query = query.order_by(TrainedModel.id.desc())
    return Page(**paginate(session, query, page, ModelOut.model_validate))


def _get(session: SessionDep, model_id: IdPath) -> TrainedModel:
    model = get_or_404(session, TrainedModel, model_id, "model")
    return model


@router.get("/{model_id}", response_model=ModelOut)
def read_model(model_id: IdPath, session: SessionDep) -> ModelOut:
    """One model."""
    return ModelOut.model_validate(_get(session, model_id))


@router.get(
    "/{model_id}/checkpoint",
    response_class=Response,
    responses=binary_response("application/zip", "model.json and checkpoint/ files"),
)
def download_checkpoint(
    model_id: IdPath, request: Request, session: SessionDep, store: StoreDep
) -> Response:
    """Download a model's checkpoint folder and its config as a zip."""
    model = _get(session, model_id)
    if not store.exists(model.checkpoint_artifact):
        raise NotFound(f"Model {model_id}'s checkpoint is missing from the artifact store.")
    path = checkpoint_path(store, model)
    return immutable_file(
        request,
        path,
        etag=path.name,
        media_type="application/zip",
        filename=f"model-{model.id}.zip",
    )
