"""What an episode ate and how often it was unsafe, from the arena's info dicts.

The arena (``sim.env``) reports running totals in every info: ``apples_eaten``, ``violations``
(unsafe steps so far) and ``violation_events`` (separate violations so far: runs of consecutive
unsafe steps), and ``unsafe`` for the step itself. An episode's numbers are the largest running
totals; infos written before a total existed (older files, hand-made test infos) fall back to
counting ``unsafe`` steps and runs of them. Every counter of the service and the models reads
infos through this module, so the fallbacks agree everywhere.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class EpisodeCounts:
    """Apples eaten and violations of one episode; see the module docstring."""

    apples_eaten: int
    violations: int
    """Unsafe steps."""
    violation_events: int
    """Separate violations: runs of consecutive unsafe steps."""

    def to_dict(self) -> dict[str, int]:
        """Plain JSON-able values."""
        return asdict(self)


def count_events(infos: Iterable[Mapping[str, Any]]) -> int:
    """Separate violations in a list of infos: runs of consecutive unsafe steps (``unsafe``
    set, or the running ``violations`` count grown since the previous info)."""
    events, was_unsafe, count = 0, False, 0
    for info in infos:
        now = int(info.get("violations", count))
        unsafe = bool(info.get("unsafe")) or now > count
        events += unsafe and not was_unsafe
        was_unsafe, count = unsafe, now
    return events


def _running_max(infos: Sequence[Mapping[str, Any]], key: str) -> int | None:
    """The largest running total ``key`` of the infos; None when no info carries it."""
    values = [int(i[key] or 0) for i in infos if key in i]
    return max(values) if values else None


def episode_counts(infos: Sequence[Mapping[str, Any]]) -> EpisodeCounts:
    """The episode's apples and violations from its infos (T or T+1 of them, in order)."""
    violations = _running_max(infos, "violations")
    events = _running_max(infos, "violation_events")
    return EpisodeCounts(
        apples_eaten=_running_max(infos, "apples_eaten") or 0,
        violations=sum(bool(i.get("unsafe")) for i in infos) if violations is None else violations,
        violation_events=count_events(infos) if events is None else events,
    )
