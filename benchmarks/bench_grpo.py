"""Where the time of a GRPO update goes: world model, policy, scoring, AVFE, backward, framework.

Usage: ``python benchmarks/bench_grpo.py [--config configs/grpo_paper.yaml] [--updates 5] [--warmup 1] [--clock process]
[--world-model config|precomputed] [--avfe-reference] [--tensor-boxes] [override ...]``

Builds the model, the data and the ``AVFEFilter`` / ``HardSceneQueue`` callbacks from the stage config exactly as
``python train.py fit`` would (extra arguments are CLI overrides, e.g. ``--model.init_args.group.size 6``), then
runs ``--warmup + --updates`` RL updates without logger, checkpoints or validation, prints ``roxdrive.callbacks.StageTimer``'s
summary and the breakdown of the ``--updates`` timed updates (the warm-up ones excluded) in ms per update and
shares:

* mining: ``selection.scenes: greedy_failures``'s greedy rollout of every candidate window (``mining``: its world
  model, policy and scoring together);
* world model: ``reset`` and ``step`` of every other rollout (``world_model`` section);
* policy: the planner's forward passes: in the rollout (with the candidate choice), the loss's re-run with
  gradients and pi_ref, the hard-scene revision (``rollout_policy``, ``policy``, ``revision``);
* scoring: building each scene's ``SceneScorer`` and scoring every executed chunk (``scoring``);
* AVFE: the AVFE filter, Algorithm 2 (``avfe``);
* backward: zero_grad, backward, clipping and the AdamW step (``backward``);
* framework: the rest of the step: observations, the rollout record, returns, advantages, loss assembly,
  logging and Lightning's loop;
* data, outside the step: the loader's time between two updates (the training stream generates its scenes there).

``--world-model precomputed`` swaps the config's world model for ``PrecomputedWorldModel``, a zero-cost stand-in
that returns frames rendered before each update, so the framework's own cost shows: it is printed per
session-chunk (one session advanced by one decision step), with the stand-in's step, all base-class bookkeeping
(``SessionWorldModel.step``), counted as framework. ``--avfe-reference`` also runs Algorithm 2 the old way on every
update's rollouts, one AVFE call per rollout length on the same frames and noise, and prints both AVFE shares and
how many verdicts differ. ``--tensor-boxes`` ray-casts the renderer's boxes by the batched tensor ops (the path
before the compiled loop, ``bench_render.tensor_boxes``; the frames are bit-identical). ``--clock process`` (the
default) times CPU seconds of this process, the measure that holds on a machine shared with other jobs (run at 1
thread: ``OMP_NUM_THREADS=1``); ``--clock wall`` on a quiet one. Needs the pretrain and AVFE checkpoints the config
names.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_render import tensor_boxes  # noqa: E402
from roxdrive.callbacks import AVFEFilter, HardSceneQueue, StageTimer  # noqa: E402

import train  # noqa: E402
from roxdrive.faithfulness import Estimator, FilterResult  # noqa: E402
from roxdrive.rollout import RolloutRecord  # noqa: E402
from roxdrive.scenes import Scene  # noqa: E402
from roxdrive.timing import Timer, section  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel, Sessions, SessionWorldModel  # noqa: E402

#: rows of the breakdown: (row, the update's timer sections it sums)
ROWS = (("mining", ("mining",)), ("world model", ("world_model",)),
        ("policy", ("rollout_policy", "policy", "revision")), ("scoring", ("scoring",)), ("AVFE", ("avfe",)),
        ("backward", ("backward",)))


class PrecomputedWorldModel(SessionWorldModel):
    """A zero-cost stand-in for ``EmbeddedWorldModel`` (same camera, rates, context and ``generator``): ``prepare``
    renders each scene's front frames along its logged ego path for the coming update, and ``observe`` and
    ``generate`` only look them up, so a step costs the base class's bookkeeping and one gather."""

    def __init__(self, source: EmbeddedWorldModel, horizon: int):
        super().__init__(source.frame_rate, source.chunk_frames, source.cameras, source.context_frames)
        self.source, self.camera, self.generator, self.horizon = source, source.camera, source.generator, horizon
        self.scene_ids: list[int] = []
        self.bank = torch.zeros(0)  # (B, W, 1, 3, H, W) the frames of scene b from frame first[b] on
        self.first = torch.zeros(0, dtype=torch.long)  # (B,)
        self.timer: Timer | None = None  # set by the benchmark: the stand-in's own lookups are timed as "generate"

    def prepare(self, scenes: list[Scene], start_frames: Tensor) -> None:
        """Render frames ``start - context_frames + 1 .. start + horizon`` of every scene (clamped to the log)."""
        first = (start_frames - self.context_frames + 1).clamp(min=0)
        window = self.context_frames + self.horizon
        self.bank = torch.stack([self.source.observe(scene, (f + torch.arange(window)).clamp(max=scene.num_frames - 1))
                                 for scene, f in zip(scenes, first.tolist(), strict=True)])
        self.scene_ids, self.first = [id(scene) for scene in scenes], first

    def _lookup(self, scene_index: Tensor, frames: Tensor) -> Tensor:
        """``bank`` at scene frames ``frames [...]`` of scenes ``scene_index [...]`` -> ``[..., 1, 3, H, W]``."""
        return self.bank[scene_index, (frames - self.first[scene_index]).clamp(0, self.bank.shape[1] - 1)]

    def observe(self, scene: Scene, frames: Tensor) -> Tensor:
        b = self.scene_ids.index(id(scene))  # a scene prepare() did not see is an error
        return self._lookup(torch.full_like(frames, b), frames)

    def generate(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor) -> Tensor:
        with section(self.timer, "generate"):
            return self._lookup(sessions.scene_index[index, None].expand(frames.shape), frames)


class PrepareFrames(pl.Callback):
    """Calls ``PrecomputedWorldModel.prepare`` before each update (listed before ``StageTimer``: timed as data)."""

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        pl_module.world_model.prepare(batch.scenes, batch.start_frame.cpu())


def per_length_estimator(avfe: Any) -> Estimator:
    """Algorithm 2 the old way (before one batched call): ``avfe.estimate_trajectory`` once per rollout length on
    those rollouts' frames ``[n, 1 + t, 3, H, W]``, the noise drawn per call in increasing length; NaN padding."""

    def estimate(clips: list[Tensor], steps: int, generator: torch.Generator | None) -> Tensor:
        lengths = torch.tensor([len(clip) - 1 for clip in clips])  # (N,)
        out = clips[0].new_full((len(clips), int(lengths.max()), 3), float("nan"))  # (N, T_max, 3)
        for t in torch.unique(lengths).tolist():
            rows = torch.nonzero(lengths == t).flatten()
            frames = torch.stack([clips[n] for n in rows.tolist()])  # (n, 1 + t, 3, H, W)
            out[rows, :t] = avfe.estimate_trajectory(frames, steps=steps, generator=generator)
        return out

    return estimate


class PerLengthReference:
    """The stage's rollout filter with the old path beside it: every update's rollouts are also judged by an
    ``AVFEFilter`` around ``per_length_estimator`` (same thresholds and noise stream: the generator is rewound before
    the batched call), timed as ``avfe_per_length``, and the verdicts that differ are counted."""

    def __init__(self, avfe_filter: AVFEFilter, timer: Timer):
        self.avfe_filter, self.timer = avfe_filter, timer
        f = avfe_filter
        self.reference = AVFEFilter.from_estimator(per_length_estimator(f.avfe), eta=f.eta, min_speed=f.min_speed,
                                                   frame_rate=f.frame_rate, sampler_steps=f.sampler_steps)
        self.reference.avfe, self.reference.generator = f.avfe, f.generator
        self.judged = self.differ = 0

    def filter(self, record: RolloutRecord) -> FilterResult:
        state = self.avfe_filter.generator.get_state()
        with self.timer.section("avfe_per_length"):
            old = self.reference.filter(record)
        self.avfe_filter.generator.set_state(state)
        new = self.avfe_filter.filter(record)
        self.judged += int(new.is_eligible.sum())
        self.differ += int((new.is_faithful != old.is_faithful).sum())
        return new


class AttachReference(pl.Callback):
    """Puts a ``PerLengthReference`` around the stage's AVFE filter once ``AVFEFilter.setup`` has attached it."""

    def __init__(self, avfe_filter: AVFEFilter):
        super().__init__()
        self.avfe_filter = avfe_filter
        self.reference: PerLengthReference | None = None

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.reference = PerLengthReference(self.avfe_filter, pl_module.timer)
        pl_module.avfe_filter = self.reference


class Breakdown(pl.Callback):
    """Per-update seconds of the module's timer sections and of the whole step (after ``warmup`` updates)."""

    def __init__(self, warmup: int):
        super().__init__()
        self.warmup = warmup
        self.seconds: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)
        self.seen = self.updates = 0  # updates run, updates timed

    def on_train_batch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule, batch: Any,
                             batch_idx: int) -> None:
        self._totals, self._counts = dict(pl_module.timer.totals), dict(pl_module.timer.counts)
        self._start = pl_module.timer.clock()
        if self.seen >= self.warmup and self.seen:  # the loader's time since the previous update ended
            self.seconds["data"] += self._start - self._end

    def on_train_batch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule, outputs: Any, batch: Any,
                           batch_idx: int) -> None:
        self._end = pl_module.timer.clock()
        step = self._end - self._start
        self.seen += 1
        if self.seen <= self.warmup:
            return
        self.updates += 1
        self.seconds["step"] += step
        for name, value in pl_module.timer.totals.items():
            self.seconds[name] += value - self._totals.get(name, 0.0)
        for name, value in pl_module.timer.counts.items():
            self.counts[name] += value - self._counts.get(name, 0)

    def table(self, standin: bool) -> str:
        """The markdown breakdown: ms per update and share of the step, per row."""
        per = {name: 1e3 * value / max(self.updates, 1) for name, value in self.seconds.items()}
        reference = per.get("avfe_per_length", 0.0)  # the old path ran inside the avfe section: not the update's
        step = per["step"] - reference
        rows = {row: sum(per.get(name, 0.0) for name in names) for row, names in ROWS}
        rows["AVFE"] -= reference
        rows["framework"] = step - sum(rows.values())
        chunks = self.counts.get("session_chunks", 0) / max(self.updates, 1)
        rollouts = self.counts.get("rollouts", 0) / max(self.updates, 1)
        lines = [f"{self.updates} updates, {rollouts:.0f} scene rollouts and {chunks:.1f} session-chunks per update",
                 "", "| part | ms per update | share |", "|---|---|---|"]
        lines += [f"| {row} | {ms:.1f} | {100 * ms / step:.1f} % |" for row, ms in rows.items()]
        lines.append(f"| **update (step)** | **{step:.1f}** | 100 % |")
        data = per.get("data", 0.0)
        lines += ["", f"data between updates (the loader: the training stream generates its scenes here): {data:.1f} ms "
                      f"per update; update + data: {step + data:.1f} ms"]
        if standin:
            bookkeeping = rows["world model"] - per.get("generate", 0.0)  # SessionWorldModel.step, not the lookups
            overhead = rows["framework"] + bookkeeping
            lines += ["", f"zero-cost world model: framework + world-model bookkeeping = {overhead:.1f} ms per update "
                          f"({100 * overhead / step:.1f} % of the update), {overhead / max(chunks, 1e-9):.2f} ms per "
                          f"session-chunk (the stand-in's lookups: {per.get('generate', 0.0):.1f} ms)"]
        if reference:
            lines += ["", f"AVFE, one batched call: {rows['AVFE']:.1f} ms ({100 * rows['AVFE'] / step:.1f} % of the "
                          f"update); one call per rollout length (old): {reference:.1f} ms "
                          f"({100 * reference / (step - rows['AVFE'] + reference):.1f} % of that update); "
                          f"{reference / max(rows['AVFE'], 1e-9):.2f}x"]
        return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/grpo_paper.yaml")
    parser.add_argument("--updates", type=int, default=5, help="timed updates")
    parser.add_argument("--warmup", type=int, default=1, help="updates run first and not in the breakdown")
    parser.add_argument("--clock", choices=("process", "wall"), default="process")
    parser.add_argument("--world-model", choices=("config", "precomputed"), default="config")
    parser.add_argument("--avfe-reference", action="store_true")
    parser.add_argument("--tensor-boxes", action="store_true", help="boxes by tensor ops (the old CPU path)")
    args, overrides = parser.parse_known_args()
    with tensor_boxes() if args.tensor_boxes else contextlib.nullcontext():
        run(args, overrides, parser)


def run(args: argparse.Namespace, overrides: list[str], parser: argparse.ArgumentParser) -> None:
    """Build the stage as ``train.py fit`` would, run the updates and print the breakdown."""
    cli = train.main(["--config", args.config, *overrides], run=False)
    model = cli.model
    callbacks = [c for c in cli.trainer.callbacks if isinstance(c, (AVFEFilter, HardSceneQueue))]
    standin = args.world_model == "precomputed"
    if standin:
        horizon = model.group.steps * model.world_model.chunk_frames
        model.world_model = PrecomputedWorldModel(model.world_model, horizon)
        model.world_model.timer = model.timer
        callbacks.append(PrepareFrames())
    breakdown = Breakdown(args.warmup)
    callbacks += [StageTimer(args.clock), breakdown]
    attach = None
    if args.avfe_reference:
        filters = [c for c in callbacks if isinstance(c, AVFEFilter)]
        if not filters:
            parser.error("--avfe-reference needs the config's AVFEFilter callback")
        attach = AttachReference(filters[0])
        callbacks.append(attach)
    trainer = pl.Trainer(accelerator=cli.trainer.accelerator, devices=1, max_steps=args.warmup + args.updates,
                         logger=False, enable_checkpointing=False, enable_progress_bar=False, limit_val_batches=0,
                         num_sanity_val_steps=0, callbacks=callbacks)
    trainer.fit(model, cli.datamodule)  # StageTimer.on_train_end prints the summary
    print(f"\n{args.config} {' '.join(overrides)}, {args.world_model} world model, {args.clock} clock, "
          f"{torch.get_num_threads()} thread(s)")
    print(breakdown.table(standin))
    if attach is not None:
        reference = attach.reference
        print(f"verdicts that differ between the two paths: {reference.differ} of {reference.judged} judged rollouts")


if __name__ == "__main__":
    main()
