"""Learned models in the web process: loading them and every inference a page asks for.

Three things run a dynamics or reward model inside a request: the models page's open-loop
strips, the sketch ranking by a reward model's loss, and the interactive probe. This module
is the one place in the web process that imports torch or loads a checkpoint
(``tests/backend/test_layering.py`` holds it to that), so what those cost is bounded here:

- **Loading.** :class:`ModelCache` loads a checkpoint once per content hash (checkpoints are
  immutable) and keeps the few most recently used.
- **Running.** :meth:`Inference.slot` lets at most ``inference_slots`` model calls run at
  once; a call waits for a slot for up to ``inference_wait_seconds``, then is refused with
  503 ``inference_busy`` (and ``Retry-After``). Units are short (one strip, one sketch, one
  probe step), so a ranking of 500 sketches lets a probe step in between its sketches. In a
  process started by ``request3d serve``, PyTorch gets ``inference_threads`` intra-op threads
  (:func:`limit_threads`), so dashboard work cannot take every core from the teleop arenas
  and the event loop.

Why not a job: the probe steps at 15 Hz and a strip is one click; a round trip through the
job queue (a worker polls it) would take longer than the work. What takes minutes (training,
evaluation, the full open-loop metrics of ``evaluate_dynamics``) is a job.
"""

from __future__ import annotations

import io
import tempfile
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from backend.artifacts import ArtifactStore
from backend.core.errors import ApiError
from backend.tables import Demonstration, TrainedModel

ROLLOUT_VERSION = "rollout-v1"

_thread_limit: int | None = None
_threads_applied = False
_threads_lock = threading.Lock()


def limit_threads(threads: int | None) -> None:
    """Give PyTorch ``threads`` intra-op threads in this process, at its first inference.

    Called by ``request3d serve`` (``inference_threads``); the setting is per process, so a
    process that also trains (a test run, a notebook) keeps PyTorch's default unless it asks.
    """
    global _thread_limit, _threads_applied
    with _threads_lock:
        _thread_limit, _threads_applied = threads, False


def _apply_thread_limit() -> None:
    global _threads_applied
    if _threads_applied:
        return
    with _threads_lock:
        if not _threads_applied:
            if _thread_limit is not None:
                import torch

                torch.set_num_threads(_thread_limit)
            _threads_applied = True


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
        (self.store.root / "tmp").mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=self.store.root / "tmp") as tmp:
            folder = self.store.materialize_dir(digest, Path(tmp) / "checkpoint")
            model = load(folder)
        with self._lock:
            self._models[key] = model
            while len(self._models) > self.capacity:
                self._models.popitem(last=False)
        return model

    def __len__(self) -> int:
        return len(self._models)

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


class Inference:
    """The web process's learned models and how many may run at once."""

    def __init__(self, store: ArtifactStore, *, slots: int = 2, wait_seconds: float = 30.0) -> None:
        self.store = store
        self.models = ModelCache(store)
        self.slots = slots
        self.wait_seconds = wait_seconds
        self._slots = threading.BoundedSemaphore(slots)

    @contextmanager
    def slot(self) -> Iterator[None]:
        """Hold one of the slots (waiting up to ``wait_seconds``) with torch in inference mode."""
        if not self._slots.acquire(timeout=self.wait_seconds):
            raise ApiError(
                f"The learned models are busy ({self.slots} inferences running for more than "
                f"{self.wait_seconds:g} s); try again in a few seconds.",
                status=503,
                code="inference_busy",
                headers={"Retry-After": "5"},
            )
        try:
            _apply_thread_limit()
            import torch

            with torch.inference_mode():
                yield
        finally:
            self._slots.release()

    # -- the models page -----------------------------------------------------------------

    def rollout_strip(
        self,
        model: TrainedModel,
        demo: Demonstration,
        *,
        start: int,
        context: int,
        horizon: int,
        every: int,
    ) -> Path:
        """PNG: the real frames of a demonstration (top) above the model's open-loop prediction.

        The model sees frames ``start - context + 1 .. start`` and the actions between them,
        then predicts ``horizon`` steps from the demonstration's actions alone; every
        ``every``-th predicted step is drawn, under the real frame of the same step. Cached in
        the artifact store (the checkpoint and the demonstration are immutable).
        """
        store = self.store
        key = (
            f"{model.checkpoint_artifact}.{demo.frames_artifact[:16]}.{demo.id}.{start}."
            f"{context}.{horizon}.{every}.{ROLLOUT_VERSION}.png"
        )

        def build(tmp: Path) -> None:
            from PIL import Image

            frames = store.load_frames(demo.frames_artifact)
            actions = np.asarray(demo.actions, dtype=np.float32).reshape(-1, 2)
            first = start - context + 1
            dynamics = self.models.dynamics(model)
            with self.slot():
                predicted = _imagine(
                    dynamics, frames[first : start + 1], actions, first, start, horizon
                )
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

    # -- the sketches page ---------------------------------------------------------------

    def sketch_losses(self, model: TrainedModel, rows: Sequence[tuple]) -> list[dict[str, Any]]:
        """Each sketch's mean squared error against a reward model's predictions, worst first.

        ``rows`` are (Sketch, Clip) pairs. The paper: "order sketches by the training loss; the
        sketches with the worst loss tended to exhibit significant problems". One slot per
        sketch, so other inferences interleave with a long ranking.
        """
        from models.frames import to_tensor

        ensemble = self.models.reward(model)
        out = []
        for sketch, clip in rows:
            frames = self.store.load_frames(clip.frames_artifact)
            with self.slot():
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

    # -- the probe -----------------------------------------------------------------------

    def simulator(self, dynamics: TrainedModel, reward: TrainedModel | None) -> LearnedSimulator:
        """The learned simulator the probe drives: a dynamics model, optionally with rewards."""
        return LearnedSimulator(
            self, self.models.dynamics(dynamics), self.models.reward(reward) if reward else None
        )


def _imagine(
    dynamics: Any, observed: np.ndarray, actions: np.ndarray, first: int, start: int, horizon: int
) -> np.ndarray:
    """(horizon, 72, 96, 3) uint8: ``dynamics.imagine`` from real frames and real actions."""
    import torch

    from models.frames import to_tensor, to_uint8

    past = torch.as_tensor(actions[first:start])[None]
    future = torch.as_tensor(actions[start : start + horizon])[None]
    return to_uint8(dynamics.imagine(to_tensor(observed)[None], past, future)[0])


Reward = tuple[float, float, float]
"""The reward ensemble's mean, standard deviation and member spread (max - min) for a frame;
NaN when there is no reward model."""


class LearnedSimulator:
    """A dynamics model stepped one action at a time, each frame scored by a reward ensemble.

    ``backend.probe.ProbeSession`` drives it from the keyboard; one caller at a time.
    """

    def __init__(self, inference: Inference, dynamics: Any, ensemble: Any | None) -> None:
        self.inference = inference
        self.dynamics = dynamics
        self.ensemble = ensemble
        self._latent: Any = None

    @property
    def reward_members(self) -> int:
        return len(self.ensemble) if self.ensemble is not None else 0

    def _reward(self, frame: Any) -> Reward:
        if self.ensemble is None:
            return float("nan"), float("nan"), float("nan")
        values = self.ensemble(frame)[:, 0]  # (M, 1) -> (M,)
        return (
            float(values.mean()),
            float(values.std(correction=0)),
            float(values.max() - values.min()),
        )

    def start(self, frames: np.ndarray, actions: np.ndarray) -> Reward:
        """Encode real frames (T, 72, 96, 3) uint8 and the T - 1 actions between them; returns
        the predicted reward of the last frame."""
        import torch

        from models.frames import to_tensor

        with self.inference.slot():
            observed = to_tensor(frames)[None]
            past = torch.as_tensor(np.asarray(actions, dtype=np.float32).reshape(-1, 2))[None]
            self._latent = self.dynamics.encode(observed, past if past.shape[1] else None)
            return self._reward(observed[0, -1:])

    def step(self, action: np.ndarray) -> tuple[np.ndarray, Reward]:
        """One imagined step: the predicted frame (72, 96, 3) uint8 and its predicted reward."""
        import torch

        from models.frames import to_uint8

        if self._latent is None:
            raise RuntimeError("start() the learned simulator before stepping it")
        with self.inference.slot():
            self._latent = self.dynamics.next(
                self._latent, torch.as_tensor(np.asarray(action, dtype=np.float32))[None]
            )
            frame = self.dynamics.decode(self._latent)
            return to_uint8(frame[0]), self._reward(frame)


def for_app(app_state: Any) -> Inference:
    """The app's :class:`Inference` (created on first use, from the app's settings)."""
    found = getattr(app_state, "inference", None)
    if found is None:
        with _threads_lock:
            found = getattr(app_state, "inference", None)
            if found is None:
                settings = app_state.settings
                found = app_state.inference = Inference(
                    app_state.artifacts,
                    slots=settings.inference_slots,
                    wait_seconds=settings.inference_wait_seconds,
                )
    return found
