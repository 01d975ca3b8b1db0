"""``RunSummary``: what a ``fit`` or ``validate`` produced, printed at its end and written to the wandb run summary.

A stage names its summary in two class attributes: ``summary_stage`` (``avfe`` | ``pretrain`` | ``grpo``) and
``summary_metrics``, ``Headline`` fields as tuples ``(key, unit, baseline_key, baseline)`` (the first is the
headline, which the stage also shows in the progress bar); an optional ``summary_note`` adds a line. The
summary gives each metric beside its baseline, the checkpoint, the seed and the next command in the stage chain
(README: AVFE, pre-training, GRPO, evaluation). ``train.py`` adds this callback to every run.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import WandbLogger

from roxdrive.checkpoints import STAGE_COMMANDS

#: the command after each stage in the chain (``{checkpoint}``: the checkpoint the fit wrote).
NEXT_COMMANDS = {
    "avfe": STAGE_COMMANDS["pretrain"],
    "pretrain": STAGE_COMMANDS["grpo"],
    "grpo": "python train.py test --config configs/eval.yaml --model.init_args.planner {checkpoint}",
}


@dataclass(frozen=True)
class Headline:
    """One summary line: ``key`` (a logged metric) in ``unit``, beside ``baseline_key`` called ``baseline``."""

    key: str
    unit: str = ""
    baseline_key: str | None = None
    baseline: str = ""


def _value(metrics: Mapping[str, float], key: str | None) -> float | None:
    value = metrics.get(key) if key is not None else None
    return None if value is None or not math.isfinite(float(value)) else float(value)


def summary_lines(stage: str, fn: str, headlines: Sequence[Headline], metrics: Mapping[str, float],
                  checkpoint: str | None, seed: str | None, note: str | None = None) -> list[str]:
    """The summary of a ``fn`` (``fit`` | ``validate``) of ``stage``: one line per headline present in ``metrics``
    (``key value unit (baseline value unit)``), the note, the checkpoint, the seed and, after a fit, the next
    command."""
    lines = [f"{stage} {fn} summary:"]
    for h in headlines:
        value = _value(metrics, h.key)
        if value is None:
            continue
        line = f"  {h.key} {value:.3g}{' ' + h.unit if h.unit else ''}"
        base = _value(metrics, h.baseline_key)
        if base is not None:
            line += f" ({h.baseline} {base:.3g}{' ' + h.unit if h.unit else ''})"
        lines.append(line)
    if len(lines) == 1:
        lines.append("  no validation metrics (validation did not run)")
    if note:
        lines.append(f"  baseline: {note}")
    lines.append(f"  checkpoint: {checkpoint or 'none written'}")
    if seed is not None:
        lines.append(f"  seed: {seed}")
    if fn == "fit" and stage in NEXT_COMMANDS:
        lines.append(f"  next: {NEXT_COMMANDS[stage].format(checkpoint=checkpoint or f'runs/{stage}/checkpoints/last.ckpt')}")
    return lines


class RunSummary(Callback):
    """Print ``summary_lines`` at the end of ``fit`` and ``validate`` and put them in each wandb run's summary
    (``summary/text`` and ``summary/<metric>``); a module without ``summary_stage`` gets none."""

    def on_fit_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self._report(trainer, pl_module, "fit", self._checkpoint(trainer))

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if trainer.state.fn == "validate":
            self._report(trainer, pl_module, "validate", trainer.ckpt_path)

    @staticmethod
    def _checkpoint(trainer: Trainer) -> str | None:
        for cb in trainer.checkpoint_callbacks:
            if isinstance(cb, ModelCheckpoint) and (cb.last_model_path or cb.best_model_path):
                return cb.last_model_path or cb.best_model_path
        return None

    def _report(self, trainer: Trainer, pl_module: LightningModule, fn: str, checkpoint: str | None) -> None:
        stage = getattr(pl_module, "summary_stage", None)
        if stage is None or not trainer.is_global_zero or trainer.sanity_checking:
            return
        headlines = [Headline(*h) for h in getattr(pl_module, "summary_metrics", ())]
        metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if v.numel() == 1}
        lines = summary_lines(stage, fn, headlines, metrics, checkpoint, os.environ.get("PL_GLOBAL_SEED"),
                              getattr(pl_module, "summary_note", None))
        print("\n".join(lines), flush=True)
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.experiment.summary.update(
                    {"summary/text": "\n".join(lines), "summary/checkpoint": checkpoint or "",
                     **{f"summary/{k}": metrics[k] for h in headlines for k in (h.key, h.baseline_key)
                        if k in metrics}})
