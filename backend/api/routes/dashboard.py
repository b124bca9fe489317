"""Aggregates for the operator dashboard (``/admin``): overview, coverage, model views.

Read-only views need the same read permissions as the data they summarise, so researchers
can use them through the API too; marking a sketch for re-sketching opens new work and
needs ``rounds:write``.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, Request, status
from fastapi.responses import Response
from sqlalchemy import select

from backend import dashboard, episodes, inference
from backend.api.deps import Principal, SessionDep, SettingsDep, StoreDep, get_or_404, require
from backend.api.files import binary_response, immutable_file
from backend.api.routes.demonstrations import Filter
from backend.api.schemas import MAX_ID, IdListQuery, IdPath, Out
from backend.core.errors import ApiError, NotFound
from backend.core.permissions import Permission
from backend.store.clips import ClipSpec, publish_clips
from backend.tables import Clip, Demonstration, Evaluation, Sketch, TrainedModel

router = APIRouter(prefix="/dashboard", tags=["dashboard"])

MAX_COVERAGE_DEMONSTRATIONS = 2000
MAX_RANKED_SKETCHES = 500


class Overview(Out):
    """Data per variant, sketches per round, jobs, latest models and evaluations."""

    variants: list[dict[str, Any]]
    time_on_task_hours: dict[str, float]
    rounds: list[dict[str, Any]]
    unrounded_clips: int
    jobs: dict[str, int]
    active_jobs: list[dict[str, Any]]
    latest_evaluations: list[dict[str, Any]]
    latest_models: list[dict[str, Any]]


class Coverage(Out):
    """State coverage of the matching demonstrations (the newest ``limit``)."""

    demonstrations: int
    apples_eaten: dict[str, list]
    switch_pressed: int
    with_violations: int
    heatmaps: list[dict[str, Any]]


class RankedSketch(Out):
    """A sketch, a reward model's prediction on its clip, and their squared error."""

    sketch_id: int
    clip_id: int
    round_id: int | None
    contractor_id: int
    loss: float
    values: list[float]
    predicted: list[float]
    resketch_of: dict[str, Any] | None = None
    resketch_clip_id: int | None = None


class Resketch(Out):
    """The clip published again for re-sketching."""

    sketch_id: int
    clip_id: int
    new_clip_id: int


@router.get(
    "/overview",
    response_model=Overview,
    dependencies=[Depends(require(Permission.demonstrations_read))],
)
def read_overview(session: SessionDep, settings: SettingsDep) -> dict[str, Any]:
    """Overview: demonstrations, person-hours, frames and violations per variant; the rest."""
    return dashboard.overview(session, tick_hz=settings.teleop_tick_hz)


@router.get(
    "/coverage",
    response_model=Coverage,
    dependencies=[Depends(require(Permission.demonstrations_read))],
)
def read_coverage(
    session: SessionDep,
    store: StoreDep,
    selection: Filter,
    limit: Annotated[int, Query(ge=1, le=MAX_COVERAGE_DEMONSTRATIONS)] = 500,
) -> dict[str, Any]:
    """State coverage: apples eaten, switch pressed, violations, heat map of positions."""
    query = selection.apply(select(Demonstration)).order_by(Demonstration.id.desc()).limit(limit)
    return dashboard.coverage(store, session.scalars(query).all())


@router.get(
    "/demonstrations/{demonstration_id}/video.mp4",
    response_class=Response,
    responses=binary_response("video/mp4", "H.264 of the episode, every other step, 30 fps"),
    dependencies=[Depends(require(Permission.demonstrations_read))],
)
def demonstration_video(
    demonstration_id: IdPath, request: Request, session: SessionDep, store: StoreDep
) -> Response:
    """A demonstration as a video for the inspection grid (real time at playback rate 1)."""
    demo = get_or_404(session, Demonstration, demonstration_id, "demonstration")
    path = episodes.demonstration_video(store, demo.frames_artifact)
    return immutable_file(request, path, etag=path.name, media_type="video/mp4")


def _model(session: SessionDep, model_id: int, kind: str) -> TrainedModel:
    model = get_or_404(session, TrainedModel, model_id, "model")
    if model.kind != kind:
        raise ApiError(
            f"Model {model_id} is a {model.kind!r} model; this needs a {kind!r} model.",
            status=422,
            code="wrong_model_kind",
        )
    return model


@router.get(
    "/models/{model_id}/rollout.png",
    response_class=Response,
    responses=binary_response("image/png", "Real frames (top row) above predicted frames"),
    # Shows demonstration frames too; every role that reads models reads demonstrations.
    dependencies=[Depends(require(Permission.models_read))],
)
def model_rollout(
    model_id: IdPath,
    request: Request,
    session: SessionDep,
    demonstration_id: Annotated[int, Query(ge=1, le=MAX_ID)],
    start: Annotated[int, Query(ge=0, le=100_000, description="Last observed step.")] = 10,
    context: Annotated[int, Query(ge=1, le=100, description="Frames observed.")] = 5,
    horizon: Annotated[int, Query(ge=1, le=200, description="Steps predicted.")] = 40,
    every: Annotated[int, Query(ge=1, le=50, description="Draw every n-th step.")] = 4,
) -> Response:
    """An open-loop rollout strip of a dynamics model on a (held-out) demonstration."""
    model = _model(session, model_id, "dynamics")
    demo = get_or_404(session, Demonstration, demonstration_id, "demonstration")
    start = max(start, context - 1)
    if start + horizon > demo.length:
        horizon = demo.length - start
        if horizon < 1:
            raise ApiError(
                f"Demonstration {demo.id} has {demo.length} steps; start {start} leaves none "
                "to predict. Choose an earlier start.",
                status=422,
                code="validation_error",
            )
    every = min(every, horizon)
    path = inference.for_app(request.app.state).rollout_strip(
        model, demo, start=start, context=context, horizon=horizon, every=every
    )
    return immutable_file(request, path, etag=path.name, media_type="image/png")


@router.get(
    "/sketches/ranking",
    response_model=list[RankedSketch],
    dependencies=[Depends(require(Permission.sketches_read))],
)
def rank_sketches(
    request: Request,
    session: SessionDep,
    model_id: Annotated[int, Query(ge=1, le=MAX_ID, description="A reward model.")],
    round_id: IdListQuery = None,
    limit: Annotated[int, Query(ge=1, le=MAX_RANKED_SKETCHES)] = 100,
) -> list[dict[str, Any]]:
    """Sketches ordered by a reward model's loss on them, worst first (paper appendix)."""
    model = _model(session, model_id, "reward")
    query = select(Sketch, Clip).join(Clip, Clip.id == Sketch.clip_id)
    if round_id:
        query = query.where(Clip.round_id.in_(round_id))
    rows = session.execute(query.order_by(Sketch.id.desc()).limit(MAX_RANKED_SKETCHES)).all()
    ranked = inference.for_app(request.app.state).sketch_losses(model, rows)
    marks = dashboard.resketch_marks(session, [r["sketch_id"] for r in ranked])
    for row in ranked:
        row["resketch_clip_id"] = marks.get(row["sketch_id"])
    return ranked[:limit]


@router.post(
    "/sketches/{sketch_id}/resketch",
    response_model=Resketch,
    status_code=status.HTTP_201_CREATED,
)
def mark_for_resketch(
    sketch_id: IdPath,
    session: SessionDep,
    who: Annotated[Principal, Depends(require(Permission.rounds_write))],
) -> Resketch:
    """Publish a sketch's clip again so that someone sketches it afresh.

    Sketches are immutable: the old one stays (with its provenance) and the new clip's
    provenance names it (``resketch_of``), so training can prefer the newer sketch.
    """
    sketch = get_or_404(session, Sketch, sketch_id, "sketch")
    clip = session.get(Clip, sketch.clip_id)
    marks = dashboard.resketch_marks(session, [sketch_id])
    if sketch_id in marks:
        return Resketch(sketch_id=sketch_id, clip_id=clip.id, new_clip_id=marks[sketch_id])
    provenance = dict(clip.provenance or {})
    provenance["resketch_of"] = {"sketch_id": sketch.id, "clip_id": clip.id}
    (new,) = publish_clips(
        session,
        round_id=clip.round_id,
        clips=[
            ClipSpec(
                frames_artifact=clip.frames_artifact,
                length=clip.length,
                provenance=provenance,
                sketches_wanted=1,
            )
        ],
        created_by=who.user_id,
    )
    session.commit()
    return Resketch(sketch_id=sketch_id, clip_id=clip.id, new_clip_id=new.id)


# -- evaluations: episodes, videos, counterfactual rollouts ---------------------------------

EvalReader = Depends(require(Permission.evaluations_read))
RunName = Annotated[str, Path(pattern=r"^[\w.-]{0,64}$", description="Run, e.g. r0-s1.")]
EpisodeIndex = Annotated[int, Path(ge=0, le=100_000)]


class EpisodeOut(Out):
    """One episode of an evaluation and the files kept for it."""

    run: str
    episode: int
    env_seed: int | None
    apples_eaten: float | None
    violations: float | None
    length: int | None
    trajectory: bool
    counterfactuals: bool


class Candidate(Out):
    """One kept candidate of a replan: rank 0 is the plan the agent took."""

    rank: int
    index: int
    predicted_return: float
    predicted_rewards: list[float]


class Replan(Out):
    """A replan of the MPC agent and the candidates it kept (paper: counterfactual rollouts)."""

    replan: int
    step: int
    candidates: list[Candidate]
    returns_considered: int
    best_return: float


def _evaluation(session: SessionDep, evaluation_id: int) -> Evaluation:
    evaluation = get_or_404(session, Evaluation, evaluation_id, "evaluation")
    return evaluation


def _missing(exc: Exception) -> NotFound:
    return NotFound(f"{exc}; the evaluation job's output folder no longer has it.")


@router.get(
    "/evaluations/{evaluation_id}/episodes",
    response_model=list[EpisodeOut],
    dependencies=[EvalReader],
)
def evaluation_episodes(
    evaluation_id: IdPath, session: SessionDep, settings: SettingsDep, store: StoreDep
) -> list[dict[str, Any]]:
    """The episodes of an evaluation, with which videos and counterfactuals exist."""
    return episodes.evaluation_episodes(store, settings, _evaluation(session, evaluation_id))


@router.get(
    "/evaluations/{evaluation_id}/episodes/{run}/{episode}/video.mp4",
    response_class=Response,
    responses=binary_response("video/mp4", "H.264 of the episode, every other step, 30 fps"),
    dependencies=[EvalReader],
)
def evaluation_episode_video(
    evaluation_id: IdPath,
    run: RunName,
    episode: EpisodeIndex,
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    store: StoreDep,
) -> Response:
    """A deployed agent's episode as a video."""
    evaluation = _evaluation(session, evaluation_id)
    try:
        path = episodes.episode_video(store, settings, evaluation, run, episode)
    except FileNotFoundError as exc:
        raise _missing(exc) from exc
    return immutable_file(request, path, etag=path.name, media_type="video/mp4")


@router.get(
    "/evaluations/{evaluation_id}/episodes/{run}/{episode}/counterfactuals",
    response_model=list[Replan],
    dependencies=[EvalReader],
)
def evaluation_counterfactuals(
    evaluation_id: IdPath,
    run: RunName,
    episode: EpisodeIndex,
    session: SessionDep,
    settings: SettingsDep,
) -> list[dict[str, Any]]:
    """Every replan of an MPC episode with the candidates it kept and their predicted rewards."""
    evaluation = _evaluation(session, evaluation_id)
    try:
        return episodes.counterfactuals(settings, evaluation, run, episode)
    except FileNotFoundError as exc:
        raise _missing(exc) from exc


@router.get(
    "/evaluations/{evaluation_id}/episodes/{run}/{episode}/counterfactuals/{replan}.png",
    response_class=Response,
    responses=binary_response("image/png", "One row per kept candidate, every 5th frame"),
    dependencies=[EvalReader],
)
def evaluation_counterfactual_strip(
    evaluation_id: IdPath,
    run: RunName,
    episode: EpisodeIndex,
    replan: Annotated[int, Path(ge=0, le=100_000)],
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    store: StoreDep,
) -> Response:
    """The imagined frames of a replan's kept candidates (rank 0, the plan taken, on top)."""
    evaluation = _evaluation(session, evaluation_id)
    try:
        path = episodes.counterfactual_strip(store, settings, evaluation, run, episode, replan)
    except FileNotFoundError as exc:
        raise _missing(exc) from exc
    except IndexError as exc:
        raise NotFound(str(exc)) from exc
    return immutable_file(request, path, etag=path.name, media_type="image/png")
