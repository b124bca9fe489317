"""Liveness and readiness."""

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel, Field
from sqlalchemy import text

from backend import __version__
from backend.api.deps import require
from backend.core.permissions import Permission

router = APIRouter(tags=["health"])


class Health(BaseModel):
    """The service is up and its database answers."""

    status: str
    version: str
    database: str
    code_current: bool = Field(
        description="False when the service's Python code on disk changed after this server "
        "started: the job workers restart themselves then, this server needs a restart to "
        "validate job launches with the new code."
    )


@router.get("/healthz", response_model=Health, dependencies=[Depends(require(Permission.public))])
def healthz(request: Request) -> Health:
    """Report that the server runs and the database answers a query."""
    engine = request.app.state.engine
    with engine.connect() as conn:
        conn.execute(text("SELECT 1"))
    return Health(
        status="ok",
        version=__version__,
        database=engine.dialect.name,
        code_current=not request.app.state.code_watch.changed(),
    )
