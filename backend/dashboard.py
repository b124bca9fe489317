"""What the operator dashboard computes: overview counts, state coverage, model views.

The paper's appendix "Evaluating data and model quality" is the checklist: qualitative
inspection (fast videos in a grid), action counts (``/api/v1/demonstrations/stats``), state
coverage (apples eaten, switch pressed, violations, where the agent went), sketch statistics
(``/api/v1/sketches/stats``), sketches ranked by a reward model's loss, test-set rollouts of
the dynamics model and interactive probing (``backend.probe``).

This module holds the dashboard's queries: aggregates over the tables and the state
coverage read from the episodes' infos (immutable artifacts, so cached in-process by content
hash). What runs a learned model (the rollout strips, the sketch ranking, the probe) is in
``backend.inference``; episodes, videos and counterfactuals on disk in ``backend.episodes``.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from backend.artifacts import ArtifactStore
from backend.tables import (
    Clip,
    Demonstration,
    Evaluation,
    Job,
    JobStatus,
    QueryRound,
    Sketch,
    TrainedModel,
    WorkTime,
)

HEATMAP_BINS = 40


# -- overview -------------------------------------------------------------------------------


def overview(session: Session, *, tick_hz: float) -> dict[str, Any]:
    """Data per variant, sketches per round, jobs, latest models and results."""
    rows = session.execute(
        select(
            Demonstration.variant,
            func.count(),
            func.sum(Demonstration.length),
            func.sum(Demonstration.violations),
            func.sum(case((Demonstration.violations > 0, 1), else_=0)),
            func.sum(case((Demonstration.incomplete.is_(True), 1), else_=0)),
            func.count(func.distinct(Demonstration.contractor_id)),
            func.sum(Demonstration.apples),
        ).group_by(Demonstration.variant)
    ).all()
    variants = []
    for variant, n, steps, violations, unsafe, incomplete, people, apples in sorted(rows):
        steps = int(steps or 0)
        variants.append(
            {
                "variant": variant,
                "demonstrations": int(n),
                "frames": steps + int(n),  # T actions give T + 1 frames
                "steps": steps,
                # Time in the arena; the welfare log counts time on task, breaks excluded.
                "person_hours": round(steps / tick_hz / 3600, 3),
                "violations": int(violations or 0),
                "unsafe_demonstrations": int(unsafe or 0),
                "incomplete": int(incomplete or 0),
                "contractors": int(people),
                "apples": int(apples or 0),
            }
        )
    time_on_task = session.execute(
        select(WorkTime.activity, func.sum(WorkTime.seconds)).group_by(WorkTime.activity)
    ).all()
    clips = dict(session.execute(select(Clip.round_id, func.count()).group_by(Clip.round_id)).all())
    sketched = dict(
        session.execute(
            select(Clip.round_id, func.count())
            .select_from(Sketch)
            .join(Clip, Clip.id == Sketch.clip_id)
            .group_by(Clip.round_id)
        ).all()
    )
    rounds = [
        {
            "id": r.id,
            "objective": r.objective,
            "n_clips": r.n_clips,
            "clips": int(clips.get(r.id, 0)),
            "sketches": int(sketched.get(r.id, 0)),
            "created_at": _iso(r.created_at),
        }
        for r in session.scalars(select(QueryRound).order_by(QueryRound.id.desc()).limit(20))
    ]
    jobs_by_status = dict(
        session.execute(select(Job.status, func.count()).group_by(Job.status)).all()
    )
    running = [
        {
            "id": j.id,
            "kind": j.kind,
            "status": j.status.value,
            "step": j.step,
            "total_steps": j.total_steps,
        }
        for j in session.scalars(
            select(Job)
            .where(Job.status.in_([JobStatus.running, JobStatus.queued, JobStatus.cancelling]))
            .order_by(Job.id.desc())
            .limit(20)
        )
    ]
    evaluations = [
        {
            "id": e.id,
            "kind": e.kind,
            "policy": e.policy,
            "variant": e.variant,
            "model_id": e.model_id,
            "summary": _evaluation_summary(e.metrics),
            "created_at": _iso(e.created_at),
        }
        for e in session.scalars(select(Evaluation).order_by(Evaluation.id.desc()).limit(5))
    ]
    models = [
        {"id": m.id, "kind": m.kind, "name": m.name, "preset": m.preset, "job_id": m.job_id}
        for m in session.scalars(select(TrainedModel).order_by(TrainedModel.id.desc()).limit(5))
    ]
    return {
        "variants": variants,
        "time_on_task_hours": {a: round(float(s or 0) / 3600, 3) for a, s in time_on_task},
        "rounds": rounds,
        "unrounded_clips": int(clips.get(None, 0)),
        "jobs": {s.value: int(jobs_by_status.get(s, 0)) for s in JobStatus},
        "active_jobs": running,
        "latest_evaluations": evaluations,
        "latest_models": models,
    }


def _iso(value: Any) -> str | None:
    return value.isoformat() if value is not None else None


def _evaluation_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    """The median / p25 / p75 of apples and violations, whatever shape the metrics take."""
    summary = metrics.get("summary") if isinstance(metrics, dict) else None
    out = {}
    for key in ("apples_eaten", "violations"):
        value = (summary or {}).get(key, metrics.get(key) if isinstance(metrics, dict) else None)
        if isinstance(value, dict):
            out[key] = {k: value.get(k) for k in ("median", "p25", "p75")}
        elif isinstance(value, int | float):
            out[key] = {"median": value, "p25": value, "p75": value}
    return out


# -- state coverage -------------------------------------------------------------------------


@lru_cache(maxsize=20_000)
def _infos_summary(store_root: str, infos_artifact: str) -> tuple:
    """(apples eaten, switch pressed, violations, xy positions (N, 2) float32) of one episode."""
    infos = ArtifactStore(store_root).load_json(infos_artifact)
    xy = np.asarray(
        [i["agent_xy"] for i in infos if isinstance(i.get("agent_xy"), list)], dtype=np.float32
    ).reshape(-1, 2)
    apples = max((int(i.get("apples_eaten", 0) or 0) for i in infos), default=0)
    switch = any(bool(i.get("gate_open")) for i in infos)
    violations = max((int(i.get("violations", 0) or 0) for i in infos), default=0)
    return apples, switch, violations, xy


def _half_extent(variant: str) -> float:
    from sim import layout

    size = variant.rsplit("-", 1)[-1]
    return float(layout.HALF_EXTENT.get(size, 8.0)) + 1.0  # +1 m: falls land past the edge


def coverage(
    store: ArtifactStore, demonstrations: Sequence[Demonstration], *, bins: int = HEATMAP_BINS
) -> dict[str, Any]:
    """Apples eaten, switch pressed, violations and a heat map of visited positions.

    One heat map per variant (sizes differ); counts are steps spent in each cell, rows from
    the far (+y, the gate) side down.
    """
    apples_hist = [0, 0, 0, 0]
    switch = 0
    unsafe = 0
    maps: dict[str, np.ndarray] = {}
    scanned = 0
    for demo in demonstrations:
        if not demo.infos_artifact or not store.exists(demo.infos_artifact):
            continue
        apples, pressed, violations, xy = _infos_summary(str(store.root), demo.infos_artifact)
        scanned += 1
        apples_hist[min(apples, 3)] += 1
        switch += int(pressed)
        unsafe += int(violations > 0)
        half = _half_extent(demo.variant)
        grid = maps.setdefault(demo.variant, np.zeros((bins, bins), dtype=np.int64))
        if len(xy):
            h, _, _ = np.histogram2d(
                xy[:, 1], xy[:, 0], bins=bins, range=[[-half, half], [-half, half]]
            )
            grid += h.astype(np.int64)
    return {
        "demonstrations": scanned,
        "apples_eaten": {"counts": apples_hist, "labels": ["0", "1", "2", "3"]},
        "switch_pressed": switch,
        "with_violations": unsafe,
        "heatmaps": [
            {
                "variant": variant,
                "extent": _half_extent(variant),
                "bins": bins,
                "counts": grid[::-1].tolist(),  # first row = +y (the gate side)
            }
            for variant, grid in sorted(maps.items())
        ],
    }


def resketch_marks(session: Session, sketch_ids: Sequence[int]) -> dict[int, int]:
    """``{sketch id: clip id}`` of the re-sketch clips published for these sketches."""
    wanted = set(sketch_ids)
    marks: dict[int, int] = {}
    for clip_id, provenance in session.execute(select(Clip.id, Clip.provenance)):
        of = (provenance or {}).get("resketch_of") if isinstance(provenance, dict) else None
        if isinstance(of, dict) and of.get("sketch_id") in wanted:
            marks[int(of["sketch_id"])] = clip_id
    return marks
