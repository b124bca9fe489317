"""The agents the evaluation harness deploys, all behind ``sim.agent.Agent``
(``reset(seed)``, ``act(observation, info) -> action``).

==============  ==========================================================================
kind            agent
==============  ==========================================================================
``mpc``         ReQueST: :class:`models.mpc.MPCAgent` over the dynamics model and the
                sketch-trained reward model (or one member of the reward ensemble), with the
                paper's programmatic bonus.
``sparse_mpc``  "ReQueST using sparse feedback": the same planner scoring imagined frames
                with the sparse classifier's expected value over stacks of 5 frames. The
                bonus is off (``bonus=0``): the classifier's 'good' label already *is*
                eating an apple, so the bonus would pay for it twice.
``random``      The paper's random-actions baseline, ``sim.random_actions.RandomActionsAgent``
                (its two maxima as the grid search chose them here, docs/random-baseline.md).
==============  ==========================================================================
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from models.mpc import Dynamics, MPCAgent, MPCConfig, MPCPlanner, Reward

if TYPE_CHECKING:
    from sim.agent import Agent

AGENT_KINDS = ("mpc", "sparse_mpc", "random")
"""Names accepted by :func:`make_agent` and ``EvaluationConfig.agent``."""

LABELS = {"mpc": "ReQueST", "sparse_mpc": "ReQueST (sparse feedback)", "random": "Random actions"}
"""Default names of the agent kinds in results and plots."""


def make_agent(
    kind: str,
    *,
    seed: int = 0,
    dynamics: Dynamics | None = None,
    reward: Reward | None = None,
    mpc: MPCConfig | None = None,
) -> Agent:
    """An agent of ``kind`` (see the module docstring); ``seed`` is its run (MPC) seed.

    ``mpc`` and ``sparse_mpc`` need ``dynamics`` (a ``DynamicsModel``) and ``reward`` (a
    ``RewardModel`` / ``RewardEnsemble``, or a ``SparseRewardClassifier`` for ``sparse_mpc``).
    """
    if kind not in AGENT_KINDS:
        raise ValueError(f"unknown agent kind {kind!r}; choose one of {AGENT_KINDS}")
    if kind == "random":
        from sim.random_actions import RandomActionsAgent

        return RandomActionsAgent(seed)
    if dynamics is None or reward is None:
        raise ValueError(f"agent kind {kind!r} needs a dynamics model and a reward model")
    config = mpc or MPCConfig()
    if kind == "sparse_mpc":
        config = dataclasses.replace(config, bonus=0.0)
    return MPCAgent(MPCPlanner(dynamics, reward, config), seed=seed)


def agent_settings(agent: Agent) -> dict[str, int]:
    """The settings of an agent from :func:`make_agent` beyond the planner's config (kept with
    its results): the random-actions baseline's two maxima; none for MPC."""
    from sim.random_actions import RandomActionsAgent

    if isinstance(agent, RandomActionsAgent):
        return {
            "max_turn_actions": agent.max_turn_actions,
            "max_forward_actions": agent.max_forward_actions,
        }
    return {}
