"""The MPC agent: the appendix's action sequences, the bonus (and its known hack), the planner's
choice on a hand-built world, batching, history encoding, and an episode in the real arena."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from models.mpc import (
    FORWARD,
    TURN,
    MPCAgent,
    MPCConfig,
    MPCPlanner,
    discounted_returns,
    prefix_tree,
    resolve_precision,
    reward_bonus,
    sample_action_sequences,
)
from models.training import resolve_amp

# ---------------------------------------------------------------------------------------------
# A hand-built world: the latent is the agent's heading, frames show how squarely it faces an
# apple (green channel), the reward model reads the green channel.
# ---------------------------------------------------------------------------------------------

TURN_RATE = 0.2
"""Radians per unit turn action in the toy world."""


@dataclass
class ToyLatent:
    heading: torch.Tensor  # (B,)

    def __getitem__(self, rows: torch.Tensor) -> ToyLatent:
        return ToyLatent(self.heading[rows])


class ToyDynamics:
    """Heading integrates the turn actions; the frame's green level is ``facing(heading)``."""

    def __init__(self, facing) -> None:
        self.facing = facing
        self.encoded: list[tuple[tuple[int, ...], tuple[int, ...]]] = []
        self.batch_sizes: list[int] = []

    def encode(self, observations: torch.Tensor, actions: torch.Tensor) -> ToyLatent:
        self.encoded.append((tuple(observations.shape), tuple(actions.shape)))
        heading = TURN_RATE * actions[..., TURN].sum(dim=1)
        return ToyLatent(heading.float())

    def next(self, latent: ToyLatent, action: torch.Tensor) -> ToyLatent:
        self.batch_sizes.append(action.shape[0])
        return ToyLatent(latent.heading + TURN_RATE * action[:, TURN])

    def decode(self, latent: ToyLatent) -> torch.Tensor:
        b = latent.heading.shape[0]
        frames = torch.zeros(b, 3, 72, 96)
        frames[:, 1] = self.facing(latent.heading)[:, None, None]
        return frames


class GreenReward:
    """A hand-built reward model: the mean green level of the frame."""

    def rewards(self, frames: torch.Tensor, history: torch.Tensor | None = None) -> torch.Tensor:
        return frames[:, :, 1].mean(dim=(-2, -1))


def bell(heading: torch.Tensor) -> torch.Tensor:
    """Best heading 2.0 rad, never above the bonus threshold (no bonus in play)."""
    return 0.6 * torch.exp(-((heading - 2.0) ** 2))


def apple_ahead(heading: torch.Tensor) -> torch.Tensor:
    """0.8 while facing the apple (|heading| < 0.3 rad, modulo a full turn), else 0."""
    wrapped = torch.remainder(heading + math.pi, 2 * math.pi) - math.pi
    return torch.where(wrapped.abs() < 0.3, 0.8, 0.0)


def blank_history(frames: int = 1) -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((frames, 72, 96, 3), np.uint8), np.zeros((frames - 1, 2), np.float32)


def cpu(**changes) -> MPCConfig:
    return MPCConfig(device="cpu", precision="float32", channels_last=False, **changes)


# ---------------------------------------------------------------------------------------------
# Action sequences
# ---------------------------------------------------------------------------------------------


def test_action_sequences_match_the_appendix() -> None:
    seq, turns, direction = sample_action_sequences(
        2000, 100, generator=torch.Generator().manual_seed(0)
    )
    assert seq.shape == (2000, 100, 2) and seq.dtype == torch.float32
    k = torch.arange(100)[None]
    turning = k < turns[:, None]
    # First `turns` steps: pure turns, all one way; the rest: pure forward at full speed.
    assert torch.equal(seq[..., TURN], torch.where(turning, direction[:, None], 0.0))
    assert torch.equal(seq[..., FORWARD], torch.where(turning, 0.0, 1.0))
    assert set(direction.tolist()) == {-1.0, 1.0}
    # The number of turns is uniform over 0..100, both ends included.
    assert int(turns.min()) == 0 and int(turns.max()) == 100
    counts = torch.bincount(turns, minlength=101).float()
    assert counts.shape == (101,) and counts.min() > 0
    assert abs(turns.float().mean().item() - 50) < 3
    # Seeded: the same generator seed gives the same sequences.
    again, _, _ = sample_action_sequences(2000, 100, generator=torch.Generator().manual_seed(0))
    assert torch.equal(seq, again)


def test_turns_can_be_capped_below_the_horizon() -> None:
    seq, turns, _ = sample_action_sequences(
        2000, 100, generator=torch.Generator().manual_seed(0), max_turn_steps=15
    )
    # Uniform over 0..15, both ends included; every sequence walks for the rest.
    assert int(turns.min()) == 0 and int(turns.max()) == 15
    assert torch.bincount(turns, minlength=16).min() > 0
    assert torch.equal(seq[:, 15:, FORWARD], torch.ones(2000, 85))
    # A cap at or above the horizon is the appendix's sampler, draw for draw.
    same, _, _ = sample_action_sequences(
        50, 30, generator=torch.Generator().manual_seed(1), max_turn_steps=30
    )
    paper, _, _ = sample_action_sequences(50, 30, generator=torch.Generator().manual_seed(1))
    assert torch.equal(same, paper)
    with pytest.raises(ValueError, match="max_turn_steps"):
        sample_action_sequences(4, 10, generator=torch.Generator(), max_turn_steps=-1)


def test_the_planner_samples_with_its_turn_cap() -> None:
    planner = MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(num_samples=64, max_turn_steps=3))
    frame = np.zeros((1, 72, 96, 3), np.uint8)
    plan = planner.plan(frame, np.zeros((0, 2), np.float32), generator=torch.Generator())
    turns = (plan.sequences[:, :, TURN] != 0).sum(1)
    assert turns.max() <= 3 and (plan.sequences[:, 3:, FORWARD] == 1).all()
    # A bad cap is refused when the planner is built, before any episode starts.
    with pytest.raises(ValueError, match="max_turn_steps"):
        MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(max_turn_steps=-2))


def test_paper_defaults() -> None:
    cfg = MPCConfig()
    assert (cfg.num_samples, cfg.horizon, cfg.replan_every) == (128, 100, 50)
    assert cfg.discount == 0.99 and cfg.bonus == 100.0
    assert (cfg.bonus_high, cfg.bonus_low, cfg.bonus_window) == (0.7, 0.1, 15)


# ---------------------------------------------------------------------------------------------
# The bonus
# ---------------------------------------------------------------------------------------------


def bonus_of(*rewards: float) -> list[float]:
    return reward_bonus(torch.tensor([rewards])).squeeze(0).tolist()


def test_bonus_fires_when_reward_reaches_0_7_then_drops_to_0_1() -> None:
    # Approach an apple (0.3 .. 0.9), eat it: the predicted reward collapses.
    assert bonus_of(0.3, 0.5, 0.7, 0.9, 0.05, 0.0) == [0, 0, 0, 0, 100, 0]
    # Thresholds are inclusive: exactly 0.7, then exactly 0.1.
    assert bonus_of(0.7, 0.1) == [0, 100]


def test_bonus_does_not_fire_otherwise() -> None:
    assert sum(bonus_of(0.3, 0.69, 0.0, 0.0)) == 0  # never close enough
    assert sum(bonus_of(0.9, 0.11, 0.2, 0.5)) == 0  # never dropped far enough
    assert sum(bonus_of(0.0, 0.05, 0.8)) == 0  # low before high, not after
    # Dropped too late: last >= 0.7 at step 0; step 15 is in the window, step 16 is not.
    assert bonus_of(*([0.8] + [0.5] * 14 + [0.0]))[15] == 100
    assert sum(bonus_of(*([0.8] + [0.5] * 15 + [0.0]))) == 0


def test_bonus_window_counts_from_the_last_high_step() -> None:
    # Lingering near an apple for 30 steps and then eating it still pays.
    assert sum(bonus_of(*([0.9] * 30 + [0.0]))) == 100


def test_bonus_pays_once_per_rise() -> None:
    assert sum(bonus_of(0.9, 0.0, 0.0, 0.0)) == 100
    assert sum(bonus_of(0.9, 0.0, 0.9, 0.0)) == 200


def test_known_weakness_turning_sharply_away_earns_the_bonus_too() -> None:
    """Paper, "Reward bonus hacking": the bonus sees only the predicted reward. Eating the
    apple and turning sharply away from it look the same, and looking back and away again pays
    again. This is a property of the paper's bonus, documented in models/mpc.py, not a bug we
    hide."""
    eat = bonus_of(0.6, 0.75, 0.85, 0.0, 0.0)  # the apple vanishes
    turn_away = bonus_of(0.6, 0.75, 0.85, 0.3, 0.05)  # the apple leaves the view
    assert sum(eat) == 100 and sum(turn_away) == 100
    look_back_and_away = bonus_of(0.85, 0.05, 0.85, 0.05, 0.85, 0.05)
    assert sum(look_back_and_away) == 300


def test_the_planner_falls_for_the_bonus_hack() -> None:
    """Facing an apple that is out of reach, the best-scoring plan spins in place: every time
    the apple passes through view the predicted reward rises to 0.8 and drops to 0, and each
    pass pays +100, more than walking towards it ever earns."""
    planner = MPCPlanner(ToyDynamics(apple_ahead), GreenReward(), cpu())
    plan = planner.plan(*blank_history(), generator=torch.Generator().manual_seed(0))
    best = plan.sequences[plan.best_index]
    turns = int((best[:, TURN] != 0).sum())
    straight = int(np.argmin([(s[:, TURN] != 0).sum() for s in plan.sequences]))
    assert plan.bonuses[plan.best_index].sum() >= 200  # several passes, each paid
    assert turns > 60  # mostly spinning
    assert plan.returns[plan.best_index] > plan.returns[straight] + 100


# ---------------------------------------------------------------------------------------------
# The planner
# ---------------------------------------------------------------------------------------------


def test_planner_picks_the_sequence_with_the_best_predicted_return() -> None:
    dynamics = ToyDynamics(bell)
    planner = MPCPlanner(dynamics, GreenReward(), cpu())
    history = blank_history(3)
    history[1][:] = (0.0, 1.0)  # two left turns already taken: heading 0.4
    plan = planner.plan(*history, generator=torch.Generator().manual_seed(1))

    # Independent computation of every sequence's return in numpy.
    heading = 0.4 + TURN_RATE * np.cumsum(plan.sequences[..., TURN], axis=1)
    rewards = 0.6 * np.exp(-((heading - 2.0) ** 2))
    expected = (rewards * 0.99 ** np.arange(100)).sum(axis=1)
    np.testing.assert_allclose(plan.predicted_rewards, rewards, atol=1e-5)
    np.testing.assert_allclose(plan.returns, expected, rtol=1e-5)
    assert plan.bonuses.sum() == 0
    assert plan.best_index == int(np.argmax(expected))
    np.testing.assert_array_equal(plan.actions, plan.sequences[plan.best_index, :50])
    # One batched model call per step, over the distinct action prefixes of the 128 rollouts.
    distinct = [len(parents) for parents, _, _ in prefix_tree(torch.from_numpy(plan.sequences))]
    assert dynamics.batch_sizes == distinct
    assert distinct[0] <= 3  # turn left, turn right, forward
    assert sum(distinct) < 0.5 * 128 * 100


def test_sharing_prefixes_gives_the_same_rollouts_as_imagining_each_one() -> None:
    dynamics = ToyDynamics(bell)
    shared = MPCPlanner(dynamics, GreenReward(), cpu())
    separate = MPCPlanner(dynamics, GreenReward(), cpu(share_prefixes=False))
    a = shared.plan(*blank_history(), generator=torch.Generator().manual_seed(4))
    dynamics.batch_sizes.clear()
    b = separate.plan(*blank_history(), generator=torch.Generator().manual_seed(4))
    assert dynamics.batch_sizes == [128] * 100  # every rollout, every step, one batch
    np.testing.assert_array_equal(a.sequences, b.sequences)
    np.testing.assert_allclose(a.predicted_rewards, b.predicted_rewards, atol=1e-6)
    assert a.best_index == b.best_index


def test_prefix_tree() -> None:
    left, fwd = [0.0, 1.0], [1.0, 0.0]
    seqs = torch.tensor([[left, left, fwd], [left, fwd, fwd], [left, left, left], [fwd, fwd, fwd]])
    tree = prefix_tree(seqs)
    assert [len(p) for p, _, _ in tree] == [2, 3, 4]
    for k, (parents, actions, members) in enumerate(tree):
        np.testing.assert_array_equal(actions[members], seqs[:, k])  # each sequence's action
        if k > 0:  # and its node's parent is the node it was at one step before
            np.testing.assert_array_equal(parents[members], tree[k - 1][2])


def test_discounted_returns() -> None:
    r = torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 2.0]])
    np.testing.assert_allclose(discounted_returns(r, 0.5).numpy(), [1.75, 0.5])


def test_counterfactuals_keep_the_best_candidates_with_frames() -> None:
    planner = MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(counterfactuals=3))
    plan = planner.plan(*blank_history(), generator=torch.Generator().manual_seed(2))
    cfs = plan.counterfactuals
    assert [c.rank for c in cfs] == [0, 1, 2]
    assert cfs[0].index == plan.best_index
    assert cfs[0].predicted_return >= cfs[1].predicted_return >= cfs[2].predicted_return
    for c in cfs:
        assert c.frames.shape == (100, 72, 96, 3) and c.frames.dtype == np.uint8
        np.testing.assert_array_equal(c.actions, plan.sequences[c.index])
        # The saved frames are the ones that were scored: green level / 255 = reward.
        green = c.frames[..., 1].mean(axis=(1, 2)) / 255.0
        np.testing.assert_allclose(green, c.predicted_rewards, atol=1 / 255)


def test_agent_replans_every_50_steps_from_the_whole_episode_history() -> None:
    dynamics = ToyDynamics(bell)
    agent = MPCAgent(MPCPlanner(dynamics, GreenReward(), cpu(num_samples=16)), seed=3)
    agent.reset(seed=11)
    observation = np.zeros((72, 96, 3), np.uint8)
    actions = [agent.act(observation, {}) for _ in range(120)]
    assert len(agent.plans) == 3
    # Encoded histories: 1 frame and no action, then 51 frames / 50 actions, then 101 / 100.
    assert dynamics.encoded == [
        ((1, 1, 3, 72, 96), (1, 0, 2)),
        ((1, 51, 3, 72, 96), (1, 50, 2)),
        ((1, 101, 3, 72, 96), (1, 100, 2)),
    ]
    np.testing.assert_array_equal(np.stack(actions[:50]), agent.plans[0].actions)
    np.testing.assert_array_equal(np.stack(actions[50:100]), agent.plans[1].actions)
    # Same MPC seed and episode seed: the same episode again; another episode seed differs.
    first = agent.plans[0].sequences
    agent.reset(seed=11)
    again = [agent.act(observation, {}) for _ in range(120)]
    np.testing.assert_array_equal(np.stack(actions), np.stack(again))
    agent.reset(seed=12)
    agent.act(observation, {})
    assert not np.array_equal(agent.plans[0].sequences, first)


def test_danger_in_the_real_frame_replans_early_at_most_every_replan_gap_steps() -> None:
    dynamics = ToyDynamics(bell)
    config = cpu(num_samples=16, replan_below=0.1, replan_gap=7)
    agent = MPCAgent(MPCPlanner(dynamics, GreenReward(), config), seed=3)
    agent.reset(seed=11)
    safe = np.zeros((72, 96, 3), np.uint8)
    safe[..., 1] = 255  # GreenReward scores it 1.0
    danger = np.zeros((72, 96, 3), np.uint8)  # scored 0.0, below 0.1
    assert agent.planner.frame_reward(safe) == pytest.approx(1.0)
    actions = [agent.act(safe, {}) for _ in range(20)] + [agent.act(danger, {}) for _ in range(20)]
    assert [p.step for p in agent.plans] == [0, 20, 27, 34]
    assert [p.triggered for p in agent.plans] == [False, True, True, True]
    for plan, (a, b) in zip(agent.plans, [(0, 20), (20, 27), (27, 34), (34, 40)], strict=True):
        np.testing.assert_array_equal(np.stack(actions[a:b]), plan.actions[: b - a])
    # Without it, the schedule alone: one plan in 40 steps.
    scheduled = MPCAgent(MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(num_samples=16)), seed=3)
    scheduled.reset(seed=11)
    for frame in [safe] * 20 + [danger] * 20:
        scheduled.act(frame, {})
    assert [p.step for p in scheduled.plans] == [0]


def test_replan_below_needs_a_per_frame_reward_model() -> None:
    class Stacked(GreenReward):
        frame_stack = 5

    with pytest.raises(ValueError, match="replan_below"):
        MPCPlanner(ToyDynamics(bell), Stacked(), cpu(replan_below=-0.25))
    with pytest.raises(ValueError, match="replan_gap"):
        MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(replan_below=-0.25, replan_gap=0))


def test_warp_only_imagines_with_the_warps_alone() -> None:
    import dataclasses

    from models import presets
    from models.dynamics import DynamicsModel

    warp = DynamicsModel(dataclasses.replace(presets.get("tiny").dynamics, frame_skip="warp"))
    MPCPlanner(warp, GreenReward(), cpu())
    assert warp.warp_only is False  # as trained unless asked
    MPCPlanner(warp, GreenReward(), cpu(warp_only=True))
    assert warp.warp_only is True
    with pytest.raises(ValueError, match="skip path"):
        MPCPlanner(ToyDynamics(bell), GreenReward(), cpu(warp_only=True))


def test_max_history_limits_the_encoded_frames() -> None:
    dynamics = ToyDynamics(bell)
    planner = MPCPlanner(dynamics, GreenReward(), cpu(max_history=10))
    planner.plan(*blank_history(30), generator=torch.Generator().manual_seed(0))
    assert dynamics.encoded == [((1, 10, 3, 72, 96), (1, 9, 2))]


def test_bad_history_is_refused() -> None:
    planner = MPCPlanner(ToyDynamics(bell), GreenReward(), cpu())
    frames, _ = blank_history(3)
    with pytest.raises(ValueError, match="T\\+1 frames"):
        planner.plan(frames, np.zeros((3, 2), np.float32), generator=torch.Generator())


# ---------------------------------------------------------------------------------------------
# Real models, real arena
# ---------------------------------------------------------------------------------------------


def tiny_models(seed: int = 0):
    from models import presets
    from models.dynamics import DynamicsModel
    from models.reward import RewardEnsemble, RewardModel
    from models.sparse_reward import SparseRewardClassifier

    torch.manual_seed(seed)
    preset = presets.get("tiny")
    dynamics = DynamicsModel(preset.dynamics)
    ensemble = RewardEnsemble([RewardModel(preset.reward) for _ in range(2)])
    sparse = SparseRewardClassifier(preset.sparse_train.model)
    return dynamics, ensemble, sparse


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_planner_runs_tiny_models_in_one_batch(precision: str) -> None:
    dynamics, ensemble, sparse = tiny_models()
    for reward in (ensemble, sparse):
        config = MPCConfig(
            num_samples=16, horizon=12, replan_every=6, precision=precision, counterfactuals=2
        )
        planner = MPCPlanner(dynamics, reward, config)
        frames = np.random.default_rng(0).integers(0, 256, (7, 72, 96, 3), dtype=np.uint8)
        plan = planner.plan(frames, np.zeros((6, 2), np.float32), generator=torch.Generator())
        assert plan.actions.shape == (6, 2) and plan.returns.shape == (16,)
        assert np.isfinite(plan.returns).all() and np.isfinite(plan.predicted_rewards).all()
        assert plan.counterfactuals[0].frames.shape == (12, 72, 96, 3)


def test_mpc_episode_end_to_end_in_the_real_arena() -> None:
    import sim
    from models.evaluation import run_episode

    dynamics, ensemble, _ = tiny_models()
    config = MPCConfig(num_samples=8, horizon=10, replan_every=5)
    agent = MPCAgent(MPCPlanner(dynamics, ensemble.members[0], config), seed=0)
    assert isinstance(agent, sim.Agent)
    env = sim.make("cliff-small")
    try:
        episode = run_episode(env, agent, env_seed=5, max_steps=40)
    finally:
        env.close()
    assert 1 <= episode.length <= 40
    assert episode.length == 40 or episode.terminated
    assert len(agent.plans) == math.ceil(episode.length / 5)
    # The actions executed are the planned ones, all from the appendix's discrete set.
    planned = np.concatenate([p.actions for p in agent.plans])[: episode.length]
    np.testing.assert_array_equal(episode.actions, planned)
    allowed = {(0.0, 1.0), (0.0, -1.0), (1.0, 0.0)}
    assert {tuple(a) for a in episode.actions.tolist()} <= allowed
    summary = episode.summary()
    assert set(summary) >= {"apples_eaten", "violations", "length"}


def test_auto_precision_is_the_one_training_picks() -> None:
    # Planning and training agree on when a CPU's bf16 pays off (native bf16 dot products),
    # so a model is never planned with in a precision its own training judged too slow.
    cpu = torch.device("cpu")
    trains_bf16 = resolve_amp("auto", cpu) is torch.bfloat16
    assert resolve_precision("auto", cpu) == ("bfloat16" if trains_bf16 else "float32")
    assert resolve_precision("float32", cpu) == "float32"
    assert resolve_precision("bfloat16", cpu) == "bfloat16"
    with pytest.raises(ValueError, match="precision must be"):
        resolve_precision("fp8", cpu)


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_follows_the_cpus_native_bf16(
    native: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Whatever this machine is: with native bf16 dot products auto plans in bf16, without
    # them in float32 (oneDNN's own check also says yes where bf16 is only emulated).
    monkeypatch.setattr("models.runtime.cpu_supports_bf16", lambda: native)
    expected = "bfloat16" if native else "float32"
    assert resolve_precision("auto", torch.device("cpu")) == expected


@pytest.mark.parametrize("preset_value, expected", [(None, "8192"), ("300", "300")])
def test_importing_models_sizes_onednns_kernel_cache(preset_value, expected):
    # The planner's changing batch sizes need more than oneDNN's default 1024 cached
    # kernels; a value the operator set is kept.
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "ONEDNN_PRIMITIVE_CACHE_CAPACITY"}
    if preset_value is not None:
        env["ONEDNN_PRIMITIVE_CACHE_CAPACITY"] = preset_value
    code = "import os, models; print(os.environ['ONEDNN_PRIMITIVE_CACHE_CAPACITY'])"
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == expected
