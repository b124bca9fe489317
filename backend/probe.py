"""Interactive probing: drive the learned simulator with WASD, the reward prediction beside it.

The paper's strongest debugging tool (appendix "Evaluating data and model quality",
"Understanding agent failures"): start the dynamics model from a state, either one sampled
from the test set of demonstrations or the state where a deployed agent failed, then step
it with actions from the keyboard and watch what the reward models predict for each frame.

The keys go through ``sim.controls.Controller`` exactly as in the real arena (random action
magnitudes while a key is held), so the model sees the kind of actions it was trained on.

Wire protocol of ``WS /ws/probe`` (``backend.api.routes.probe``), little-endian:

- client -> server, binary, 5 bytes: ``u32 seq`` (strictly increasing), ``u8 keys`` (bit0 W,
  bit1 A, bit2 S, bit3 D) - the teleop input message; text ``{"type": "reset"}`` starts again
  from the start state.
- server -> client: a JSON ``hello`` (start state, tick rate, ensemble size) first, then one
  binary message per step: a 24-byte header ``u8 version (1), u8 flags (bit0: the start
  frame), u16 reserved, u32 step, u32 last_seq, f32 reward mean, f32 reward std,
  f32 reward member spread (max - min)`` and a JPEG of the predicted frame (the real frame for
  the start state).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from backend import episodes
from backend.artifacts import ArtifactStore
from backend.core.errors import ApiError, NotFound
from backend.inference import LearnedSimulator, Reward
from backend.tables import Demonstration, Evaluation

PROBE_VERSION = 1
HEADER = struct.Struct("<BBHIIfff")
HEADER_BYTES = HEADER.size  # 24
FLAG_START = 1
CONTEXT_FRAMES = 16
"""Frames before the start step that the encoder sees (enough to estimate motion)."""


@dataclass
class StartState:
    """Where a probe starts: real frames up to step ``t`` and the actions between them."""

    frames: np.ndarray  # (T, 72, 96, 3) uint8, the last is the start frame
    actions: np.ndarray  # (T - 1, 2) float32
    description: dict[str, Any]


def _window(frames: np.ndarray, actions: np.ndarray, t: int) -> tuple[np.ndarray, np.ndarray]:
    t = int(np.clip(t, 0, len(frames) - 1))
    first = max(0, t - CONTEXT_FRAMES + 1)
    return frames[first : t + 1], np.asarray(actions[first:t], dtype=np.float32).reshape(-1, 2)


def from_demonstration(
    session: Session, store: ArtifactStore, demonstration_id: int, t: int | None
) -> StartState:
    """The state at step ``t`` (default: the middle) of a stored demonstration."""
    demo = session.get(Demonstration, demonstration_id)
    if demo is None:
        raise NotFound(f"No demonstration {demonstration_id}.")
    frames = store.load_frames(demo.frames_artifact)
    actions = np.asarray(demo.actions, dtype=np.float32).reshape(-1, 2)
    step = len(frames) // 2 if t is None else t
    f, a = _window(frames, actions, step)
    return StartState(
        f,
        a,
        {
            "source": "demonstration",
            "demonstration_id": demo.id,
            "variant": demo.variant,
            "step": int(min(max(step, 0), len(frames) - 1)),
            "length": demo.length,
        },
    )


def _failed_step(infos: list[dict[str, Any]]) -> int | None:
    """A few steps before the first unsafe step of an episode (None if it had none)."""
    for i, info in enumerate(infos):
        if info.get("unsafe"):
            return max(0, i - 10)
    return None


def from_evaluation(
    session: Session,
    store: ArtifactStore,
    settings: Any,
    evaluation_id: int,
    run: str | None,
    episode: int,
    t: int | None,
) -> StartState:
    """A state of a deployed agent's evaluation episode (default: just before it failed).

    The episode's trajectory file is the one the ``evaluate_agent`` job kept in its output
    folder (``models.evaluation``: actions, infos and, if saved, frames; ``sim.replay``
    rebuilds the frames otherwise). ``run`` defaults to the evaluation's first run.
    """
    evaluation = session.get(Evaluation, evaluation_id)
    if evaluation is None:
        raise NotFound(f"No evaluation {evaluation_id}.")
    kept = [e for e in episodes.evaluation_episodes(store, settings, evaluation) if e["trajectory"]]
    if run is None and kept:
        run = kept[0]["run"]
    if not any(e["run"] == run and e["episode"] == episode for e in kept):
        raise ApiError(
            f"Evaluation {evaluation_id} kept no trajectory for run {run!r} episode {episode}; "
            "evaluate with save_trajectories to probe from its states.",
            status=404,
            code="no_trajectory",
        )
    arrays = episodes.episode_arrays(settings, evaluation, run, episode)
    frames, actions = arrays["frames"], arrays["actions"]
    step = t if t is not None else _failed_step(arrays["infos"])
    if step is None:
        step = len(frames) - 1
    f, a = _window(frames, actions, step)
    return StartState(
        f,
        a,
        {
            "source": "evaluation",
            "evaluation_id": evaluation.id,
            "run": run,
            "episode": episode,
            "variant": arrays["variant"],
            "step": int(min(max(step, 0), len(frames) - 1)),
            "length": int(len(actions)),
        },
    )


class ProbeSession:
    """One person driving the learned simulator (call from one thread at a time)."""

    def __init__(self, simulator: LearnedSimulator, start: StartState, seed: int) -> None:
        from sim.controls import Controller

        self.simulator = simulator
        self.start = start
        self.seed = seed
        self.controller = Controller(seed)
        self.step_index = 0

    @property
    def reward_members(self) -> int:
        """Reward models in the ensemble (0 without one: the rewards are NaN)."""
        return self.simulator.reward_members

    def reset(self) -> tuple[np.ndarray, Reward]:
        """Encode the start state; returns the real start frame and its predicted reward."""
        self.controller.reset(self.seed)
        self.step_index = 0
        reward = self.simulator.start(self.start.frames, self.start.actions)
        return self.start.frames[-1], reward

    def step(self, keys: int) -> tuple[np.ndarray, Reward]:
        """One step with the held keys: the predicted frame and its predicted reward."""
        frame, reward = self.simulator.step(self.controller.action(keys))
        self.step_index += 1
        return frame, reward


def encode_message(
    step: int, last_seq: int, reward: tuple[float, float, float], jpeg: bytes, *, start: bool
) -> bytes:
    """A probe frame message: the 24-byte header, then the JPEG."""
    mean, std, spread = reward
    return (
        HEADER.pack(
            PROBE_VERSION,
            FLAG_START if start else 0,
            0,
            step,
            last_seq & 0xFFFFFFFF,
            mean,
            std,
            spread,
        )
        + jpeg
    )


def jpeg(frame: np.ndarray, quality: int = 85) -> bytes:
    """A uint8 (72, 96, 3) RGB frame as JPEG."""
    import cv2

    ok, data = cv2.imencode(
        ".jpg", np.ascontiguousarray(frame[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()
