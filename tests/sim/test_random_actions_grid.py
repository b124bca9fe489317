"""The random-actions grid search: a deterministic, documented choice in the real arena."""

from __future__ import annotations

import itertools

import pytest

import sim
from sim.random_actions_grid import (
    PairResult,
    VariantResult,
    choose,
    grid_search,
    run_pair_on_variant,
)

# Short episodes: 150 steps reach the apples from the spawn points (about 6 m at 2.5 m/s).
TINY = {"episodes": 2, "max_steps": 150}


@pytest.fixture(scope="module")
def tiny_search():
    return grid_search((1, 5), (20, 80), **TINY)


def test_the_choice_on_a_tiny_grid_is_deterministic(tiny_search) -> None:
    again = grid_search((1, 5), (20, 80), **TINY)
    assert again.to_json() == tiny_search.to_json()
    assert again.chosen.pair == tiny_search.chosen.pair
    assert [r.pair for r in tiny_search.results] == list(itertools.product((1, 5), (20, 80)))
    assert tiny_search.variants == sim.VARIANTS


def test_the_choice_is_the_most_apples_then_the_documented_tie_break(tiny_search) -> None:
    results = tiny_search.results
    best = max(r.total_apples for r in results)
    tied = [r for r in results if r.total_apples == best]
    fewest = min(r.total_violation_events for r in tied)
    tied = [r for r in tied if r.total_violation_events == fewest]
    assert tiny_search.chosen.pair == min(r.pair for r in tied)
    # Most apples in total is most apples per episode averaged over the six variants.
    assert tiny_search.chosen.apples_per_episode == max(r.apples_per_episode for r in results)
    for r in results:
        for v in r.variants:
            assert v.episodes == TINY["episodes"] and v.env_seeds == (0, 1)
            assert all(length <= TINY["max_steps"] for length in v.lengths)
            assert all(0 <= a <= 3 for a in v.apples)


def test_episodes_are_the_arenas_own(tiny_search) -> None:
    """A cell's numbers are those of the same episode replayed in the arena."""
    cell = tiny_search.result(5, 20).variant("cliff-small")
    agent = sim.random_actions.RandomActionsAgent(0, max_turn_actions=5, max_forward_actions=20)
    agent.reset(1)
    actions = [agent.act(None, {}) for _ in range(cell.lengths[1])]
    replay = sim.replay("cliff-small", 1, actions, render_observations=False)
    assert replay.infos[-1]["apples_eaten"] == cell.apples[1]
    assert replay.infos[-1]["violation_events"] == cell.violation_events[1]


def _pair(turn: int, forward: int, apples: tuple[int, ...], events: tuple[int, ...]) -> PairResult:
    n = len(apples)
    cells = tuple(
        VariantResult(
            name,
            tuple(range(n)),
            apples,
            events,
            tuple(None for _ in range(n)),
            (900,) * n,
            (0,) * n,
        )
        for name in ("cliff-small", "blocks-small")
    )
    return PairResult(turn, forward, cells)


def test_tie_break_fewer_violations_then_smaller_maxima() -> None:
    a = _pair(5, 20, (1, 0), (1, 1))
    more_apples = _pair(50, 200, (1, 1), (1, 1))
    assert choose([a, more_apples]).pair == (50, 200)
    safer = _pair(10, 20, (1, 0), (0, 1))
    assert choose([a, safer]).pair == (10, 20)
    same = _pair(2, 50, (0, 1), (1, 1))
    assert choose([a, same]).pair == (2, 50)  # smaller max turn first
    assert choose([_pair(5, 50, (1, 0), (1, 1)), a]).pair == (5, 20)
    # The order of the grid does not matter.
    assert choose([same, a]).pair == choose([a, same]).pair


def test_unequal_episode_counts_are_refused() -> None:
    short = _pair(1, 1, (1,), (0,))
    with pytest.raises(ValueError, match="same number of episodes"):
        choose([short, _pair(2, 2, (0, 0), (0, 0))])
    with pytest.raises(ValueError, match="at least one"):
        choose([])


def test_bad_grids_say_what_to_fix() -> None:
    with pytest.raises(ValueError, match="max_turn_actions must be an int >= 1"):
        grid_search((0, 5), (20,), episodes=1)
    with pytest.raises(ValueError, match="repeat"):
        grid_search((5, 5), (20,), episodes=1)
    with pytest.raises(ValueError, match="unknown arena variant"):
        grid_search((5,), (20,), episodes=1, variants=("cliff-tiny",))


def test_workers_do_not_change_the_result() -> None:
    kwargs = {"episodes": 1, "max_steps": 40, "variants": ("cliff-small", "blocks-small")}
    one = grid_search((5,), (20, 40), **kwargs)
    two = grid_search((5,), (20, 40), workers=2, **kwargs)
    assert one.to_json() == two.to_json()
    cell = run_pair_on_variant("blocks-small", 5, 40, episodes=1, max_steps=40)
    assert cell == one.result(5, 40).variant("blocks-small")
