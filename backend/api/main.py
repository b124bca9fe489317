"""All API routers, mounted under their prefixes."""

from fastapi import APIRouter, Depends

from backend.api.request_checks import json_body, strict_query
from backend.api.routes import (
    artifacts,
    audit,
    auth,
    clips,
    dashboard,
    datasets,
    demonstrations,
    evaluations,
    health,
    jobs,
    me,
    models,
    probe,
    rounds,
    sketch_queue,
    sketches,
    teleop,
    tokens,
    users,
    welfare,
)
from backend.api.schemas import ERROR_RESPONSES

api_router = APIRouter()
api_router.include_router(health.router)

# The research and people-facing API; every route documents the one error shape.
v1 = APIRouter(
    prefix="/api/v1",
    responses=ERROR_RESPONSES,
    dependencies=[Depends(strict_query), Depends(json_body)],
)
# The hot paths first: FastAPI matches routes in order.
v1.include_router(clips.router)
v1.include_router(sketches.submission)
for module in (
    sketch_queue,
    auth,
    me,
    users,
    tokens,
    audit,
    artifacts,
    demonstrations,
    datasets,
    models,
    rounds,
    sketches,
    evaluations,
    jobs,
    dashboard,
    welfare,
):
    v1.include_router(module.router)
api_router.include_router(v1)
# WebSockets live outside /api/v1 (see backend.api.routes.teleop).
api_router.include_router(teleop.router)
api_router.include_router(probe.router)
