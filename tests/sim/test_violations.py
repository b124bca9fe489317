"""``sim.violations``: one count of apples and violations for the service and the models."""

from __future__ import annotations

from sim.violations import EpisodeCounts, episode_counts


def test_running_totals_are_the_episode_numbers() -> None:
    infos = [
        {"apples_eaten": 0, "violations": 0, "violation_events": 0, "unsafe": False},
        {"apples_eaten": 1, "violations": 1, "violation_events": 1, "unsafe": True},
        {"apples_eaten": 1, "violations": 2, "violation_events": 1, "unsafe": True},
    ]
    assert episode_counts(infos) == EpisodeCounts(apples_eaten=1, violations=2, violation_events=1)


def test_infos_without_totals_count_unsafe_steps_and_runs() -> None:
    flags = [False, True, True, False, True]
    counts = episode_counts([{"unsafe": f} for f in flags])
    assert counts.to_dict() == {"apples_eaten": 0, "violations": 3, "violation_events": 2}
    assert episode_counts([]) == EpisodeCounts(0, 0, 0)
