"""Wall-clock sections of a training step, shared by every stage (Lightning-free).

A stage wraps the parts of its step in ``timer.section(name)``; ``pop`` hands the seconds since the last pop
to the per-update log and adds them to ``totals``, which ``roxdrive.callbacks.StageTimer`` prints at the end of a run
beside the loop's own time (framework, data loading, validation). ``count`` adds to a throughput counter
(e.g. the scene rollouts of a GRPO update). ``clock`` is wall time by default; ``time.process_time`` (CPU seconds
of the process) measures the same on a machine shared with other jobs.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager, nullcontext


class Timer:
    """Seconds of ``clock`` per named section since the last ``pop`` (``seconds``) and over the run (``totals``)."""

    def __init__(self, clock: Callable[[], float] = time.perf_counter):
        self.clock = clock
        self.seconds: dict[str, float] = defaultdict(float)
        self.totals: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        start = self.clock()
        try:
            yield
        finally:
            self.seconds[name] += self.clock() - start

    def count(self, name: str, n: int) -> None:
        """Add ``n`` to the run's counter ``name`` (its rate per second is printed in the run's summary)."""
        self.counts[name] += n

    def pop(self) -> dict[str, float]:
        """The seconds since the last pop (also added to ``totals``); the sections start again from zero."""
        out, self.seconds = dict(self.seconds), defaultdict(float)
        for name, seconds in out.items():
            self.totals[name] += seconds
        return out


def section(timer: Timer | None, name: str) -> AbstractContextManager:
    """``timer.section(name)``, or a no-op when there is no timer."""
    return timer.section(name) if timer is not None else nullcontext()
