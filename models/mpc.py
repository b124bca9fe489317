"""Model predictive control in the learned simulator: the ReQueST agent.

This follows the paper's appendix "Model predictive control" exactly, with every number a
setting of :class:`MPCConfig`:

1. Sample ``num_samples=128`` action sequences of ``horizon=100`` steps. Each is a random
   number (0..100, both ends included) of 'turn left' or 'turn right' actions (one direction per
   sequence), then 'move forward' for the rest (:func:`sample_action_sequences`).
2. Initialise the dynamics model's latent state by encoding the real episode's history of
   observations and actions, and imagine all 128 rollouts *as one batch*: ``next`` ->
   ``decode`` -> reward model, one batched call per step (on the GPU when there is one).
   Sequences that share an action prefix share its imagined states, which are computed once
   (:func:`prefix_tree`; ``share_prefixes``): the appendix's sequences all begin with the same
   turns, so only about 40% of the 128 x 100 frames are distinct. The rollouts and scores are
   the same as imagining every sequence separately, at 2-3x less work.
3. Add the programmatic bonus of the paper's section "Programmatic reward bonus"
   (:func:`reward_bonus`) and score each sequence by its discounted return (``discount=0.99``).
4. Execute the first ``replan_every=50`` actions of the best sequence in the real arena, then
   replan.

:class:`MPCPlanner` is the planner (one :meth:`MPCPlanner.plan` per replan, its loop written as
the steps above); :class:`MPCAgent` wraps it behind the ``sim`` agent protocol
(``reset(seed)``, ``act(observation, info)``), keeping the episode's observation history
itself.

Known weakness, kept as in the paper: the bonus is a pattern on the *predicted reward*, not on
apples. Turning sharply away from an apple also makes the predicted reward fall from >= 0.7 to
<= 0.1 within a few frames, so it earns the same +100 ("Reward bonus hacking" in the appendix
"Understanding agent failures"): the planner can prefer looking at an apple, turning away and
looking back, over eating it. ``tests/models/test_mpc.py`` pins this behaviour rather than hiding
it. Counterfactual rollouts (``MPCConfig.counterfactuals``) are the paper's tool to see it
happen.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from models.frames import to_tensor, to_uint8
from models.runtime import autocast, resolve_device, resolve_precision

FORWARD = 0
"""Index of the forward(+)/backward(-) component of an action."""
TURN = 1
"""Index of the turn left(+)/right(-) component of an action."""


@dataclass
class MPCConfig:
    """Settings of the MPC agent; the defaults are the paper's."""

    num_samples: int = 128
    """Action sequences sampled and imagined per replan (N_samples)."""
    horizon: int = 100
    """Steps per imagined rollout (N_plan)."""
    replan_every: int = 50
    """Actions of the best sequence executed in the real arena before replanning (N_replan)."""
    discount: float = 0.99
    """Discount of the predicted return."""
    bonus: float = 100.0
    """Programmatic bonus added when the predicted reward rises then drops (0 disables it)."""
    bonus_high: float = 0.7
    """The predicted reward must reach at least this ('close to an apple') ..."""
    bonus_low: float = 0.1
    """... and then drop to at most this ('the apple disappeared') ..."""
    bonus_window: int = 15
    """... at most this many steps after it was last at least ``bonus_high``."""
    turn_magnitude: float = 1.0
    """Size of the turn component of a 'turn left' / 'turn right' action."""
    forward_magnitude: float = 1.0
    """Size of the forward component of a 'move forward' action."""
    max_history: int | None = None
    """Most recent real frames fed to the encoder (None: the whole episode, as the paper)."""
    device: str = "auto"
    """Torch device for the models ('auto': CUDA when present, else CPU)."""
    precision: str = "auto"
    """'float32', 'bfloat16' (autocast) or 'auto' (bfloat16 on CUDA and on CPUs with native
    bf16 such as AVX-512 BF16, float32 otherwise)."""
    share_prefixes: bool = True
    """Imagine a state shared by several sequences (the same action prefix) once: the same
    returns with about 40% of the decodes for the appendix's sequences."""
    channels_last: bool = True
    """Put the models' convolutions in channels-last memory format (several times faster
    transposed convolutions with oneDNN on this CPU, and faster with cuDNN)."""
    counterfactuals: int = 0
    """Best candidates per replan kept with their predicted frames for debugging (0: none)."""
    replan_below: float | None = None
    """Replan at once, before the scheduled replan, when the reward model's prediction on the
    newest *real* frame falls below this (None: only every ``replan_every`` steps, as the
    paper). Not in the paper: the `small` preset's learned simulator does not draw the cliff
    edge coming closer as the agent walks, so a plan into it looks safe in imagination while
    the real frames already show the danger (docs/results/learned-simulator-runs.md, the
    2026-12-20 cliff run, "Why it falls")."""
    warp_only: bool = False
    """Imagine with the dynamics model's warps of the last observed frame alone (its decoded
    image out of the blend; ``DynamicsModel.set_warp_only``). Not in the paper: the `small`
    preset's trained blend erases objects 25 steps ahead, its warps keep them
    (docs/results/learned-simulator-runs.md, "What a warp of the last observed frame can
    show"). Needs a model with the skip path."""
    replan_gap: int = 10
    """Fewest real steps between a replan and one that ``replan_below`` starts."""
    max_turn_steps: int | None = None
    """Most turn steps at the start of a sampled sequence (None: up to the horizon, as the
    appendix). Not in the paper: the `small` preset's learned simulator stops turning the
    imagined view after 10-20 turn steps (docs/results/learned-simulator-runs.md, "Warps
    only against the trained blend"), so longer turns are imagined as if they were short."""


# ---------------------------------------------------------------------------------------------
# What the planner needs from the learned models
# ---------------------------------------------------------------------------------------------


@runtime_checkable
class Dynamics(Protocol):
    """The part of ``models.dynamics.DynamicsModel`` the planner uses. Its latent must support
    ``latent[rows]`` with a LongTensor of rows (``models.dynamics.Latent`` does, keeping the
    last observed frame of a model with a frame skip path beside the LSTM state)."""

    def encode(self, observations: torch.Tensor, actions: torch.Tensor) -> Any:
        """(B, T, 3, 72, 96), (B, T-1, 2) -> latent for the last observation."""
        raise NotImplementedError("encode(observations (B,T,3,72,96), actions (B,T-1,2))")

    def next(self, latent: Any, action: torch.Tensor) -> Any:
        """latent, (B, 2) -> latent one step later."""
        raise NotImplementedError("next(latent, action (B,2)) -> latent")

    def decode(self, latent: Any) -> torch.Tensor:
        """latent -> predicted frames (B, 3, 72, 96) in [0, 1]."""
        raise NotImplementedError("decode(latent) -> (B,3,72,96)")


@runtime_checkable
class Reward(Protocol):
    """The reward interface shared by ``models.reward.RewardModel``, ``RewardEnsemble`` (its
    mean) and ``models.sparse_reward.SparseRewardClassifier`` (its expected value)."""

    def rewards(self, frames: torch.Tensor, history: torch.Tensor | None = None) -> torch.Tensor:
        """frames (B, K, 3, 72, 96), history (B, M, 3, 72, 96) of frames just before -> (B, K)."""
        raise NotImplementedError(
            "rewards(frames (B,K,3,72,96), history (B,M,3,72,96) | None) -> (B,K)"
        )


@runtime_checkable
class RolloutDynamics(Dynamics, Protocol):
    """A :class:`Dynamics` that also imagines several steps in one call, as
    ``models.dynamics.DynamicsModel`` does (query synthesis uses it when it is there)."""

    def rollout(self, latent: Any, actions: torch.Tensor) -> tuple[torch.Tensor, Any]:
        """latent, actions (B, K, 2) -> (features (B, K, D) to decode, final latent)."""
        raise NotImplementedError("rollout(latent, actions (B,K,2)) -> (features, latent)")

    def decode(self, latent: Any, frame: torch.Tensor | None = None) -> torch.Tensor:
        """latent or features (..., D) [+ the last observed frame] -> (..., 3, 72, 96)."""
        raise NotImplementedError("decode(latent | features (...,D), frame=None)")


@runtime_checkable
class EnsembleReward(Reward, Protocol):
    """A :class:`Reward` made of members, with their mean and spread
    (``models.reward.RewardEnsemble``)."""

    def __len__(self) -> int:
        """Number of members."""
        raise NotImplementedError("__len__() -> number of members")

    def predict(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames (B, 3, 72, 96) -> (mean (B,), std (B,)) over members."""
        raise NotImplementedError("predict(frames (B,3,72,96)) -> (mean (B,), std (B,))")


@runtime_checkable
class ChannelsLast(Protocol):
    """A model that stores (and feeds) its convolutions channels-last on request."""

    def use_channels_last(self, enabled: bool = True) -> Any:
        """Switch channels-last convolutions on (or off); returns the model."""
        raise NotImplementedError("use_channels_last(enabled=True) -> model")


def place_models(
    dynamics: Dynamics, reward: Reward | None, device: torch.device, channels_last: bool
) -> None:
    """Put the models in eval mode on ``device`` and, with ``channels_last``, in channels-last
    memory format (the dynamics model feeding its convolutions channels-last too)."""
    for module in (dynamics, reward):
        if isinstance(module, torch.nn.Module):
            module.to(device).eval()
            if channels_last:
                module.to(memory_format=torch.channels_last)
    if channels_last and isinstance(dynamics, ChannelsLast):
        dynamics.use_channels_last()


def history_frames(reward: Any) -> int:
    """How many frames before the scored one a reward function reads (0 for per-frame models,
    ``stack - 1`` for the sparse classifier over stacks of frames)."""
    stack = getattr(reward, "frame_stack", None)
    if stack is None:
        stack = getattr(getattr(reward, "config", None), "stack", 1)
    return max(int(stack) - 1, 0)


# ---------------------------------------------------------------------------------------------
# The pieces of one replan, each testable on its own
# ---------------------------------------------------------------------------------------------


def sample_action_sequences(
    num: int,
    horizon: int,
    *,
    generator: torch.Generator,
    turn_magnitude: float = 1.0,
    forward_magnitude: float = 1.0,
    max_turn_steps: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The appendix's random action sequences.

    Each sequence turns for ``n`` steps (``n`` uniform in 0..horizon, both included; in
    0..``max_turn_steps`` where that is set) in one random direction, then moves forward for
    ``horizon - n`` steps.

    Returns ``(sequences (num, horizon, 2) float32, turn_steps (num,) int64,
    direction (num,) float32 of +1 left / -1 right)``, all on the CPU (sampled there so a seed
    gives the same sequences on every device).
    """
    most = horizon if max_turn_steps is None else min(horizon, max_turn_steps)
    if most < 0:
        raise ValueError(f"max_turn_steps must be at least 0, got {max_turn_steps}")
    turn_steps = torch.randint(0, most + 1, (num,), generator=generator)
    direction = torch.randint(0, 2, (num,), generator=generator).float() * 2.0 - 1.0
    turning = torch.arange(horizon)[None, :] < turn_steps[:, None]
    sequences = torch.zeros(num, horizon, 2)
    sequences[..., TURN] = torch.where(turning, direction[:, None] * turn_magnitude, 0.0)
    sequences[..., FORWARD] = torch.where(turning, 0.0, forward_magnitude)
    return sequences, turn_steps, direction


def reward_bonus(
    rewards: torch.Tensor,
    *,
    high: float = 0.7,
    low: float = 0.1,
    window: int = 15,
    bonus: float = 100.0,
) -> torch.Tensor:
    """The paper's programmatic reward bonus, for a batch of predicted-reward sequences.

    ``rewards (N, K) -> bonuses (N, K)``: ``bonus`` at step ``k`` when ``rewards[k] <= low`` and
    the reward was ``>= high`` at some step in ``k - window .. k - 1`` since the last bonus.
    Meant as "close to an apple, then the apple vanished because it was eaten". Each rise can
    pay out once; the next bonus needs a new step at ``>= high``. Measuring the window from the
    *last* high step (not the first) means approaching an apple slowly still counts.

    Known weakness (paper, "Reward bonus hacking"): the pattern does not say *why* the reward
    fell. Turning sharply away from an apple makes it drop just as fast, so it earns the same
    bonus, and looking back and away again earns it again.
    """
    if rewards.ndim != 2:
        raise ValueError(f"expected predicted rewards of shape (N, K), got {tuple(rewards.shape)}")
    r = rewards.detach().float()
    num, steps = r.shape
    out = torch.zeros_like(r)
    never = -(window + 1)
    last_high = torch.full((num,), never, dtype=torch.long, device=r.device)
    for k in range(steps):  # a loop over time; every rollout advances together
        fires = (r[:, k] <= low) & (k - last_high <= window)
        out[:, k] = fires.float() * bonus
        last_high = torch.where(fires, torch.full_like(last_high, never), last_high)
        last_high = torch.where(r[:, k] >= high, torch.full_like(last_high, k), last_high)
    return out


def prefix_tree(sequences: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """The distinct action prefixes of N sequences (N, K, 2), step by step.

    Entry k is ``(parents (M_k,), actions (M_k, 2), members (N,))``: the M_k distinct prefixes
    of length k+1 are node m = node ``parents[m]`` of step k-1 (the single root before step 0)
    followed by ``actions[m]``; sequence n is at node ``members[n]``.
    """
    num, steps, _ = sequences.shape
    node = torch.zeros(num, dtype=torch.long)
    tree = []
    for k in range(steps):  # bookkeeping on N small rows per step, no model involved
        keys = torch.cat([node[:, None].to(sequences.dtype), sequences[:, k]], dim=1)
        unique, members = torch.unique(keys, dim=0, return_inverse=True)
        tree.append((unique[:, 0].long(), unique[:, 1:].contiguous(), members))
        node = members
    return tree


def discounted_returns(rewards: torch.Tensor, discount: float) -> torch.Tensor:
    """(N, K) per-step rewards -> (N,) sum over k of discount**k * rewards[:, k]."""
    weights = discount ** torch.arange(rewards.shape[1], dtype=torch.float64)
    return (rewards.double() * weights.to(rewards.device)).sum(dim=1).float()


# ---------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------


@dataclass
class Counterfactual:
    """One candidate of a replan, kept for debugging ("Examining counterfactual rollouts")."""

    rank: int
    """0 is the chosen sequence, 1 the runner-up, ..."""
    index: int
    """Index of the sequence among the sampled ones."""
    predicted_return: float
    """Discounted predicted reward plus bonus."""
    actions: np.ndarray
    """(horizon, 2) float32."""
    predicted_rewards: np.ndarray
    """(horizon,) float32, without the bonus."""
    bonuses: np.ndarray
    """(horizon,) float32."""
    frames: np.ndarray
    """(horizon, 72, 96, 3) uint8 predicted frames."""


@dataclass
class Plan:
    """The outcome of one replan."""

    actions: np.ndarray
    """(replan_every, 2) float32: the first actions of the best sequence, to execute."""
    best_index: int
    """Index of the chosen sequence."""
    sequences: np.ndarray
    """(num_samples, horizon, 2) float32: every sampled sequence."""
    predicted_rewards: np.ndarray
    """(num_samples, horizon) float32: reward model outputs along every rollout."""
    bonuses: np.ndarray
    """(num_samples, horizon) float32: programmatic bonus along every rollout."""
    returns: np.ndarray
    """(num_samples,) float32: discounted predicted return of every sequence."""
    step: int = 0
    """Real-episode step at which the plan was made."""
    triggered: bool = False
    """Made before its schedule because the newest real frame looked dangerous
    (``MPCConfig.replan_below``)."""
    counterfactuals: list[Counterfactual] = field(default_factory=list)
    """The best ``MPCConfig.counterfactuals`` candidates with their frames (best first)."""


class MPCPlanner:
    """Sampling-based MPC over a dynamics model and a reward model.

    ``dynamics`` follows ``models.dynamics.DynamicsModel`` (``encode``, ``next``, ``decode``);
    ``reward`` is anything with :class:`Reward`'s ``rewards(frames, history)``: a reward model,
    a reward ensemble (its mean) or the sparse classifier. Modules are put in eval mode, moved
    to ``config.device`` and (``config.channels_last``) to channels-last memory format.
    """

    def __init__(self, dynamics: Dynamics, reward: Reward, config: MPCConfig | None = None) -> None:
        self.config = config or MPCConfig()
        if not 1 <= self.config.replan_every <= self.config.horizon:
            raise ValueError(
                f"replan_every must be in 1..horizon ({self.config.horizon}), "
                f"got {self.config.replan_every}"
            )
        self.device = resolve_device(self.config.device)
        self.precision = resolve_precision(self.config.precision, self.device)
        self.dynamics = dynamics
        self.reward = reward
        self.history_frames = history_frames(reward)
        if self.config.replan_below is not None and self.history_frames:
            raise ValueError(
                "replan_below scores the newest real frame alone; this reward model reads "
                f"{self.history_frames} frames of history (the sparse classifier): set it to None"
            )
        if self.config.replan_gap < 1:
            raise ValueError(f"replan_gap must be at least 1, got {self.config.replan_gap}")
        if self.config.max_turn_steps is not None and self.config.max_turn_steps < 0:
            raise ValueError(f"max_turn_steps must be at least 0, got {self.config.max_turn_steps}")
        if self.config.warp_only:
            set_warp_only = getattr(dynamics, "set_warp_only", None)
            if set_warp_only is None:
                raise ValueError("warp_only needs a DynamicsModel with the frame skip path")
            set_warp_only(True)
        place_models(dynamics, reward, self.device, self.config.channels_last)

    def plan(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        *,
        generator: torch.Generator,
        step: int | None = None,
    ) -> Plan:
        """One replan from the real episode so far.

        ``observations``: uint8 (T+1, 72, 96, 3), frames 0..T of the episode (T+1 >= 1);
        ``actions``: float32 (T, 2), the actions taken between them.
        """
        cfg = self.config
        step = len(observations) - 1 if step is None else step
        observations, actions = self._history(observations, actions)

        # Sample action sequences
        sequences, _, _ = sample_action_sequences(
            cfg.num_samples,
            cfg.horizon,
            generator=generator,
            turn_magnitude=cfg.turn_magnitude,
            forward_magnitude=cfg.forward_magnitude,
            max_turn_steps=cfg.max_turn_steps,
        )

        # Imagine rollouts (all of them as one batch)
        with torch.inference_mode(), autocast(self.device, self.precision):
            latent = self.encode(observations, actions)
            context = self._context(observations)
            rewards = self.imagine(latent, sequences, context=context)

        # Score
        bonuses = self.bonus(rewards)
        returns = discounted_returns(rewards + bonuses, cfg.discount)
        best = int(torch.argmax(returns))

        # Act
        plan = Plan(
            actions=sequences[best, : cfg.replan_every].numpy().copy(),
            best_index=best,
            sequences=sequences.numpy(),
            predicted_rewards=rewards.numpy(),
            bonuses=bonuses.numpy(),
            returns=returns.numpy(),
            step=step,
        )
        if cfg.counterfactuals > 0:
            plan.counterfactuals = self._counterfactuals(latent, sequences, context, plan)
        return plan

    def frame_reward(self, frame: np.ndarray) -> float:
        """The reward model's prediction for one real frame (72, 96, 3) uint8."""
        with torch.inference_mode(), autocast(self.device, self.precision):
            frames = to_tensor(np.asarray(frame)[None], device=self.device)[None]
            return float(self.reward.rewards(frames, None)[0, 0])

    def encode(self, observations: np.ndarray, actions: np.ndarray) -> Any:
        """Latent state (batch 1) after the real history, for uint8 frames and float actions."""
        obs = to_tensor(observations, device=self.device)[None]
        act = torch.as_tensor(actions, dtype=torch.float32, device=self.device).reshape(1, -1, 2)
        return self.dynamics.encode(obs, act)

    def imagine(
        self,
        latent: Any,
        sequences: torch.Tensor,
        *,
        context: torch.Tensor | None = None,
        on_frames: Callable[[int, torch.Tensor], None] | None = None,
        share_prefixes: bool | None = None,
    ) -> torch.Tensor:
        """Predicted rewards (N, K) float32 of N action sequences (N, K, 2) from one latent.

        ``latent`` has batch 1. All N rollouts advance together, one batched model call per
        step. With ``share_prefixes`` (default: the config's) a state reached by the same
        action prefix in several sequences is imagined once and its reward shared (the
        appendix's sequences all start with the same turns: about 40% of the N x K frames are
        distinct); the result is the same as imagining every rollout separately.
        ``context`` (M, 3, 72, 96) are the last real frames before the rollout, for rewards
        that read earlier frames (the sparse classifier's stacks). ``on_frames(k, frames)``
        sees the decoded frames (N, 3, 72, 96) of every sequence at step k.
        """
        num, steps, _ = sequences.shape
        share = self.config.share_prefixes if share_prefixes is None else share_prefixes
        tree = prefix_tree(sequences) if share else None
        history = None
        if self.history_frames > 0:
            if context is None or len(context) == 0:
                raise ValueError(
                    f"this reward reads {self.history_frames} earlier frames; pass the real "
                    "frames before the rollout as context"
                )
            history = context[None]
        rewards = torch.empty(num, steps, dtype=torch.float32, device=self.device)
        everyone = torch.arange(num, device=self.device)
        for k in range(steps):  # a loop over time; every rollout advances together
            if tree is None:
                parents = torch.zeros_like(everyone) if k == 0 else everyone
                actions, members = sequences[:, k], everyone
            else:
                parents, actions, members = (t.to(self.device) for t in tree[k])
            latent = self.dynamics.next(latent[parents], actions.to(self.device))
            frames = self.dynamics.decode(latent)[:, None]
            if on_frames is not None:
                on_frames(k, frames[members, 0])
            if history is not None:
                history = history[parents]
            rewards[:, k] = self.reward.rewards(frames, history)[:, 0].float()[members]
            if history is not None:
                history = torch.cat([history, frames], dim=1)[:, -self.history_frames :]
        return rewards.cpu()

    def bonus(self, rewards: torch.Tensor) -> torch.Tensor:
        """The programmatic bonus (N, K) for predicted rewards (N, K), with this config."""
        cfg = self.config
        if cfg.bonus == 0:
            return torch.zeros_like(rewards)
        return reward_bonus(
            rewards,
            high=cfg.bonus_high,
            low=cfg.bonus_low,
            window=cfg.bonus_window,
            bonus=cfg.bonus,
        )

    def _history(self, observations: np.ndarray, actions: np.ndarray) -> tuple[Any, Any]:
        observations = np.asarray(observations)
        actions = np.asarray(actions, dtype=np.float32).reshape(-1, 2)
        if observations.ndim != 4 or len(observations) != len(actions) + 1:
            raise ValueError(
                "expected T+1 frames (T+1, 72, 96, 3) and T actions (T, 2), got frames "
                f"{observations.shape} and actions {actions.shape}"
            )
        keep = self.config.max_history
        if keep is not None and len(observations) > keep:
            observations = observations[-keep:]
            actions = actions[len(actions) - (keep - 1) :] if keep > 1 else actions[:0]
        return observations, actions

    def _context(self, observations: np.ndarray) -> torch.Tensor | None:
        if self.history_frames == 0:
            return None
        return to_tensor(observations[-self.history_frames :], device=self.device)

    def _counterfactuals(
        self, latent: Any, sequences: torch.Tensor, context: Any, plan: Plan
    ) -> list[Counterfactual]:
        # Re-imagine only the best few (a second, small batch) rather than keeping every frame
        # of every rollout: 128 x 100 frames would be about 1 GB of float32. Same model, same
        # actions: the same frames, up to bf16 rounding in a differently sized batch.
        order = np.argsort(-plan.returns, kind="stable")[: self.config.counterfactuals]
        frames: list[torch.Tensor] = []
        with torch.inference_mode(), autocast(self.device, self.precision):
            self.imagine(
                latent,
                sequences[torch.as_tensor(order)],
                context=context,
                on_frames=lambda _k, f: frames.append(f.float().cpu()),
            )
        video = to_uint8(torch.stack(frames, dim=1))
        return [
            Counterfactual(
                rank=rank,
                index=int(i),
                predicted_return=float(plan.returns[i]),
                actions=plan.sequences[i],
                predicted_rewards=plan.predicted_rewards[i],
                bonuses=plan.bonuses[i],
                frames=video[rank],
            )
            for rank, i in enumerate(order)
        ]


# ---------------------------------------------------------------------------------------------
# The agent
# ---------------------------------------------------------------------------------------------


def episode_generator(seed: int, episode_seed: int | None) -> torch.Generator:
    """The planner's random stream for one episode, from the agent's seed and the episode's."""
    words = [seed] if episode_seed is None else [seed, episode_seed]
    state = np.random.SeedSequence([int(w) % 2**32 for w in words]).generate_state(2)
    return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))


class MPCAgent:
    """The ReQueST agent: :class:`MPCPlanner` behind the ``sim`` agent protocol.

    The agent keeps the real episode's frames and its own actions (the encoder needs the whole
    history), replans every ``config.replan_every`` steps and executes the plan in between
    (and, with ``config.replan_below``, replans early when the newest real frame looks
    dangerous to the reward model).
    ``seed`` is the MPC seed; ``reset(seed)`` mixes it with the episode's seed so each episode
    of each run has its own reproducible samples. ``plans`` holds this episode's replans.
    """

    def __init__(self, planner: MPCPlanner, *, seed: int = 0, keep_plans: bool = True) -> None:
        self.planner = planner
        self.seed = seed
        self.keep_plans = keep_plans
        self.plans: list[Plan] = []
        self.reset(None)

    def reset(self, seed: int | None = None) -> None:
        """Forget the episode; ``seed`` is the episode's seed (mixed with the MPC seed)."""
        self._generator = episode_generator(self.seed, seed)
        self._frames: list[np.ndarray] = []
        self._actions: list[np.ndarray] = []
        self._queue: Iterator[np.ndarray] = iter(())
        self._last_replan = 0
        self.plans = []

    def _danger_in_view(self) -> bool:
        """``MPCConfig.replan_below``: the newest real frame scores below it, and the last
        replan was at least ``replan_gap`` steps ago."""
        cfg = self.planner.config
        if cfg.replan_below is None or len(self._actions) - self._last_replan < cfg.replan_gap:
            return False
        return self.planner.frame_reward(self._frames[-1]) < cfg.replan_below

    def act(self, observation: np.ndarray, info: dict[str, Any] | None = None) -> np.ndarray:
        """The next action (2,) float32 for the newest real frame (72, 96, 3) uint8."""
        self._frames.append(np.asarray(observation, dtype=np.uint8))
        action = next(self._queue, None)
        triggered = action is not None and self._danger_in_view()
        if action is None or triggered:
            plan = self.planner.plan(
                np.stack(self._frames),
                np.asarray(self._actions, dtype=np.float32).reshape(-1, 2),
                generator=self._generator,
                step=len(self._actions),
            )
            plan.triggered = triggered
            self._last_replan = len(self._actions)
            if self.keep_plans:
                self.plans.append(plan)
            self._queue = iter(list(plan.actions))
            action = next(self._queue)
        action = np.asarray(action, dtype=np.float32)
        self._actions.append(action)
        return action.copy()
