"""StageTimer: where the time of a training run went, for every stage (``train.py`` adds it to every run).

It times each training step (``step``: batch start to batch end), the loader's wait between steps
(``data``) and validation (``validation``), counts the samples of every batch, and reads the sections the
module timed inside its step (``pl_module.timer``, a ``roxdrive.timing.Timer``, when it has one). At the end
of ``fit`` it prints seconds and share per section and the throughput; ``framework`` is the part of a step
that is not the module's ``update`` section (Lightning hooks, logging, checkpointing).
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Any, Literal

import lightning.pytorch as pl
from lightning.pytorch.utilities import rank_zero_info

from roxdrive.timing import Timer

CLOCKS = {"wall": time.perf_counter, "process": time.process_time}


class StageTimer(pl.Callback):
    """Loop-level timing and the end-of-run summary (see the module docstring).

    Args:
        clock: ``wall`` (default, ``time.perf_counter``) or ``process`` (``time.process_time``: CPU seconds of the
            process, what a step costs on a machine shared with other jobs; wall time there counts their load).
            The module's timer is switched to the same clock in ``setup``, so sections and loop times add up.
    """

    def __init__(self, clock: Literal["wall", "process"] = "wall"):
        super().__init__()
        if clock not in CLOCKS:
            raise ValueError(f"StageTimer: clock={clock!r}: choose one of {', '.join(CLOCKS)}")
        self.clock, self.clock_name = CLOCKS[clock], clock
        self.seconds: dict[str, float] = defaultdict(float)
        self.samples = 0
        self._marks: dict[str, float] = {}
        self._update_before = 0.0

    @staticmethod
    def _module_timer(pl_module: pl.LightningModule) -> Timer | None:
        timer = getattr(pl_module, "timer", None)
        return timer if isinstance(timer, Timer) else None

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        timer = self._module_timer(pl_module)
        if timer is not None:
            timer.clock = self.clock

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        now = self.clock()
        if "batch_end" in self._marks:  # validation runs between batches too; it is timed on its own
            self.seconds["data"] += now - self._marks.pop("batch_end") - self._marks.pop("validation", 0.0)
        timer = self._module_timer(pl_module)
        self._update_before = timer.totals.get("update", 0.0) if timer is not None else 0.0
        self._marks["batch_start"] = now

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        now = self.clock()
        step = now - self._marks["batch_start"]
        self.seconds["step"] += step
        timer = self._module_timer(pl_module)
        if timer is not None and "update" in timer.totals:
            self.seconds["framework"] += step - (timer.totals["update"] - self._update_before)
        self.samples += len(batch) if hasattr(batch, "__len__") else 1
        self._marks["batch_end"] = now

    def on_validation_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._marks["validation_start"] = self.clock()

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        seconds = self.clock() - self._marks.pop("validation_start")
        self.seconds["validation"] += seconds
        self._marks["validation"] = self._marks.get("validation", 0.0) + seconds

    def summary(self, pl_module: pl.LightningModule) -> str:
        """Seconds and share of every section over the run, and samples (and the module's counts) per second."""
        timer = self._module_timer(pl_module)
        inner = dict(timer.totals) if timer is not None else {}
        counts = dict(timer.counts) if timer is not None else {}
        total = sum(self.seconds.get(k, 0.0) for k in ("step", "data", "validation"))
        steps = self.seconds.get("step", 0.0)
        lines = [f"{type(pl_module).__name__} timing ({self.clock_name} clock) on rank {pl_module.global_rank}: "
                 f"{self.samples} samples, "
                 f"{self.samples / max(steps, 1e-9):.2f} samples/s in the steps, "
                 f"{self.samples / max(total, 1e-9):.2f} samples/s overall ({total:.1f} s)"]
        lines += [f"  {n} {name}: {n / max(inner.get('update', steps), 1e-9):.2f} {name}/s inside the update"
                  for name, n in counts.items()]
        sections = {**inner, **self.seconds}
        lines += [f"  {name:<26}{value:9.1f} s  {100 * value / max(total, 1e-9):5.1f} %"
                  for name, value in sections.items()]
        return "\n".join(lines)

    def on_train_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if self.seconds.get("step"):
            rank_zero_info(self.summary(pl_module))
