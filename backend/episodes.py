"""Episodes kept on disk: a demonstration's video, an evaluation job's episodes, their videos
and the planner's counterfactual rollouts.

What the dashboard shows of a recorded or deployed episode, read from the artifact store
(immutable, so derived files are cached by content) and from the ``evaluate_agent`` job's
output folder (``models.evaluation`` writes it: ``episodes/<run>/episode-NNN.npz``,
``counterfactuals/<run>/episode-NNN.npz``). No learned model runs here; that is
``backend.inference``.
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from backend import media
from backend.artifacts import ArtifactStore
from backend.tables import Evaluation

DEMO_VIDEO_VERSION = "demo-h264-v1"
DEMO_VIDEO_STRIDE = 2  # every other 60 Hz step: 30 frames per second of play


def demonstration_video(store: ArtifactStore, frames_artifact: str) -> Path:
    """A demonstration as H.264 (every other step, 30 fps), cached in the artifact store."""

    def build(tmp: Path) -> None:
        frames = store.load_frames(frames_artifact)[::DEMO_VIDEO_STRIDE]
        media.h264_mp4(frames, tmp, fps=30)

    return store.derived(f"{frames_artifact}.{DEMO_VIDEO_VERSION}.mp4", build)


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
