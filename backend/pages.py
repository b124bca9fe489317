"""Server-rendered browser pages (Jinja2 templates from ``frontend/templates``)."""

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse

from backend import __version__

router = APIRouter(include_in_schema=False)


@router.get("/", response_class=HTMLResponse)
def landing(request: Request) -> HTMLResponse:
    """The landing page."""
    templates = request.app.state.templates
    return templates.TemplateResponse(
        request, "index.html", {"page": "index", "version": __version__}
    )
