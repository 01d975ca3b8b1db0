"""roxdrive.timing.Timer (sections, pop into totals, counts) and roxdrive.callbacks.StageTimer on a two-step fit."""

import time

import lightning.pytorch as pl
import pytest
from lightning.pytorch.demos.boring_classes import BoringModel
from roxdrive.callbacks import StageTimer

from roxdrive.timing import Timer, section


def test_timer_pops_sections_into_totals_and_counts():
    timer = Timer()
    with timer.section("a"):
        time.sleep(0.01)
    with section(timer, "a"):
        pass
    with section(None, "a"):  # no timer: a no-op
        pass
    timer.count("rollouts", 3)
    first = timer.pop()
    assert set(first) == {"a"} and first["a"] >= 0.01
    assert timer.pop() == {} and timer.totals["a"] == pytest.approx(first["a"])
    timer.count("rollouts", 2)
    assert timer.counts["rollouts"] == 5


class TimedBoring(BoringModel):
    def __init__(self):
        super().__init__()
        self.timer = Timer()

    def training_step(self, batch, batch_idx):
        with self.timer.section("update"):
            out = super().training_step(batch, batch_idx)
        self.timer.count("samples", len(batch))
        self.timer.pop()
        return out


def test_stage_timer_times_steps_data_and_the_module_sections():
    stage_timer = StageTimer()
    module = TimedBoring()
    trainer = pl.Trainer(max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
                         enable_checkpointing=False, limit_val_batches=0, accelerator="cpu",
                         callbacks=[stage_timer])
    trainer.fit(module)
    assert stage_timer.samples == 2  # BoringModel batches hold one sample
    assert stage_timer.seconds["step"] >= module.timer.totals["update"] > 0
    assert 0 <= stage_timer.seconds["framework"] <= stage_timer.seconds["step"]
    summary = stage_timer.summary(module)
    assert "TimedBoring timing" in summary and "update" in summary and "samples/s" in summary


def test_stage_timer_process_clock_counts_cpu_seconds_not_sleep():
    """``clock="process"`` times CPU seconds of the process (a shared machine's measure), for the loop and, switched
    in setup, the module's sections alike; a sleep costs none of them."""

    class SleepyBoring(TimedBoring):
        def training_step(self, batch, batch_idx):
            with self.timer.section("sleep"):
                time.sleep(0.05)
            return super().training_step(batch, batch_idx)

    stage_timer, module = StageTimer(clock="process"), SleepyBoring()
    trainer = pl.Trainer(max_steps=2, logger=False, enable_progress_bar=False, enable_model_summary=False,
                         enable_checkpointing=False, limit_val_batches=0, accelerator="cpu",
                         callbacks=[stage_timer])
    trainer.fit(module)
    assert module.timer.clock is time.process_time
    assert module.timer.totals["sleep"] < 0.05 and stage_timer.seconds["step"] >= module.timer.totals["update"]
    assert "process clock" in stage_timer.summary(module)
    with pytest.raises(ValueError, match="clock"):
        StageTimer(clock="gpu")
