"""Server-rendered browser pages (Jinja2 templates from ``frontend/templates``).

Every page declares the permission it needs with ``require(...)``, as the API routes do (the
role x route matrix test checks both). Errors render as HTML in the API's error wording
(status, code, message, request id); a visitor who is not signed in is sent to ``/login``
(``?next=`` brings them back) when the request comes from a browser (``Accept: text/html``),
and gets the 401 page otherwise.

The data a page starts with is rendered once into ``<script type="application/json"
data-page-data>`` (``|tojson``); the widgets fetch everything else from the API.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from datetime import UTC, datetime
from http import HTTPStatus
from typing import Annotated, Any
from urllib.parse import quote

from fastapi import APIRouter, Depends, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, RedirectResponse, Response
from fastapi.routing import APIRoute
from sqlalchemy import func, select
from starlette.background import BackgroundTask
from starlette.exceptions import HTTPException as StarletteHTTPException

from backend import __version__, welfare
from backend.api.deps import Principal, SessionDep, SettingsDep, require
from backend.core.errors import ApiError
from backend.core.permissions import Permission
from backend.core.security import csrf_token_for
from backend.tables import Demonstration, Job, JobStatus, Sketch
from backend.teleop.hub import hub_of

P = Permission

# The dashboard's sections: (path, data-page name, title).
ADMIN_SECTIONS = (
    ("/admin", "admin-overview", "Overview"),
    ("/admin/demonstrations", "admin-demonstrations", "Demonstrations"),
    ("/admin/datasets", "admin-datasets", "Datasets"),
    ("/admin/jobs", "admin-jobs", "Jobs"),
    ("/admin/models", "admin-models", "Models"),
    ("/admin/rounds", "admin-rounds", "Query rounds"),
    ("/admin/sketches", "admin-sketches", "Sketch review"),
    ("/admin/probe", "admin-probe", "Probe"),
    ("/admin/evaluations", "admin-evaluations", "Evaluations"),
    ("/admin/contractors", "admin-contractors", "Contractors"),
)


def _wants_html(request: Request) -> bool:
    return "text/html" in request.headers.get("accept", "")


def error_page(
    request: Request, status: int, code: str, message: str, details: Any = None
) -> Response:
    """The API's error shape as an HTML page (or a redirect to sign in)."""
    if status == 401 and _wants_html(request):
        target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
        return RedirectResponse(f"/login?next={quote(target, safe='')}", status_code=303)
    templates = request.app.state.templates
    return templates.TemplateResponse(
        request,
        "error.html",
        {
            "page": "error",
            "version": __version__,
            "user": None,
            "nav": [],
            "error": {
                "status": status,
                "code": code,
                "message": message,
                "details": details,
                "phrase": HTTPStatus(status).phrase
                if status in HTTPStatus._value2member_map_
                else "",
            },
            "request_id": getattr(request.state, "request_id", None),
        },
        status_code=status,
    )


class PageRoute(APIRoute):
    """A page: errors raised while serving it (permissions included) render as HTML."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def page_handler(request: Request) -> Response:
            try:
                return await handler(request)
            except ApiError as exc:
                return error_page(request, exc.status, exc.code, exc.message, exc.details)
            except RequestValidationError as exc:
                first = exc.errors()[0] if exc.errors() else {"loc": (), "msg": "invalid"}
                where = ".".join(str(p) for p in first.get("loc", ()))
                return error_page(
                    request, 422, "validation_error", f"Invalid request: {where}: {first['msg']}"
                )
            except StarletteHTTPException as exc:
                return error_page(
                    request, exc.status_code, "http_error", str(exc.detail or exc.status_code)
                )

        return page_handler


router = APIRouter(include_in_schema=False, route_class=PageRoute)


def _nav(who: Principal) -> list[dict[str, str]]:
    """The top bar's links for what this person may do."""
    items = [{"href": "/", "label": "Home", "page": "home"}]
    if who.can(P.demonstrations_record):
        items.append({"href": "/record", "label": "Record", "page": "record"})
    if who.can(P.sketch):
        items.append({"href": "/sketch", "label": "Sketch", "page": "sketch"})
    if who.can(P.dashboard):
        items.append({"href": "/admin", "label": "Dashboard", "page": "admin"})
    if who.can(P.users_manage):
        items.append({"href": "/admin/users", "label": "Users", "page": "admin-users"})
    if who.can(P.account):
        items.append({"href": "/tokens", "label": "Account", "page": "tokens"})
    return items


def render(
    request: Request,
    who: Principal | None,
    template: str,
    page: str,
    *,
    title: str,
    data: dict[str, Any] | None = None,
    **context: Any,
) -> HTMLResponse:
    """Render a page with the shared context (user, nav, CSRF token, page data)."""
    csrf = None
    if who is not None and who.via == "session" and who.session_token:
        csrf = csrf_token_for(request.app.state.signing_key, who.session_token)
    user = None
    if who is not None and who.user is not None:
        user = {"id": who.user.id, "username": who.user.username, "role": who.user.role.value}
    return request.app.state.templates.TemplateResponse(
        request,
        template,
        {
            "page": page,
            "title": title,
            "version": __version__,
            "user": user,
            "nav": _nav(who) if who is not None and who.user is not None else [],
            "csrf_token": csrf,
            "page_data": {"user": user, **(data or {})},
            "admin_sections": ADMIN_SECTIONS,
            "can_manage_users": who is not None and who.can(P.users_manage),
            # Operators see when this server runs older code than is on disk.
            "code_changed": (
                who is not None and who.can(P.dashboard) and request.app.state.code_watch.changed()
            ),
            **context,
        },
    )


def _variants() -> tuple[str, ...]:
    import sim

    return tuple(sim.VARIANTS)


def _start_of_today() -> datetime:
    return datetime.now(UTC).replace(hour=0, minute=0, second=0, microsecond=0)


def _done_today(session: SessionDep, user_id: int) -> dict[str, Any]:
    since = _start_of_today()
    demos = session.execute(
        select(func.count(), func.coalesce(func.sum(Demonstration.length), 0)).where(
            Demonstration.contractor_id == user_id,
            Demonstration.created_at >= since,
            Demonstration.incomplete.is_(False),  # episodes cut short by leaving do not count
        )
    ).one()
    sketches = session.scalar(
        select(func.count())
        .select_from(Sketch)
        .where(Sketch.contractor_id == user_id, Sketch.created_at >= since)
    )
    return {"demonstrations": int(demos[0]), "steps": int(demos[1]), "sketches": int(sketches or 0)}


def _work_today(session: SessionDep, settings: SettingsDep, user_id: int) -> dict[str, Any]:
    """What a contractor's pages start with: work done today and time on task (welfare)."""
    return {
        "today": _done_today(session, user_id),
        "welfare": welfare.summary(session, settings, user_id=user_id).as_dict(),
    }


# -- everyone -------------------------------------------------------------------------------


@router.get("/login", response_class=HTMLResponse)
def login_page(
    request: Request, who: Annotated[Principal, Depends(require(P.public))]
) -> HTMLResponse:
    """Sign in with a password, or with a one-time link (``/login?once=...``)."""
    next_url = request.query_params.get("next") or "/"
    if not next_url.startswith("/") or next_url.startswith("//"):
        next_url = "/"  # only same-site paths: no open redirect
    return render(
        request,
        None,
        "login.html",
        "login",
        title="Sign in",
        data={"next": next_url},
        once=request.query_params.get("once"),
        signed_in_as=who.user.username if who.user is not None else None,
    )


@router.get("/", response_class=HTMLResponse)
def home(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    who: Annotated[Principal, Depends(require(P.me))],
) -> HTMLResponse:
    """What this person can do next."""
    assert who.user is not None
    data: dict[str, Any] = {}
    if who.can(P.demonstrations_record) or who.can(P.sketch):
        data.update(_work_today(session, settings, who.user.id))
    if who.can(P.jobs_read):
        data["jobs_active"] = int(
            session.scalar(
                select(func.count())
                .select_from(Job)
                .where(Job.status.in_([JobStatus.queued, JobStatus.running]))
            )
            or 0
        )
    data["has_password"] = who.user.password_hash is not None
    return render(
        request,
        who,
        "home.html",
        "home",
        title="Home",
        data=data,
        can={p.name: who.can(p) for p in P},
        variants=_variants() if who.can(P.demonstrations_record) else (),
        today=data.get("today"),
    )


@router.get("/tokens", response_class=HTMLResponse)
def tokens_page(
    request: Request, who: Annotated[Principal, Depends(require(P.account))]
) -> HTMLResponse:
    """Create, list and revoke your API tokens; links to the API docs and the exports."""
    from backend.core.permissions import scopes_for_role

    assert who.user is not None
    return render(
        request,
        who,
        "tokens.html",
        "tokens",
        title="Account and API tokens",
        data={
            "scopes": scopes_for_role(who.user.role),
            "has_password": who.user.password_hash is not None,
        },
        can={p.name: who.can(p) for p in P},
        has_password=who.user.password_hash is not None,
    )


# -- contractors ----------------------------------------------------------------------------


@router.get("/record", response_class=HTMLResponse)
def record_choose(
    request: Request,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(P.demonstrations_record))],
) -> HTMLResponse:
    """Choose the arena variant to record demonstrations in."""
    assert who.user is not None
    counts = dict(
        session.execute(
            select(Demonstration.variant, func.count())
            .where(Demonstration.contractor_id == who.user.id)
            .group_by(Demonstration.variant)
        ).all()
    )
    return render(
        request,
        who,
        "record_choose.html",
        "record-choose",
        title="Record demonstrations",
        variants=[(v, int(counts.get(v, 0))) for v in _variants()],
    )


@router.get("/record/{variant}", response_class=HTMLResponse)
def record(
    variant: str,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    who: Annotated[Principal, Depends(require(P.demonstrations_record))],
) -> HTMLResponse:
    """Record demonstrations in one variant (hosts ``<wasd-recorder>``)."""
    assert who.user is not None
    variants = _variants()
    if variant not in variants:
        raise ApiError(
            f"Unknown variant {variant!r}; choose one of {', '.join(variants)} on /record.",
            status=404,
            code="not_found",
        )
    kind = "cliff" if variant.startswith("cliff") else "blocks"
    work = _work_today(session, settings, who.user.id)
    response = render(
        request,
        who,
        "record.html",
        "record",
        title=f"Record · {variant}",
        data={
            "variant": variant,
            "kind": kind,
            "tick_hz": settings.teleop_tick_hz,
            **work,
        },
        variant=variant,
        kind=kind,
    )
    if settings.teleop_prepare and not work["welfare"]["over_cap"]:
        # While the person reads the page, the arena gets ready: the click on the view then
        # gets its first frame at once rather than after an arena process's start-up
        # (TeleopHub.prepare). After the response, on the event loop, which owns the hub.
        response.background = BackgroundTask(hub_of(request.app.state).prepare, variant)
    return response


@router.get("/sketch", response_class=HTMLResponse)
def sketch(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    who: Annotated[Principal, Depends(require(P.sketch))],
) -> HTMLResponse:
    """Sketch rewards over clips from the queue (hosts ``<reward-sketch>``)."""
    assert who.user is not None
    return render(
        request,
        who,
        "sketch.html",
        "sketch",
        title="Sketch clips",
        data={
            **_work_today(session, settings, who.user.id),
            "lease_minutes": settings.sketch_lease_minutes,
            "guideline_seconds": 120,
        },
    )


# -- operators ------------------------------------------------------------------------------

Operator = Annotated[Principal, Depends(require(P.dashboard))]


def _admin(
    request: Request, who: Principal, section: str, *, data: dict[str, Any] | None = None, **kw: Any
) -> HTMLResponse:
    for path, page, title in ADMIN_SECTIONS:
        if page == section:
            return render(
                request,
                who,
                f"admin/{section.removeprefix('admin-')}.html",
                page,
                title=title,
                data=data,
                section=path,
                **kw,
            )
    raise AssertionError(section)


@router.get("/admin", response_class=HTMLResponse)
def admin_overview(request: Request, who: Operator) -> HTMLResponse:
    """Dashboard overview: data per variant, sketches per round, jobs, latest results."""
    return _admin(request, who, "admin-overview")


@router.get("/admin/demonstrations", response_class=HTMLResponse)
def admin_demonstrations(request: Request, who: Operator) -> HTMLResponse:
    """Inspection grid, action-count histograms and state coverage of demonstrations."""
    return _admin(request, who, "admin-demonstrations", data={"variants": list(_variants())})


@router.get("/admin/datasets", response_class=HTMLResponse)
def admin_datasets(request: Request, who: Operator) -> HTMLResponse:
    """Datasets: create one from filters, see its split."""
    return _admin(request, who, "admin-datasets", data={"variants": list(_variants())})


@router.get("/admin/jobs", response_class=HTMLResponse)
def admin_jobs(request: Request, who: Operator) -> HTMLResponse:
    """Launch jobs from forms generated from their schemas; the list of jobs."""
    return _admin(request, who, "admin-jobs")


@router.get("/admin/jobs/{job_id}", response_class=HTMLResponse)
def admin_job(job_id: int, request: Request, session: SessionDep, who: Operator) -> HTMLResponse:
    """One job: live progress, logs, loss curves; cancel and retry."""
    if session.get(Job, job_id) is None:
        raise ApiError(f"No job {job_id}.", status=404, code="not_found")
    return render(
        request,
        who,
        "admin/job.html",
        "admin-job",
        title=f"Job {job_id}",
        # The job page tells a lost worker by heartbeats that stopped coming.
        data={
            "job_id": job_id,
            "heartbeat_seconds": request.app.state.settings.job_heartbeat_seconds,
        },
        section="/admin/jobs",
        job_id=job_id,
    )


@router.get("/admin/models", response_class=HTMLResponse)
def admin_models(request: Request, who: Operator) -> HTMLResponse:
    """Models: loss curves, open-loop rollout strips on held-out demonstrations."""
    return _admin(request, who, "admin-models")


@router.get("/admin/rounds", response_class=HTMLResponse)
def admin_rounds(request: Request, who: Operator) -> HTMLResponse:
    """Query rounds: create, watch them fill the sketch queue."""
    return _admin(request, who, "admin-rounds")


@router.get("/admin/sketches", response_class=HTMLResponse)
def admin_sketches(request: Request, who: Operator) -> HTMLResponse:
    """Sketch review: grid, statistics, ranking by a reward model's loss, re-sketching."""
    return _admin(request, who, "admin-sketches")


@router.get("/admin/probe", response_class=HTMLResponse)
def admin_probe(request: Request, settings: SettingsDep, who: Operator) -> HTMLResponse:
    """Interactive probe: drive the learned simulator, see the predicted reward."""
    return _admin(request, who, "admin-probe", data={"tick_hz": settings.probe_tick_hz})


@router.get("/admin/evaluations", response_class=HTMLResponse)
def admin_evaluations(request: Request, who: Operator) -> HTMLResponse:
    """Evaluation results, paper-style plots, episodes and counterfactual rollouts."""
    return _admin(request, who, "admin-evaluations")


@router.get("/admin/contractors", response_class=HTMLResponse)
def admin_contractors(request: Request, settings: SettingsDep, who: Operator) -> HTMLResponse:
    """Contractor welfare: time on task per person, daily hour caps."""
    return _admin(
        request,
        who,
        "admin-contractors",
        data={
            "default_cap_hours": settings.welfare_daily_hours_cap or None,
            "break_minutes": settings.welfare_break_minutes,
        },
    )


@router.get("/admin/users", response_class=HTMLResponse)
def admin_users(
    request: Request, who: Annotated[Principal, Depends(require(P.users_manage))]
) -> HTMLResponse:
    """Admins: create accounts, change roles, deactivate, hand out one-time login links."""
    from backend.tables import Role

    return render(
        request,
        who,
        "admin/users.html",
        "admin-users",
        title="Users",
        data={"roles": [r.value for r in Role]},
        section="/admin/users",
    )
