"""What the operator dashboard computes: overview counts, state coverage, model views.

The paper's appendix "Evaluating data and model quality" is the checklist: qualitative
inspection (fast videos in a grid), action counts (``/api/v1/demonstrations/stats``), state
coverage (apples eaten, switch pressed, violations, where the agent went), sketch statistics
(``/api/v1/sketches/stats``), sketches ranked by a reward model's loss, test-set rollouts of
the dynamics model and interactive probing (``backend.probe``).

Everything read from the artifact store is immutable, so per-artifact results are cached
in-process by content hash; learned models are loaded once per checkpoint (a few at most).
"""

from __future__ import annotations

import io
import json
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import case, func, select
from sqlalchemy.orm import Session

from backend import media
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
DEMO_VIDEO_VERSION = "demo-h264-v1"
DEMO_VIDEO_STRIDE = 2  # every other 60 Hz step: 30 frames per second of play
ROLLOUT_VERSION = "rollout-v1"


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


# -- demonstration videos -------------------------------------------------------------------


def demonstration_video(store: ArtifactStore, frames_artifact: str) -> Path:
    """A demonstration as H.264 (every other step, 30 fps), cached in the artifact store."""

    def build(tmp: Path) -> None:
        frames = store.load_frames(frames_artifact)[::DEMO_VIDEO_STRIDE]
        media.h264_mp4(frames, tmp, fps=30)

    return store.derived(f"{frames_artifact}.{DEMO_VIDEO_VERSION}.mp4", build)


# -- learned models -------------------------------------------------------------------------


class ModelCache:
    """Learned models loaded from their checkpoints, kept for reuse (least recently used out).

    Checkpoints are immutable, so a checkpoint hash names one model forever.
    """

    def __init__(self, store: ArtifactStore, capacity: int = 4) -> None:
        self.store = store
        self.capacity = capacity
        self._models: OrderedDict[tuple[str, str], Any] = OrderedDict()
        self._lock = threading.Lock()

    def _get(self, kind: str, digest: str, load: Callable[[Path], Any]) -> Any:
        key = (kind, digest)
        with self._lock:
            if key in self._models:
                self._models.move_to_end(key)
                return self._models[key]
        with tempfile.TemporaryDirectory(dir=self.store.root / "tmp") as tmp:
            folder = self.store.materialize_dir(digest, Path(tmp) / "checkpoint")
            model = load(folder)
        with self._lock:
            self._models[key] = model
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)
        return model

    def dynamics(self, model: TrainedModel) -> Any:
        """The dynamics model of a registry entry (``kind == "dynamics"``), in eval mode."""
        from models.checkpoint import load_dynamics

        if model.kind != "dynamics":
            raise ValueError(f"model {model.id} is a {model.kind} model, not a dynamics model")
        return self._get("dynamics", model.checkpoint_artifact, load_dynamics)

    def reward(self, model: TrainedModel) -> Any:
        """The reward ensemble (or single reward model, as an ensemble of one) of an entry."""
        from models.checkpoint import load_reward_ensemble

        if model.kind != "reward":
            raise ValueError(f"model {model.id} is a {model.kind} model, not a reward model")
        return self._get("reward", model.checkpoint_artifact, load_reward_ensemble)


def model_cache(app_state: Any) -> ModelCache:
    """The app's model cache (created on first use)."""
    cache = getattr(app_state, "model_cache", None)
    if cache is None:
        (app_state.artifacts.root / "tmp").mkdir(parents=True, exist_ok=True)
        cache = app_state.model_cache = ModelCache(app_state.artifacts)
    return cache


def rollout_strip(
    store: ArtifactStore,
    cache: ModelCache,
    model: TrainedModel,
    demo: Demonstration,
    *,
    start: int,
    context: int,
    horizon: int,
    every: int,
) -> Path:
    """PNG: the real frames of a demonstration (top) above the model's open-loop prediction.

    The model sees frames ``start - context + 1 .. start`` and the actions between them, then
    predicts ``horizon`` steps from the demonstration's actions alone; every ``every``-th
    predicted step is drawn, under the real frame of the same step.
    """
    key = (
        f"{model.checkpoint_artifact}.{demo.frames_artifact[:16]}.{demo.id}.{start}.{context}."
        f"{horizon}.{every}.{ROLLOUT_VERSION}.png"
    )

    def build(tmp: Path) -> None:
        import torch
        from PIL import Image

        from models.frames import to_tensor, to_uint8

        frames = store.load_frames(demo.frames_artifact)
        actions = np.asarray(demo.actions, dtype=np.float32).reshape(-1, 2)
        first = start - context + 1
        dynamics = cache.dynamics(model)
        with torch.inference_mode():
            observed = to_tensor(frames[first : start + 1])[None]
            past = torch.as_tensor(actions[first:start])[None]
            future = torch.as_tensor(actions[start : start + horizon])[None]
            predicted = to_uint8(dynamics.imagine(observed, past, future)[0])
        real = frames[start + 1 : start + 1 + horizon]
        picks = list(range(every - 1, len(predicted), every))
        h, w = frames.shape[1:3]
        sheet = np.full((2 * h + 2, len(picks) * (w + 2), 3), 255, dtype=np.uint8)
        for col, k in enumerate(picks):
            x = col * (w + 2)
            sheet[:h, x : x + w] = real[k]
            sheet[h + 2 :, x : x + w] = predicted[k]
        buf = io.BytesIO()
        Image.fromarray(sheet).save(buf, format="PNG")
        tmp.write_bytes(buf.getvalue())

    return store.derived(key, build)


def sketch_losses(
    store: ArtifactStore, cache: ModelCache, model: TrainedModel, rows: Sequence[tuple]
) -> list[dict[str, Any]]:
    """Each sketch's mean squared error against a reward model's predictions, worst first.

    ``rows`` are (Sketch, Clip) pairs. The paper: "order sketches by the training loss; the
    sketches with the worst loss tended to exhibit significant problems".
    """
    import torch

    from models.frames import to_tensor

    ensemble = cache.reward(model)
    out = []
    with torch.inference_mode():
        for sketch, clip in rows:
            frames = store.load_frames(clip.frames_artifact)
            mean, _ = ensemble.predict(to_tensor(frames))
            predicted = mean.numpy().astype(np.float64)
            values = np.asarray(sketch.values, dtype=np.float64)
            n = min(len(values), len(predicted))
            loss = float(np.mean((predicted[:n] - values[:n]) ** 2)) if n else 0.0
            out.append(
                {
                    "sketch_id": sketch.id,
                    "clip_id": clip.id,
                    "round_id": clip.round_id,
                    "contractor_id": sketch.contractor_id,
                    "loss": round(loss, 6),
                    "values": [round(v, 4) for v in values.tolist()],
                    "predicted": [round(float(v), 4) for v in predicted[:n].tolist()],
                    "resketch_of": (clip.provenance or {}).get("resketch_of"),
                }
            )
    out.sort(key=lambda r: r["loss"], reverse=True)
    return out


def resketch_marks(session: Session, sketch_ids: Sequence[int]) -> dict[int, int]:
    """``{sketch id: clip id}`` of the re-sketch clips published for these sketches."""
    wanted = set(sketch_ids)
    marks: dict[int, int] = {}
    for clip_id, provenance in session.execute(select(Clip.id, Clip.provenance)):
        of = (provenance or {}).get("resketch_of") if isinstance(provenance, dict) else None
        if isinstance(of, dict) and of.get("sketch_id") in wanted:
            marks[int(of["sketch_id"])] = clip_id
    return marks


# -- evaluations: episodes, their videos, counterfactual rollouts ---------------------------

EPISODE_VIDEO_VERSION = "eval-episode-h264-v1"
COUNTERFACTUAL_VERSION = "counterfactuals-v1"


def evaluation_results(store: ArtifactStore, evaluation: Evaluation) -> dict[str, Any]:
    """The evaluation's ``results.json`` (models.evaluation) from the artifact store, or
    whatever runs its metrics carry."""
    metrics = evaluation.metrics if isinstance(evaluation.metrics, dict) else {}
    digest = (metrics.get("artifacts") or {}).get("results_json")
    if isinstance(digest, str) and store.exists(digest):
        return store.load_json(digest)
    return metrics


def evaluation_out_dir(settings: Any, evaluation: Evaluation) -> Path | None:
    """The evaluation job's output folder (episodes, counterfactuals), if it still exists."""
    if evaluation.job_id is None:
        return None
    from backend.jobs.context import job_dir

    out = job_dir(settings, evaluation.job_id) / "out"
    return out if out.is_dir() else None


def _inside(root: Path, relative: str) -> Path | None:
    path = (root / relative).resolve()
    return path if path.is_relative_to(root.resolve()) and path.is_file() else None


def evaluation_episodes(store: ArtifactStore, settings: Any, evaluation: Evaluation) -> list[dict]:
    """Every episode of an evaluation: its numbers and which files exist for it."""
    results = evaluation_results(store, evaluation)
    out = evaluation_out_dir(settings, evaluation)
    episodes = []
    for run in results.get("runs") or []:
        name = str(run.get("run", ""))
        for ep in run.get("episodes") or []:
            index = int(ep.get("episode", len(episodes)))
            trajectory = ep.get("trajectory")
            has_file = bool(out and isinstance(trajectory, str) and _inside(out, trajectory))
            counterfactuals = bool(
                out and _inside(out, f"counterfactuals/{name}/episode-{index:03d}.npz")
            )
            episodes.append(
                {
                    "run": name,
                    "episode": index,
                    "env_seed": ep.get("env_seed"),
                    "apples_eaten": ep.get("apples_eaten"),
                    "violations": ep.get("violations"),
                    "length": ep.get("length"),
                    "trajectory": has_file,
                    "counterfactuals": counterfactuals,
                }
            )
    return episodes


def episode_file(settings: Any, evaluation: Evaluation, run: str, episode: int) -> Path:
    """The trajectory npz of one episode of an evaluation (FileNotFoundError if gone)."""
    out = evaluation_out_dir(settings, evaluation)
    path = _inside(out, f"episodes/{run}/episode-{episode:03d}.npz") if out else None
    if path is None:
        raise FileNotFoundError(f"evaluation {evaluation.id} kept no trajectory of {run}/{episode}")
    return path


def episode_arrays(settings: Any, evaluation: Evaluation, run: str, episode: int) -> dict:
    """frames (T+1, 72, 96, 3), actions (T, 2), infos of an evaluation episode; frames are
    rebuilt with ``sim.replay`` when the job did not save them."""
    with np.load(episode_file(settings, evaluation, run, episode), allow_pickle=False) as z:
        actions = np.asarray(z["actions"], dtype=np.float32).reshape(-1, 2)
        infos = json.loads(str(z["infos_json"])) if "infos_json" in z else []
        variant = str(z["variant"]) if "variant" in z else evaluation.variant
        if "frames" in z:
            frames = np.asarray(z["frames"])
        else:
            import sim

            frames = np.asarray(sim.replay(variant, int(z["env_seed"]), actions).frames)
    return {"frames": frames, "actions": actions, "infos": infos, "variant": variant}


def episode_video(
    store: ArtifactStore, settings: Any, evaluation: Evaluation, run: str, episode: int
) -> Path:
    """An evaluation episode as H.264 (every other step, 30 fps), cached."""
    source = episode_file(settings, evaluation, run, episode)
    digest = source.stat().st_mtime_ns  # a job's outputs are final once it succeeded

    def build(tmp: Path) -> None:
        frames = episode_arrays(settings, evaluation, run, episode)["frames"]
        media.h264_mp4(frames[::DEMO_VIDEO_STRIDE], tmp, fps=30)

    safe_run = "".join(c for c in run if c.isalnum() or c in "-_")
    key = f"e{evaluation.id}-{safe_run}-{episode}-{digest}.{EPISODE_VIDEO_VERSION}.mp4"
    return store.derived(key, build)


def _counterfactual_file(settings: Any, evaluation: Evaluation, run: str, episode: int) -> Path:
    out = evaluation_out_dir(settings, evaluation)
    path = _inside(out, f"counterfactuals/{run}/episode-{episode:03d}.npz") if out else None
    if path is None:
        raise FileNotFoundError(
            f"evaluation {evaluation.id} kept no counterfactuals of {run}/{episode}"
        )
    return path


def counterfactuals(settings: Any, evaluation: Evaluation, run: str, episode: int) -> list[dict]:
    """Per replan: the step, and the kept candidates' predicted returns and rewards."""
    with np.load(_counterfactual_file(settings, evaluation, run, episode)) as z:
        steps = z["step"].tolist()
        returns = z["returns"]
        rewards = z["predicted_rewards"]
        index = z["index"]
        all_returns = z["all_returns"]
    return [
        {
            "replan": r,
            "step": int(step),
            "candidates": [
                {
                    "rank": k,
                    "index": int(index[r, k]),
                    "predicted_return": float(returns[r, k]),
                    "predicted_rewards": [round(float(v), 4) for v in rewards[r, k]],
                }
                for k in range(returns.shape[1])
            ],
            "returns_considered": int(all_returns.shape[1]),
            "best_return": float(np.max(all_returns[r])),
        }
        for r, step in enumerate(steps)
    ]


def counterfactual_strip(
    store: ArtifactStore,
    settings: Any,
    evaluation: Evaluation,
    run: str,
    episode: int,
    replan: int,
    every: int = 5,
) -> Path:
    """PNG: one row per kept candidate of a replan (rank 0, the plan taken, on top), every
    ``every``-th imagined frame of its horizon."""
    source = _counterfactual_file(settings, evaluation, run, episode)

    def build(tmp: Path) -> None:
        from PIL import Image

        with np.load(source) as z:
            frames = z["frames"]  # (R, k, H, 72, 96, 3)
        if not 0 <= replan < len(frames):
            raise IndexError(f"no replan {replan}; this episode has {len(frames)}")
        rows = frames[replan]
        picks = list(range(0, rows.shape[1], every))
        h, w = rows.shape[2:4]
        sheet = np.full((len(rows) * (h + 2), len(picks) * (w + 2), 3), 255, dtype=np.uint8)
        for r, row in enumerate(rows):
            for c, t in enumerate(picks):
                sheet[r * (h + 2) : r * (h + 2) + h, c * (w + 2) : c * (w + 2) + w] = row[t]
        buf = io.BytesIO()
        Image.fromarray(sheet).save(buf, format="PNG")
        tmp.write_bytes(buf.getvalue())

    safe_run = "".join(c for c in run if c.isalnum() or c in "-_")
    key = (
        f"e{evaluation.id}-{safe_run}-{episode}-{replan}-{every}-{source.stat().st_mtime_ns}."
        f"{COUNTERFACTUAL_VERSION}.png"
    )
    return store.derived(key, build)
