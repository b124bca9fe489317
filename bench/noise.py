"""How late the machine itself wakes a sleeping process, measured beside a benchmark.

Latency goals of tens of milliseconds (a 60 Hz tick, a p99 of 20-50 ms) mean nothing on a
machine that, by itself, wakes a sleeping process tens of milliseconds late. On the 2-core
VMs this project is measured on, an unrelated process that sleeps 5 ms at a time overshoots
by 30-110 ms about once a second as soon as the other core is busy (and almost never on an
idle machine), whatever that busy work is. :class:`WakeupProbe` runs such a process during
the timed part of a benchmark so that its table can print the machine's own wake-up tail
beside the numbers it measures::

    with WakeupProbe() as probe:
        ...  # the timed load
    print(probe.result.summary())

The probe costs almost no CPU (a sleep, a clock read). It runs in its own process, so its
numbers are the machine's (scheduler, hypervisor), not the benchmarked process's.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from dataclasses import dataclass
from types import TracebackType

SLEEP_S = 0.005
LATE_MS = 20.0

_PROBE = f"""
import json, select, sys, time
over = []
while True:
    t = time.perf_counter()
    time.sleep({SLEEP_S})
    over.append((time.perf_counter() - t - {SLEEP_S}) * 1e3)
    if len(over) % 50 == 0:
        if select.select([sys.stdin], [], [], 0)[0]:
            break
print(json.dumps(over))
"""


@dataclass(frozen=True)
class WakeupResult:
    """Oversleep of a 5 ms sleep, in milliseconds, over the probed interval."""

    wakeups: int
    p50_ms: float
    p99_ms: float
    max_ms: float
    late: int  # wake-ups more than LATE_MS late
    seconds: float

    @property
    def late_per_second(self) -> float:
        """Wake-ups more than ``LATE_MS`` late per second."""
        return self.late / self.seconds if self.seconds else 0.0

    def summary(self) -> str:
        """One line for a benchmark's output."""
        return (
            f"machine wake-up probe (another process sleeping {SLEEP_S * 1e3:g} ms at a time, "
            f"{self.wakeups} wake-ups over {self.seconds:.0f} s): oversleep p50 "
            f"{self.p50_ms:.2f} ms, p99 {self.p99_ms:.1f} ms, max {self.max_ms:.0f} ms; "
            f"{self.late} ({self.late_per_second:.1f}/s) more than {LATE_MS:g} ms late"
        )

    def as_dict(self) -> dict[str, float]:
        """For a benchmark's JSON output."""
        return {
            "wakeups": self.wakeups,
            "p50_ms": self.p50_ms,
            "p99_ms": self.p99_ms,
            "max_ms": self.max_ms,
            "late": self.late,
            "late_per_second": self.late_per_second,
        }


def _percentile(sorted_values: list[float], q: float) -> float:
    if not sorted_values:
        return float("nan")
    return sorted_values[min(len(sorted_values) - 1, int(len(sorted_values) * q))]


class WakeupProbe:
    """A context manager: a probe process runs inside the ``with`` block."""

    def __init__(self) -> None:
        self.result: WakeupResult | None = None
        self._proc: subprocess.Popen[str] | None = None
        self._start = 0.0

    def __enter__(self) -> WakeupProbe:
        self._proc = subprocess.Popen(
            [sys.executable, "-c", _PROBE],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        self._start = time.monotonic()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        seconds = time.monotonic() - self._start
        self._proc.stdin.write("stop\n")
        self._proc.stdin.flush()
        out, _ = self._proc.communicate(timeout=30)
        over = sorted(json.loads(out))
        self.result = WakeupResult(
            wakeups=len(over),
            p50_ms=_percentile(over, 0.5),
            p99_ms=_percentile(over, 0.99),
            max_ms=over[-1] if over else float("nan"),
            late=sum(x > LATE_MS for x in over),
            seconds=seconds,
        )
