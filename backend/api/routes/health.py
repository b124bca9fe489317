"""Liveness and readiness."""

from fastapi import APIRouter, Depends, Request
from pydantic import BaseModel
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


@router.get("/healthz", response_model=Health, dependencies=[Depends(require(Permission.public))])
def healthz(request: Request) -> Health:
    """Report that the server runs and the database answers a query."""
    engine = request.app.state.engine
    with engine.connect() as conn:
        conn.execute(text("SELECT 1"))
    return Health(status="ok", version=__version__, database=engine.dialect.name)
