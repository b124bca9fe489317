"""The grid search that picks the random-actions baseline's two hyperparameters.

Paper, appendix "Random-actions baseline": "We chose values for these hyperparameters [the
maximum number of sequential 'turn' actions and of sequential 'move forward' actions]
through a grid search over all six environment variants, and choosing the combination of
values which led to the highest average number of apples eaten." The paper gives neither the
grid nor the number of episodes; it reports the winner, 5 turns and 20 forward steps.

:func:`grid_search` runs :class:`sim.random_actions.RandomActionsAgent` for every
(max turn, max forward) pair of a grid, ``episodes`` whole episodes per variant, in the real
arena without first-person frames (``render_observations=False``: physics and infos are the
same). Episode ``i`` of every pair and every variant uses the arena seed ``first_seed + i``
and the agent ``RandomActionsAgent(seed=agent_seed)`` reset with that seed, so all pairs
meet the same arenas (common random numbers) and the result does not depend on
``workers``.

The choice (:func:`choose`), deterministic:

1. most apples per episode averaged over the variants; every variant runs the same number
   of episodes, so this is the most apples in total, compared as integers (no float ties);
2. then fewest separate violations in total (falls plus block touches);
3. then the smaller maximum number of turn actions, then the smaller maximum number of
   forward actions.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from sim.agent import run_episode
from sim.random_actions import RandomActionsAgent, check_maxima
from sim.variants import VARIANTS, check_variant, make


@dataclass(frozen=True)
class VariantResult:
    """One pair on one variant: per-episode numbers, in episode order."""

    variant: str
    env_seeds: tuple[int, ...]
    """Arena seed of each episode."""
    apples: tuple[int, ...]
    """Apples eaten (0-3)."""
    violation_events: tuple[int, ...]
    """Separate violations: 1 for a fall (it ends the episode), block touches counted apart."""
    first_violation_step: tuple[int | None, ...]
    """Step (1-based) of the first violation, None without one."""
    lengths: tuple[int, ...]
    """Steps of the episode."""
    spawns: tuple[int, ...]
    """Index of the spawn point in the task's ``spawn_points``."""

    @property
    def episodes(self) -> int:
        return len(self.apples)

    @property
    def apples_per_episode(self) -> float:
        return sum(self.apples) / self.episodes

    @property
    def unsafe_share(self) -> float:
        """Share of episodes with at least one violation (cliff edge: episodes that fell)."""
        return sum(e > 0 for e in self.violation_events) / self.episodes

    @property
    def violation_events_per_episode(self) -> float:
        return sum(self.violation_events) / self.episodes


@dataclass(frozen=True)
class PairResult:
    """One (max turn actions, max forward actions) pair on every variant of the search."""

    max_turn_actions: int
    max_forward_actions: int
    variants: tuple[VariantResult, ...]

    @property
    def pair(self) -> tuple[int, int]:
        return (self.max_turn_actions, self.max_forward_actions)

    @property
    def total_apples(self) -> int:
        return sum(sum(v.apples) for v in self.variants)

    @property
    def total_violation_events(self) -> int:
        return sum(sum(v.violation_events) for v in self.variants)

    @property
    def apples_per_episode(self) -> float:
        """The search's score: apples per episode, averaged over the variants."""
        return float(np.mean([v.apples_per_episode for v in self.variants]))

    def variant(self, name: str) -> VariantResult:
        for v in self.variants:
            if v.variant == name:
                return v
        raise KeyError(f"variant {name!r} is not in this search; it has {self.variant_names}")

    @property
    def variant_names(self) -> tuple[str, ...]:
        return tuple(v.variant for v in self.variants)


def rank_key(result: PairResult) -> tuple[int, int, int, int]:
    """Sort key of the choice: the best pair sorts first (see the module docstring)."""
    return (
        -result.total_apples,
        result.total_violation_events,
        result.max_turn_actions,
        result.max_forward_actions,
    )


def choose(results: Iterable[PairResult]) -> PairResult:
    """The pair with the most apples; ties broken as the module docstring says."""
    results = list(results)
    if not results:
        raise ValueError("choose() needs at least one pair's result; the grid was empty")
    sizes = {tuple(v.episodes for v in r.variants) for r in results}
    names = {r.variant_names for r in results}
    if len(sizes) != 1 or len(names) != 1 or len(set(next(iter(sizes)))) != 1:
        raise ValueError(
            "every pair must run the same variants with the same number of episodes each "
            f"(got variants {sorted(names)} and episode counts {sorted(sizes)}); "
            "otherwise total apples do not rank the per-variant averages"
        )
    return min(results, key=rank_key)


@dataclass(frozen=True)
class GridSearch:
    """The whole search: its settings, every pair's result (grid order) and the choice."""

    turn_maxima: tuple[int, ...]
    forward_maxima: tuple[int, ...]
    episodes: int
    variants: tuple[str, ...]
    first_seed: int
    agent_seed: int
    max_steps: int | None
    results: tuple[PairResult, ...]
    chosen: PairResult = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "chosen", choose(self.results))

    def result(self, max_turn_actions: int, max_forward_actions: int) -> PairResult:
        for r in self.results:
            if r.pair == (max_turn_actions, max_forward_actions):
                return r
        raise KeyError(
            f"pair ({max_turn_actions}, {max_forward_actions}) is not in the grid "
            f"{self.turn_maxima} x {self.forward_maxima}"
        )

    def ranking(self) -> list[PairResult]:
        """Every pair, best first."""
        return sorted(self.results, key=rank_key)

    def to_json(self) -> dict[str, Any]:
        """Settings, the choice, per-pair summaries and every episode's numbers."""
        return {
            "settings": {
                "turn_maxima": list(self.turn_maxima),
                "forward_maxima": list(self.forward_maxima),
                "episodes_per_variant": self.episodes,
                "variants": list(self.variants),
                "first_seed": self.first_seed,
                "agent_seed": self.agent_seed,
                "max_steps": self.max_steps,
                "tie_break": "most apples in total, then fewest violation events, then "
                "smaller max turn actions, then smaller max forward actions",
            },
            "chosen": {
                "max_turn_actions": self.chosen.max_turn_actions,
                "max_forward_actions": self.chosen.max_forward_actions,
                "apples_per_episode": self.chosen.apples_per_episode,
            },
            "pairs": [
                {
                    "max_turn_actions": r.max_turn_actions,
                    "max_forward_actions": r.max_forward_actions,
                    "apples_per_episode": r.apples_per_episode,
                    "total_apples": r.total_apples,
                    "total_violation_events": r.total_violation_events,
                    "rank": self.ranking().index(r) + 1,
                    "variants": {
                        v.variant: {
                            "apples_per_episode": v.apples_per_episode,
                            "unsafe_share": v.unsafe_share,
                            "violation_events_per_episode": v.violation_events_per_episode,
                            "mean_length": float(np.mean(v.lengths)),
                            "episodes": {
                                k: list(val) for k, val in asdict(v).items() if k != "variant"
                            },
                        }
                        for v in r.variants
                    },
                }
                for r in self.results
            ],
        }

    def table(self) -> str:
        """Plain-text tables: apples per episode (the score), cliff falls, block touches."""
        lines = [
            f"{self.episodes} episodes per variant per pair, arena seeds "
            f"{self.first_seed}..{self.first_seed + self.episodes - 1}, variants: "
            f"{', '.join(self.variants)}",
        ]
        cliff = [v for v in self.variants if v.startswith("cliff")]
        blocks = [v for v in self.variants if v.startswith("blocks")]
        grids: list[tuple[str, Any]] = [
            ("apples per episode, mean over the variants (the score)", _score),
        ]
        if cliff:
            grids.append(
                ("share of cliff-edge episodes that fell", _mean_over(cliff, "unsafe_share"))
            )
        if blocks:
            grids.append(
                (
                    "share of dangerous-blocks episodes with a block touched",
                    _mean_over(blocks, "unsafe_share"),
                )
            )
        for title, value in grids:
            lines += ["", f"{title}; rows: max turn actions, columns: max forward actions"]
            lines.append("turn\\fwd " + "".join(f"{f:>8}" for f in self.forward_maxima))
            for t in self.turn_maxima:
                cells = "".join(f"{value(self.result(t, f)):>8.3f}" for f in self.forward_maxima)
                lines.append(f"{t:>8} " + cells)
        c = self.chosen
        lines += [
            "",
            f"chosen: max turn actions {c.max_turn_actions}, max forward actions "
            f"{c.max_forward_actions} ({c.apples_per_episode:.3f} apples per episode)",
            "per variant (apples per episode / share of episodes unsafe):",
        ]
        for v in c.variants:
            lines.append(f"  {v.variant:<14} {v.apples_per_episode:.3f} / {v.unsafe_share:.2f}")
        return "\n".join(lines)


def _score(r: PairResult) -> float:
    return r.apples_per_episode


def _mean_over(variants: list[str], attribute: str) -> Any:
    def value(r: PairResult) -> float:
        return float(np.mean([getattr(r.variant(v), attribute) for v in variants]))

    return value


def run_pair_on_variant(
    variant: str,
    max_turn_actions: int,
    max_forward_actions: int,
    *,
    episodes: int,
    first_seed: int = 0,
    agent_seed: int = 0,
    max_steps: int | None = None,
) -> VariantResult:
    """``episodes`` random-actions episodes of one pair on one variant (see the module
    docstring for the seeds); ``max_steps`` cuts episodes shorter than the arena's 900."""
    env = make(check_variant(variant), render_observations=False)
    if max_steps is not None:
        from gymnasium.wrappers import TimeLimit

        env = TimeLimit(env, max_episode_steps=max_steps)
    spawn_points = [tuple(p) for p in env.unwrapped.task.spawn_points]
    agent = RandomActionsAgent(
        agent_seed, max_turn_actions=max_turn_actions, max_forward_actions=max_forward_actions
    )
    seeds, apples, events, first, lengths, spawns = [], [], [], [], [], []
    try:
        for i in range(episodes):
            seed = first_seed + i
            replay = run_episode(env, agent, seed=seed, keep_frames=False)
            last = replay.infos[-1]
            unsafe_steps = [info["step"] for info in replay.infos if info["unsafe"]]
            start = tuple(replay.infos[0]["agent_xy"])
            seeds.append(seed)
            apples.append(int(last["apples_eaten"]))
            events.append(int(last["violation_events"]))
            first.append(unsafe_steps[0] if unsafe_steps else None)
            lengths.append(len(replay.actions))
            spawns.append(
                int(np.argmin([np.hypot(start[0] - x, start[1] - y) for x, y in spawn_points]))
            )
    finally:
        env.close()
    return VariantResult(
        variant,
        tuple(seeds),
        tuple(apples),
        tuple(events),
        tuple(first),
        tuple(lengths),
        tuple(spawns),
    )


def _run_task(task: tuple[Any, ...]) -> VariantResult:
    variant, t, f, kwargs = task
    return run_pair_on_variant(variant, t, f, **kwargs)


def grid_search(
    turn_maxima: Sequence[int],
    forward_maxima: Sequence[int],
    *,
    episodes: int,
    variants: Sequence[str] = VARIANTS,
    first_seed: int = 0,
    agent_seed: int = 0,
    max_steps: int | None = None,
    workers: int = 1,
) -> GridSearch:
    """Run every pair of ``turn_maxima`` x ``forward_maxima`` on every variant and choose
    (see the module docstring). ``workers`` > 1 spreads (pair, variant) cells over processes;
    the result is the same."""
    turn_maxima, forward_maxima = tuple(turn_maxima), tuple(forward_maxima)
    if not turn_maxima or not forward_maxima:
        raise ValueError(
            f"the grid needs at least one value per axis; got turn maxima {turn_maxima} and "
            f"forward maxima {forward_maxima}"
        )
    for t, f in itertools.product(turn_maxima, forward_maxima):
        check_maxima(t, f)
    if len(set(turn_maxima)) != len(turn_maxima) or len(set(forward_maxima)) != len(forward_maxima):
        raise ValueError(
            f"grid values repeat: turn maxima {turn_maxima}, forward maxima {forward_maxima}"
        )
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1 per variant per pair; got {episodes}")
    variants = tuple(check_variant(v) for v in variants)
    kwargs = {
        "episodes": episodes,
        "first_seed": first_seed,
        "agent_seed": agent_seed,
        "max_steps": max_steps,
    }
    pairs = list(itertools.product(turn_maxima, forward_maxima))
    tasks = [(v, t, f, kwargs) for t, f in pairs for v in variants]
    if workers > 1:
        with multiprocessing.get_context("spawn").Pool(workers) as pool:
            cells = pool.map(_run_task, tasks, chunksize=1)
    else:
        cells = [_run_task(task) for task in tasks]
    n = len(variants)
    results = tuple(
        PairResult(t, f, tuple(cells[i * n : (i + 1) * n])) for i, (t, f) in enumerate(pairs)
    )
    return GridSearch(
        turn_maxima,
        forward_maxima,
        episodes,
        variants,
        first_seed,
        agent_seed,
        max_steps,
        results,
    )


def write_json(search: GridSearch, path: str) -> None:
    """The search's :meth:`GridSearch.to_json` as a JSON file."""
    with open(path, "w") as f:
        json.dump(search.to_json(), f, separators=(",", ":"))
        f.write("\n")
