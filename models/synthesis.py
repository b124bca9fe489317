"""Query synthesis: the clips that people sketch rewards on.

As in the paper's section "Trajectory optimisation" and its pseudocode: a query starts from a
held-out demonstration (a prefix of a test-set trajectory: its first ``prefix_frames`` real
frames and the actions between them), the dynamics model is initialised from that history, and
an action sequence of ``clip_frames`` steps is chosen by one of the objectives
(:data:`OBJECTIVES`):

- ``random``: a random action sequence (the paper's first round). The random process is the
  correlated one of the random-actions baseline with the paper's maxima (turn up to 5 steps
  one way, then move forward up to 20 steps, repeat), or i.i.d. uniform actions
  (``random_actions="uniform"``).
- ``max_reward`` / ``min_reward``: gradient ascent / descent on the mean predicted reward of the
  clip, through the reward model and the dynamics model to the actions (the second round).
  Actions are kept in [-1, 1] by optimising ``u`` with ``actions = tanh(u)``, starting from the
  same kind of random sequence (shrunk by ``init_scale`` so tanh is not saturated). Adam.
- ``reward_uncertainty``: the same, maximising the reward ensemble's disagreement (mean std over
  members along the clip), as the original ReQueST offered; needs an ensemble of >= 2 members.
- ``demonstration``: not imagined: real segments of demonstrations (any split of the source),
  a share ``near_hazard_share`` of them where the demonstration came near a hazard
  (:mod:`models.demonstration_clips`; not in the paper).

Start states near hazards (not in the paper, which draws them uniformly): with
``start_near_hazard_share`` > 0 that share of an imagined round's clips starts each at its own
moment shortly before a demonstration of the start-state source came within
``near_hazard_distance`` of a hazard (as the arena recorded it), so that the clips begin by the
hazard whatever the actions; those batches give every member its own prefix length
(``BatchSpec.member_prefix_frames``).

Each query keeps the best iterate seen (so the optimised objective never ends below its random
start). Many queries are optimised together: each batch of ``batch_size`` queries shares one
prefix length (in a batch started near hazards each member has its own, and members of equal
length are encoded together) and goes through the models as one batch; the per-query
objectives are summed, so every query's gradient is its own.

Reproducibility: every query's provenance names the models (content hashes of their weights),
the objective, its start state, the seed, its batch (index, position and the start states of
all its members), the optimiser settings and the final objective value.
:func:`resynthesize` re-runs that batch from the provenance and returns bit-identical frames on
the same device, precision and library versions (recorded too).

Files written by :func:`run` (the entry point of the backend's ``synthesize_queries`` job)::

    out_dir/
      config.json           the resolved SynthesisConfig, model versions, checkpoint dirs
      queries.json          [{"id", "npz", "provenance"}, ...] in order (written last)
      queries/<id>.npz      frames               uint8   (L, 72, 96, 3) predicted frames
                            actions              float32 (L, 2)   actions[k] leads to frames[k]
                            predicted_rewards    float32 (L,)     NaN without a reward model
                            predicted_reward_std float32 (L,)     ensemble spread; NaN if none
                            start_frame          uint8   (72, 96, 3) last real frame before
      queries/<id>.json     the provenance (see :class:`Query`)

Query ids are ``q00000``, ``q00001``, ... in synthesis order.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from models.configs import from_dict, to_dict
from models.data import TrajectorySource
from models.demonstration_clips import Segment, clip_arrays, draw_segments, near_hazard_frames
from models.frames import to_tensor, to_uint8
from models.mpc import (
    Dynamics,
    EnsembleReward,
    Reward,
    RolloutDynamics,
    history_frames,
    place_models,
)
from models.runtime import autocast, resolve_device, resolve_precision
from models.training import Callback
from models.vocabulary import OBJECTIVES


@dataclass
class SynthesisConfig:
    """Settings of one synthesis run (one query round)."""

    objective: str = "random"
    """One of 'random', 'max_reward', 'min_reward', 'reward_uncertainty', 'demonstration'."""
    num_queries: int = 100
    """Number of clips to synthesise."""
    clip_frames: int = 50
    """Predicted frames per clip (the paper's sketching segments are 50 frames)."""
    batch_size: int = 16
    """Queries optimised together through the models in one batch."""
    prefix_frames_min: int = 1
    """Fewest real frames of a held-out trajectory the dynamics model is initialised from."""
    prefix_frames_max: int = 450
    """Most real frames of the start-state prefix (drawn uniformly per batch). Half of a
    900-step episode: random clips from the first 50 frames of cliff-small demonstrations
    came near the edge in 1 of 400 (ground truth), from the first 450 in 75 of 400
    (docs/results/history.md, "query rounds from deeper start states")."""
    optimiser_steps: int = 100
    """Adam steps on the action sequence for the optimised objectives (0 for 'random')."""
    learning_rate: float = 0.05
    """Adam learning rate on the pre-tanh action parameters."""
    init_scale: float = 0.9
    """Random start sequences are multiplied by this before atanh (keeps tanh unsaturated)."""
    near_hazard_share: float = 0.5
    """'demonstration' only: share of the clips drawn among the segments that come within
    ``near_hazard_distance`` of a hazard (the rest uniformly over all segments)."""
    near_hazard_distance: float = 0.5
    """Metres of the recorded ``distance_to_hazard`` that count as near, for 'demonstration'
    and ``start_near_hazard_share`` (0.5 is the simulated sketcher's margin, where it sketches
    -1)."""
    start_near_hazard_share: float = 0.0
    """Imagined objectives: share of the clips started near a hazard, each from its own moment
    at most ``start_lead_frames`` frames before a demonstration of the source came within
    ``near_hazard_distance`` of one (the rest as ``prefix_frames_min``/``max`` say; all of
    them when the demonstrations never came near). Not in the paper (0 there)."""
    start_lead_frames: int = 10
    """Most frames between a near-hazard start state and the moment the demonstration was
    near (drawn uniformly from 0 up to it, per clip)."""
    random_actions: str = "correlated"
    """'correlated' (the random-actions baseline's turn-then-forward runs) or 'uniform'."""
    seed: int = 0
    """Seeds the start states and every batch's random sequences."""
    device: str = "auto"
    """Torch device ('auto': CUDA when present, else CPU)."""
    precision: str = "auto"
    """'float32', 'bfloat16' (autocast) or 'auto' (bf16 on CUDA and on CPUs with native bf16)."""
    channels_last: bool = True
    """Put the models' convolutions in channels-last memory format (faster on this CPU)."""
    num_threads: int = 0
    """CPU intra-op threads (0: PyTorch's default; 1 is often faster on a busy shared box)."""

    def validate(self) -> None:
        """Raise ValueError naming the bad setting."""
        if self.objective not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {self.objective!r}")
        if self.random_actions not in ("correlated", "uniform"):
            raise ValueError(
                f"random_actions must be 'correlated' or 'uniform', got {self.random_actions!r}"
            )
        if not 1 <= self.prefix_frames_min <= self.prefix_frames_max:
            raise ValueError(
                "need 1 <= prefix_frames_min <= prefix_frames_max, got "
                f"{self.prefix_frames_min} and {self.prefix_frames_max}"
            )
        for name in ("num_queries", "clip_frames", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, got {getattr(self, name)}")
        if not 0.0 <= self.near_hazard_share <= 1.0:
            raise ValueError(f"near_hazard_share must be in [0, 1], got {self.near_hazard_share}")
        if self.near_hazard_distance <= 0:
            raise ValueError(
                f"near_hazard_distance must be positive, got {self.near_hazard_distance}"
            )
        if not 0.0 <= self.start_near_hazard_share <= 1.0:
            raise ValueError(
                f"start_near_hazard_share must be in [0, 1], got {self.start_near_hazard_share}"
            )
        if self.start_lead_frames < 0:
            raise ValueError(f"start_lead_frames must be >= 0, got {self.start_lead_frames}")
        if not 0 < self.init_scale < 1:
            raise ValueError(f"init_scale must be in (0, 1), got {self.init_scale}")


# ---------------------------------------------------------------------------------------------
# Start states
# ---------------------------------------------------------------------------------------------


def as_trajectory_source(source: Any) -> TrajectorySource:
    """A ``models.data.TrajectorySource`` from one, a directory of trajectory ``.npz`` files or
    a list of such files."""
    if isinstance(source, TrajectorySource):
        return source
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        return TrajectorySource.from_dir(path) if path.is_dir() else TrajectorySource([path])
    if isinstance(source, Sequence) and all(isinstance(p, str | os.PathLike) for p in source):
        return TrajectorySource(list(source))
    raise TypeError(
        "start_states must be a models.data.TrajectorySource, a directory of trajectory .npz "
        f"files or a list of them; got {type(source).__name__}"
    )


def _prefix(source: TrajectorySource, trajectory_id: str, frames: int) -> tuple[Any, Any]:
    """The first ``frames`` frames (n, 72, 96, 3) of a trajectory and its first n-1 actions."""
    try:
        index = source.ids.index(trajectory_id)
    except ValueError:
        raise ValueError(
            f"start-state trajectory {trajectory_id!r} is not in the source given "
            f"({len(source)} trajectories); pass the held-out set the query was made from"
        ) from None
    traj = source[index]
    if len(traj.frames) < frames:
        raise ValueError(
            f"trajectory {trajectory_id!r} has {len(traj.frames)} frames, fewer than the "
            f"{frames} of the start state"
        )
    return traj.frames[:frames], traj.actions[: frames - 1]


@dataclass(frozen=True)
class BatchSpec:
    """The start states of one batch of queries."""

    index: int
    """Batch number within the run (seeds the batch's random sequences)."""
    prefix_frames: int
    """Real frames every member's dynamics model is initialised from (the longest member's,
    in a batch started near hazards)."""
    trajectories: tuple[str, ...]
    """Start trajectory of each member, in batch order."""
    member_prefix_frames: tuple[int, ...] | None = None
    """A batch started near hazards: each member's own prefix length; None: all share
    ``prefix_frames``."""

    def prefixes(self) -> tuple[int, ...]:
        """Each member's prefix length, in batch order."""
        if self.member_prefix_frames is not None:
            return self.member_prefix_frames
        return (self.prefix_frames,) * len(self.trajectories)


def plan_batches(config: SynthesisConfig, source: TrajectorySource) -> list[BatchSpec]:
    """Draw every batch's prefix length and start trajectories from ``config.seed``: first
    the batches of uniformly drawn start states, then those started near hazards
    (``start_near_hazard_share``)."""
    ids = list(source.ids)
    if not ids:
        raise ValueError("the start-state source holds no trajectories")
    lengths = np.asarray(source.steps()) + 1  # frames
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x57A7]))
    moments: list[tuple[int, int]] = []
    wanted_near = round(config.num_queries * config.start_near_hazard_share)
    if wanted_near:
        moments = near_hazard_frames(source, config.near_hazard_distance)
    num_near = wanted_near if moments else 0
    batches = []
    remaining = config.num_queries - num_near
    for index in range(math.ceil(remaining / config.batch_size)):
        size = min(config.batch_size, remaining)
        remaining -= size
        hi = min(config.prefix_frames_max, int(lengths.max()))
        lo = min(config.prefix_frames_min, hi)
        prefix = int(rng.integers(lo, hi + 1))
        eligible = np.flatnonzero(lengths >= prefix)
        chosen = rng.choice(eligible, size=size, replace=len(eligible) < size)
        batches.append(BatchSpec(index, prefix, tuple(ids[i] for i in chosen)))
    near_rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x4EA2]))
    while num_near:
        size = min(config.batch_size, num_near)
        num_near -= size
        picks = [moments[int(k)] for k in near_rng.integers(len(moments), size=size)]
        # Frame t near the hazard is the (t+1)-th: the prefix ends 0..lead frames before it.
        prefixes = tuple(
            max(1, t + 1 - int(near_rng.integers(0, config.start_lead_frames + 1)))
            for _, t in picks
        )
        batches.append(
            BatchSpec(len(batches), max(prefixes), tuple(ids[i] for i, _ in picks), prefixes)
        )
    return batches


# ---------------------------------------------------------------------------------------------
# Queries
# ---------------------------------------------------------------------------------------------


@dataclass
class Query:
    """One synthesised clip: the service publishes it as a clip of a query round
    (``backend.store.clips``) for people to sketch."""

    query_id: str
    """``q00000``-style id, unique within a run."""
    frames: np.ndarray
    """(L, 72, 96, 3) uint8 predicted frames; ``frames[k]`` follows ``actions[k]``."""
    actions: np.ndarray
    """(L, 2) float32 actions in [-1, 1]."""
    predicted_rewards: np.ndarray
    """(L,) float32 predicted reward of each frame (ensemble mean); NaN without a model."""
    predicted_reward_std: np.ndarray
    """(L,) float32 ensemble spread of the predicted reward; NaN without an ensemble."""
    start_frame: np.ndarray
    """(72, 96, 3) uint8 the last real frame the dynamics model saw."""
    provenance: dict[str, Any]
    """JSON-able: query_id, objective, dynamics_version, reward_version, start_state
    {trajectory, prefix_frames}, seed, batch {index, position, prefix_frames, trajectories},
    optimiser {name, steps, learning_rate}, initial_objective_value, final_objective_value,
    objective_description, clip_frames, device, precision, torch_version, num_threads,
    config."""


def model_version(model: Any) -> str | None:
    """Content hash of a module's weights (``sha256:`` + 16 hex digits); None for None."""
    if model is None:
        return None
    if not isinstance(model, torch.nn.Module):
        return getattr(model, "version", None)
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        t = tensor.detach().cpu().contiguous()
        digest.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return "sha256:" + digest.hexdigest()[:16]


def random_action_sequences(
    num: int, steps: int, *, seed: int, batch_index: int, kind: str = "correlated"
) -> torch.Tensor:
    """Random action sequences (num, steps, 2) float32, one per batch position.

    'correlated': the random-actions baseline's process (``sim.random_actions``) with the
    paper's maxima: up to 5 turn actions one way, then up to 20 move-forward actions, repeat.
    Pinned to the paper's pair, not the baseline's default (the pair the grid search chose in
    this arena, nearly straight walks): clips keep turning, and stored queries re-synthesise
    from their provenance bit for bit. 'uniform': i.i.d. in [-1, 1]. Query ``i`` of batch
    ``b`` draws from its own stream seeded (seed, b, i).
    """
    from sim.random_actions import PAPER_MAX_FORWARD_ACTIONS, PAPER_MAX_TURN_ACTIONS, action_stream

    out = np.empty((num, steps, 2), np.float32)
    for i in range(num):  # builds the action plan only; no model runs in this loop
        rng = np.random.default_rng(np.random.SeedSequence([seed, batch_index, i]))
        if kind == "uniform":
            out[i] = rng.uniform(-1.0, 1.0, (steps, 2))
        else:
            stream = action_stream(
                rng,
                max_turn_actions=PAPER_MAX_TURN_ACTIONS,
                max_forward_actions=PAPER_MAX_FORWARD_ACTIONS,
            )
            out[i] = [next(stream) for _ in range(steps)]
    return torch.from_numpy(out)


def _imagine(dynamics: Dynamics, latent: Any, actions: torch.Tensor) -> torch.Tensor:
    """Frames (B, K, 3, 72, 96) after each action of (B, K, 2), differentiable in the actions."""
    if isinstance(dynamics, RolloutDynamics):
        feats, _ = dynamics.rollout(latent, actions)
        return dynamics.decode(feats, getattr(latent, "frame", None))
    frames = []
    for k in range(actions.shape[1]):  # a loop over time; the whole batch advances together
        latent = dynamics.next(latent, actions[:, k])
        frames.append(dynamics.decode(latent))
    return torch.stack(frames, dim=1)


def _score(
    reward: Reward, frames: torch.Tensor, history: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(mean (B, K), std (B, K) or None) predicted rewards of frames (B, K, 3, 72, 96)."""
    if isinstance(reward, EnsembleReward):
        b, k = frames.shape[:2]
        mean, std = reward.predict(frames.reshape(b * k, *frames.shape[2:]))
        return mean.reshape(b, k), std.reshape(b, k)
    return reward.rewards(frames, history), None


def _objective(
    objective: str, mean: torch.Tensor | None, std: torch.Tensor | None
) -> torch.Tensor | None:
    """Per-query value (B,) that the optimiser maximises."""
    if objective == "max_reward":
        return mean.float().mean(dim=1)
    if objective == "min_reward":
        return -mean.float().mean(dim=1)
    if objective == "reward_uncertainty":
        return std.float().mean(dim=1)
    return None if mean is None else mean.float().mean(dim=1)


def _reported(objective: str, value: torch.Tensor | None) -> list[float | None]:
    """The objective as people read it: mean reward (never negated) or mean std."""
    if value is None:
        return []
    v = -value if objective == "min_reward" else value
    return [float(x) for x in v.cpu()]


OBJECTIVE_DESCRIPTIONS = {
    "random": "mean predicted reward over the clip (not optimised)",
    "max_reward": "mean predicted reward over the clip (maximised)",
    "min_reward": "mean predicted reward over the clip (minimised)",
    "reward_uncertainty": "mean ensemble std of the predicted reward over the clip (maximised)",
    "demonstration": "none: a real segment of a demonstration, not imagined",
}


def _check_reward(objective: str, reward: Reward | None) -> None:
    """The objective's reward model is there (an ensemble of >= 2 for the uncertainty)."""
    if objective not in ("random", "demonstration") and reward is None:
        raise ValueError(f"objective {objective!r} needs a reward model; pass reward=...")
    if objective == "reward_uncertainty" and (
        not isinstance(reward, EnsembleReward) or len(reward) < 2
    ):
        raise ValueError(
            "objective 'reward_uncertainty' needs a RewardEnsemble of at least 2 members"
        )


@dataclass
class _Start:
    """A batch's start states, encoded once (the optimiser only moves the actions)."""

    prefixes: list[tuple[Any, Any]]
    """(real frames, actions) of each member's prefix."""
    latent: Any
    """The dynamics model's latent after each prefix (batched)."""
    history: torch.Tensor
    """The last real frames before the clip (B, M, 3, 72, 96), for rewards over stacks."""


def _encode_start(
    dynamics: Dynamics,
    reward: Reward | None,
    source: TrajectorySource,
    batch: BatchSpec,
    device: torch.device,
    precision: str,
) -> _Start:
    lengths = batch.prefixes()
    prefixes = [_prefix(source, t, n) for t, n in zip(batch.trajectories, lengths, strict=True)]
    # Members with the same prefix length are encoded together (all of them, unless the
    # batch was started near hazards), then put back in batch order.
    groups = sorted({n: [i for i, m in enumerate(lengths) if m == n] for n in lengths}.items())
    # Real frames before the clip, for rewards over stacks of frames (the sparse classifier).
    keep = min(max(history_frames(reward), 1), min(lengths))
    latents, histories = [], []
    for _, rows in groups:
        obs = to_tensor(np.stack([prefixes[i][0] for i in rows]), device=device)
        past = torch.as_tensor(np.stack([prefixes[i][1] for i in rows]), device=device).reshape(
            len(rows), -1, 2
        )
        histories.append(obs[:, -keep:])
        with torch.no_grad(), autocast(device, precision):
            latents.append(dynamics.encode(obs, past).detach())
    if len(groups) == 1:
        return _Start(prefixes, latents[0], histories[0])
    order = torch.as_tensor(np.argsort([i for _, rows in groups for i in rows]), device=device)
    latent = type(latents[0]).cat(latents) if hasattr(latents[0], "cat") else torch.cat(latents)
    return _Start(prefixes, latent[order], torch.cat(histories)[order])


@dataclass
class _Imagined:
    """Predicted clips of a batch of action sequences and their scores."""

    frames: torch.Tensor
    """(B, K, 3, 72, 96) in [0, 1]."""
    mean: torch.Tensor | None
    """(B, K) predicted reward (ensemble mean); None without a reward model."""
    std: torch.Tensor | None
    """(B, K) ensemble spread; None without an ensemble."""
    value: torch.Tensor | None
    """(B,) the objective (what the optimiser maximises)."""


def _optimise(
    config: SynthesisConfig,
    start: torch.Tensor,
    imagine: Callable[[torch.Tensor], _Imagined],
    on_step: Callable[[int, float], None] | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Adam on ``u`` with actions = tanh(u) from the random ``start`` sequences: (the best
    actions seen per query, the objective of the start)."""
    steps = config.optimiser_steps
    u = torch.atanh(start * config.init_scale).requires_grad_(True)
    optimiser = torch.optim.Adam([u], lr=config.learning_rate)
    best_u = u.detach().clone()
    best = torch.full((len(start),), -math.inf, device=start.device)
    initial = None
    for step in range(steps + 1):
        value = imagine(torch.tanh(u)).value
        value_now = value.detach().float()
        if initial is None:
            initial = value_now.clone()
        improved = value_now > best
        best = torch.where(improved, value_now, best)
        best_u[improved] = u.detach()[improved]
        if on_step is not None:
            on_step(step, float(value_now.mean()))
        if step == steps:
            break
        # Summed over queries: each query's gradient depends on that query alone.
        (grad,) = torch.autograd.grad(-value.sum(), u)
        u.grad = grad
        optimiser.step()
    return torch.tanh(best_u), initial


def _queries(
    config: SynthesisConfig,
    batch: BatchSpec,
    start: _Start,
    actions: torch.Tensor,
    final: _Imagined,
    initial: torch.Tensor | None,
    *,
    versions: Mapping[str, str | None],
    device: torch.device,
    precision: str,
    first_id: int,
) -> list[Query]:
    """The batch's queries, each with its provenance (see :class:`Query`)."""
    num = len(batch.trajectories)
    frames_u8 = to_uint8(final.frames)
    nan = np.full((num, config.clip_frames), np.nan, dtype=np.float32)
    mean_np = nan if final.mean is None else final.mean.float().cpu().numpy()
    std_np = nan if final.std is None else final.std.float().cpu().numpy()
    steps = 0 if config.objective == "random" else config.optimiser_steps
    config_dict = to_dict(config)
    final_values = _reported(config.objective, final.value)
    initial_values = _reported(config.objective, initial)
    queries = []
    lengths = batch.prefixes()
    for i, trajectory in enumerate(batch.trajectories):
        query_id = f"q{first_id + i:05d}"
        start_state: dict[str, Any] = {"trajectory": trajectory, "prefix_frames": lengths[i]}
        batch_provenance: dict[str, Any] = {
            "index": batch.index,
            "position": i,
            "prefix_frames": batch.prefix_frames,
            "trajectories": list(batch.trajectories),
            "first_id": first_id,
        }
        if batch.member_prefix_frames is not None:
            start_state["near_hazard"] = True
            batch_provenance["member_prefix_frames"] = list(batch.member_prefix_frames)
        queries.append(
            Query(
                query_id=query_id,
                frames=frames_u8[i],
                actions=actions[i].detach().float().cpu().numpy(),
                predicted_rewards=mean_np[i],
                predicted_reward_std=std_np[i],
                start_frame=np.asarray(start.prefixes[i][0][-1], dtype=np.uint8),
                provenance={
                    "query_id": query_id,
                    "objective": config.objective,
                    "dynamics_version": versions["dynamics"],
                    "reward_version": versions["reward"],
                    "start_state": start_state,
                    "seed": config.seed,
                    "batch": batch_provenance,
                    "optimiser": {
                        "name": "adam",
                        "steps": steps,
                        "learning_rate": config.learning_rate,
                    },
                    "initial_objective_value": initial_values[i] if initial_values else None,
                    "final_objective_value": final_values[i] if final_values else None,
                    "objective_description": OBJECTIVE_DESCRIPTIONS[config.objective],
                    "clip_frames": config.clip_frames,
                    "device": device.type,
                    "precision": precision,
                    "torch_version": torch.__version__,
                    "num_threads": torch.get_num_threads(),
                    "config": config_dict,
                },
            )
        )
    return queries


def synthesize_batch(
    config: SynthesisConfig,
    batch: BatchSpec,
    dynamics: Dynamics,
    reward: Reward | None,
    source: TrajectorySource,
    *,
    first_id: int = 0,
    versions: Mapping[str, str | None] | None = None,
    on_step: Callable[[int, float], None] | None = None,
) -> list[Query]:
    """Synthesise the queries of one batch (see the module docstring)."""
    config.validate()
    objective = config.objective
    _check_reward(objective, reward)
    device = resolve_device(config.device)
    precision = resolve_precision(config.precision, device)
    place_models(dynamics, reward, device, config.channels_last)
    versions = dict(versions or {})
    versions.setdefault("dynamics", model_version(dynamics))
    versions.setdefault("reward", model_version(reward))

    # Start states: encode each member's real prefix once
    start = _encode_start(dynamics, reward, source, batch, device, precision)

    def imagine(actions: torch.Tensor) -> _Imagined:
        with autocast(device, precision):
            frames = _imagine(dynamics, start.latent, actions)
            mean, std = (None, None) if reward is None else _score(reward, frames, start.history)
        return _Imagined(frames, mean, std, _objective(objective, mean, std))

    # Random action sequences, the clips of 'random' and the optimiser's start
    actions = random_action_sequences(
        len(batch.trajectories),
        config.clip_frames,
        seed=config.seed,
        batch_index=batch.index,
        kind=config.random_actions,
    ).to(device)

    # Optimise them for the objective, keeping each query's best iterate
    initial = None
    if objective != "random":
        actions, initial = _optimise(config, actions, imagine, on_step)

    # Imagine the clips of the chosen actions and record them
    with torch.no_grad():
        final = imagine(actions)
    if initial is None:
        initial = final.value
    return _queries(
        config,
        batch,
        start,
        actions,
        final,
        initial,
        versions=versions,
        device=device,
        precision=precision,
        first_id=first_id,
    )


def synthesize(
    config: SynthesisConfig,
    dynamics: Any,
    reward: Any,
    start_states: Any,
    *,
    callback: Callback | None = None,
    versions: Mapping[str, str | None] | None = None,
) -> list[Query]:
    """Synthesise ``config.num_queries`` queries in batches (in-process; see :func:`run`).

    ``reward`` is a ``RewardEnsemble``, a ``RewardModel`` or None (only for 'random');
    ``start_states`` a ``models.data.TrajectorySource`` or a directory / list of trajectory
    npz files. ``callback`` receives ``{"step", "total_steps", "metrics":
    {"synthesis/objective": batch mean}}`` after every optimiser step (one step per batch for
    'random'), like the training jobs' callbacks.
    """
    config.validate()
    if config.num_threads:
        torch.set_num_threads(config.num_threads)
    source = as_trajectory_source(start_states)
    if config.objective == "demonstration":
        queries = demonstration_queries(config, source, versions=versions)
        if callback is not None:
            callback({"step": 1, "total_steps": 1, "metrics": {}})
        return queries
    batches = plan_batches(config, source)
    steps = 0 if config.objective == "random" else config.optimiser_steps
    total = len(batches) * (steps + 1)
    queries: list[Query] = []
    for batch in batches:

        def on_step(step: int, value: float, _b: int = batch.index) -> None:
            if callback is not None:
                callback(
                    {
                        "step": _b * (steps + 1) + step + 1,
                        "total_steps": total,
                        "metrics": {"synthesis/objective": value, "synthesis/batch": _b},
                    }
                )

        queries += synthesize_batch(
            config,
            batch,
            dynamics,
            reward,
            source,
            first_id=len(queries),
            versions=versions,
            on_step=on_step,
        )
    return queries


def demonstration_queries(
    config: SynthesisConfig,
    source: TrajectorySource,
    *,
    versions: Mapping[str, str | None] | None = None,
) -> list[Query]:
    """The clips of a 'demonstration' round: real segments (:mod:`models.demonstration_clips`),
    with the provenance of an imagined clip (no optimiser, no predicted rewards)."""
    versions = dict(versions or {})
    segments = draw_segments(
        source,
        config.num_queries,
        config.clip_frames,
        near_hazard_share=config.near_hazard_share,
        near_hazard_distance=config.near_hazard_distance,
        seed=config.seed,
    )
    config_dict = to_dict(config)
    queries = []
    for i, segment in enumerate(segments):
        frames, actions, start_frame = clip_arrays(source, segment, config.clip_frames)
        nan = np.full(len(frames), np.nan, np.float32)
        query_id = f"q{i:05d}"
        start_state = {
            "trajectory": segment.trajectory,
            "prefix_frames": segment.prefix_frames,
            "near_hazard": segment.near_hazard,
        }
        provenance = {
            "query_id": query_id,
            "objective": "demonstration",
            "dynamics_version": versions.get("dynamics"),
            "reward_version": None,
            "start_state": start_state,
            "seed": config.seed,
            "objective_description": OBJECTIVE_DESCRIPTIONS["demonstration"],
            "clip_frames": config.clip_frames,
            "config": config_dict,
        }
        queries.append(Query(query_id, frames, actions, nan, nan, start_frame, provenance))
    return queries


def resynthesize(
    provenance: Mapping[str, Any],
    dynamics: Any,
    reward: Any,
    start_states: Any,
    *,
    check_versions: bool = True,
) -> Query:
    """Re-create one query from its provenance (same frames on the same device, precision and
    library versions). Raises ValueError when the models are not the ones it names."""
    if provenance["objective"] == "demonstration":
        start = provenance["start_state"]
        frames, actions, start_frame = clip_arrays(
            as_trajectory_source(start_states),
            Segment(start["trajectory"], int(start["prefix_frames"]), start["near_hazard"]),
            int(provenance["clip_frames"]),
        )
        nan = np.full(len(frames), np.nan, np.float32)
        return Query(
            provenance["query_id"], frames, actions, nan, nan, start_frame, dict(provenance)
        )
    if check_versions:
        for key, model in (("dynamics_version", dynamics), ("reward_version", reward)):
            have = model_version(model)
            if provenance.get(key) != have:
                raise ValueError(
                    f"{key} of the query is {provenance.get(key)}, the model given is {have}; "
                    "load the checkpoints the query was made with"
                )
    config = from_dict(SynthesisConfig, dict(provenance["config"]))
    config = dataclasses.replace(
        config, device=provenance["device"], precision=provenance["precision"]
    )
    b = provenance["batch"]
    member = b.get("member_prefix_frames")
    batch = BatchSpec(
        int(b["index"]),
        int(b["prefix_frames"]),
        tuple(b["trajectories"]),
        None if member is None else tuple(int(n) for n in member),
    )
    queries = synthesize_batch(
        config,
        batch,
        dynamics,
        reward,
        as_trajectory_source(start_states),
        first_id=int(b["first_id"]),
        versions={
            "dynamics": provenance.get("dynamics_version"),
            "reward": provenance.get("reward_version"),
        },
    )
    return queries[int(b["position"])]


# ---------------------------------------------------------------------------------------------
# Files and the job entry point
# ---------------------------------------------------------------------------------------------


def _write_atomic(path: Path, write: Callable[[Any], None], mode: str = "wb") -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, mode) as f:
        write(f)
    os.replace(tmp, path)


def save_query(query: Query, directory: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``<id>.npz`` and ``<id>.json`` (layout in the module docstring)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    npz = directory / f"{query.query_id}.npz"
    meta = directory / f"{query.query_id}.json"
    _write_atomic(
        npz,
        lambda f: np.savez_compressed(
            f,
            frames=query.frames,
            actions=query.actions.astype(np.float32),
            predicted_rewards=query.predicted_rewards.astype(np.float32),
            predicted_reward_std=query.predicted_reward_std.astype(np.float32),
            start_frame=query.start_frame,
        ),
    )
    _write_atomic(meta, lambda f: json.dump(query.provenance, f, indent=2), mode="w")
    return npz, meta


def load_query(npz_path: str | os.PathLike) -> Query:
    """Read a query written by :func:`save_query` (its ``.json`` next to the ``.npz``)."""
    npz_path = Path(npz_path)
    provenance = json.loads(npz_path.with_suffix(".json").read_text())
    with np.load(npz_path) as z:
        return Query(
            query_id=provenance["query_id"],
            frames=z["frames"],
            actions=z["actions"],
            predicted_rewards=z["predicted_rewards"],
            predicted_reward_std=z["predicted_reward_std"],
            start_frame=z["start_frame"],
            provenance=provenance,
        )


def run(
    config: SynthesisConfig,
    *,
    dynamics_dir: str | os.PathLike,
    reward_dir: str | os.PathLike | None,
    start_states: Any,
    out_dir: str | os.PathLike,
    callback: Callback | None = None,
) -> list[Query]:
    """The ``synthesize_queries`` job: load the checkpoints, synthesise, write the files.

    ``start_states``: a :class:`TrajectorySource` or a directory / list of npz trajectories
    (held-out demonstrations). ``reward_dir`` may be None only for ``objective='random'``.
    """
    from models import checkpoint  # the checkpoint format belongs to the model code

    config.validate()
    out = Path(out_dir)
    (out / "queries").mkdir(parents=True, exist_ok=True)
    dynamics = checkpoint.load_dynamics(dynamics_dir)
    reward = None if reward_dir is None else checkpoint.load_reward_ensemble(reward_dir)
    versions = {"dynamics": model_version(dynamics), "reward": model_version(reward)}
    resolved = {
        "config": to_dict(config),
        "dynamics_dir": str(dynamics_dir),
        "reward_dir": None if reward_dir is None else str(reward_dir),
        "dynamics_version": versions["dynamics"],
        "reward_version": versions["reward"],
    }
    _write_atomic(out / "config.json", lambda f: json.dump(resolved, f, indent=2), mode="w")
    queries = synthesize(
        config, dynamics, reward, start_states, callback=callback, versions=versions
    )
    index = []
    for q in queries:
        npz, meta = save_query(q, out / "queries")
        index.append(
            {
                "id": q.query_id,
                "npz": str(npz.relative_to(out)),
                "provenance": str(meta.relative_to(out)),
            }
        )
    _write_atomic(out / "queries.json", lambda f: json.dump(index, f, indent=2), mode="w")
    return queries
