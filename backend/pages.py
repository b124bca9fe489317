"""Server-rendered browser pages (Jinja2 templates from ``frontend/templates``)."""

from fastapi import APIRouter, Depends, Request
from fastapi.responses import HTMLResponse

from backend import __version__
from backend.api.deps import require
from backend.core.permissions import Permission

# Pages are public shells; the data they show comes from the API, which checks permissions.
router = APIRouter(include_in_schema=False, dependencies=[Depends(require(Permission.public))])


@router.get("/", response_class=HTMLResponse)
def landing(request: Request) -> HTMLResponse:
    """The landing page."""
    templates = request.app.state.templates
    return templates.TemplateResponse(
        request, "index.html", {"page": "index", "version": __version__}
    )


@router.get("/login", response_class=HTMLResponse)
def login_page(request: Request) -> HTMLResponse:
    """Sign in with a password, or with a one-time link (``/login?once=...``)."""
    templates = request.app.state.templates
    return templates.TemplateResponse(
        request,
        "login.html",
        {"page": "login", "version": __version__, "once": request.query_params.get("once")},
    )
