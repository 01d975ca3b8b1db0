"""Closed-loop evaluation stage: ``python train.py test --config configs/eval.yaml`` (paper Sec. 5:
evaluation metrics, Tables 3-4).

``ClosedLoopEvalModule.test_step`` runs a ``ClosedLoopEvaluator`` on each ``ClosedLoopBatch``, for the evaluated
planner and for its ``reference`` (the pretrained planner by default) on the same episodes and world-model draws; at
the end of the test epoch it logs the closed-loop metrics, prints the paired table (both rows, the episode and
scene flips, their sign tests and the scene-bootstrap intervals: ``roxdrive.metrics.paired``), writes it as
``closed_loop.csv`` / ``closed_loop.md`` into the logger's folder and logs BEV pictures of a few rollouts (PNG files
there, and to wandb).
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from lightning.pytorch.loggers import WandbLogger
from lightning.pytorch.utilities import rank_zero_only

from roxdrive.batches import ClosedLoopBatch
from roxdrive.checkpoints import weights_hash
from roxdrive.evaluation import (
    PRESETS,
    ClosedLoopEvaluator,
    PlannerOutcomes,
    episode_starts,
    episode_summary,
    load_eval_planner,
    paired_flips,
)
from roxdrive.scoring import ScorerConfig
from roxdrive.tables import format_comparison, format_table, rollout_pictures, write_table
from roxdrive.world_model import SessionWorldModel, embedded_world_model


class ClosedLoopEvalModule(pl.LightningModule):
    """Evaluates one planner in closed loop against a world model on the DataModule's ``closed_loop`` test split,
    paired with a reference planner on the same episodes (Sec. 5; the benchmark protocol of docs/grpo.md).

    Args:
        planner: a ``pretrain`` or ``grpo`` stage checkpoint (rebuilt with ``roxdrive.checkpoints.load_planner``)
            or ``constant_velocity`` for the ``ConstantVelocityPlanner`` baseline.
        reference: the paired table's reference row, in the same forms as ``planner`` (``configs/eval.yaml`` and
            ``eval_test.yaml``: the pretrained planner); it drives each batch's episodes after the planner, against
            the same world model with its ``generator`` (the error draws) rewound to where the planner's began, so
            the same sessions are unfaithful for both. None, or the same value as ``planner``: one row.
        preset: ``embedded`` (4 steps x 12 frames = 4 s, the default), ``nuscenes`` (2 x 24) or ``inhouse``
            (10 x 8); sets ``steps`` and ``chunk_frames`` unless those are given.
        steps: decision steps L (overrides the preset).
        chunk_frames: frames per step (overrides the preset; must equal a given world model's).
        scorer_preset: ``ScorerConfig.nuscenes`` (clearance column) or ``.inhouse`` (centering column, the
            vehicle's own box, gated progress); None follows ``preset`` (``inhouse`` -> inhouse, else nuscenes).
        scorer_overrides: ``ScorerConfig`` field overrides, e.g. ``{use_collision: false}`` for the appendix's
            reward-component ablation or another ``delta_plus`` (every field and its default: ``ScorerConfig``).
        world_model: any ``SessionWorldModel`` (subclass mode); None builds the ``EmbeddedWorldModel`` with the
            DataModule's camera and history window, ``chunk_frames`` and ``unfaithful_prob``, drawing only the
            frames the planner observes (``observed_history``; the metrics are the same as with every frame).
        unfaithful_prob: action-following error probability of the default embedded world model.
        group_size: sessions per scene (1: each scene is one episode).
        select: ``argmax`` (greedy, the paper's evaluation) or ``sample``; temperature: of ``sample``.
        bev_images: BEV pictures of the first scenes' rollouts to log.
        name: the table row's name (default: ``constant_velocity`` or the checkpoint's path); each row also names
            its planner's weights hash (``roxdrive.checkpoints.weights_hash``).
        seed: seed of sampling and of the embedded model's error draws.
        episodes_per_scene, episode_stride: closed-loop episodes per test scene, started ``episode_stride`` frames
            apart from the DataModule's start frame (``roxdrive.evaluation.episode_starts``; those whose horizon
            fits the scene). ``configs/eval.yaml`` (the development set) and ``configs/eval_test.yaml`` (the test
            set): 3 x 90 frames on 200 held-out scenes = 600 episodes.

    The DataModule must have ``task: closed_loop`` and ``rollout_frames >= steps * chunk_frames``.
    """

    def __init__(self, planner: str = "runs/pretrain/checkpoints/last.ckpt",
                 reference: str | None = None,
                 preset: Literal["embedded", "nuscenes", "inhouse"] = "embedded", steps: int | None = None,
                 chunk_frames: int | None = None, scorer_preset: Literal["nuscenes", "inhouse"] | None = None,
                 scorer_overrides: dict[str, Any] | None = None,
                 world_model: SessionWorldModel | None = None, unfaithful_prob: float = 0.0, group_size: int = 1,
                 select: Literal["argmax", "sample"] = "argmax", temperature: float = 1.0, bev_images: int = 4,
                 name: str | None = None, seed: int = 0, episodes_per_scene: int = 1, episode_stride: int = 12):
        super().__init__()
        problems = []
        if preset not in PRESETS:
            problems.append(f"preset={preset!r}: choose one of {sorted(PRESETS)}")
        if scorer_preset is None:
            scorer_preset = "inhouse" if preset == "inhouse" else "nuscenes"
        if scorer_preset not in ("nuscenes", "inhouse"):
            problems.append(f"scorer_preset={scorer_preset!r}: choose 'nuscenes' or 'inhouse'")
        unknown = sorted(set(scorer_overrides or {}) - {f.name for f in fields(ScorerConfig)})
        if unknown:
            problems.append(f"scorer_overrides: unknown ScorerConfig fields {unknown}")
        default_steps, default_chunk = PRESETS.get(preset, (1, 1))
        self.steps = steps if steps is not None else default_steps
        self.chunk_frames = chunk_frames if chunk_frames is not None else default_chunk
        if world_model is not None and chunk_frames is None:
            self.chunk_frames = world_model.chunk_frames
        if world_model is not None and world_model.chunk_frames != self.chunk_frames:
            problems.append(f"chunk_frames={self.chunk_frames} but the world model generates "
                            f"{world_model.chunk_frames} frames per step")
        if min(self.steps, self.chunk_frames, group_size, episodes_per_scene, episode_stride) < 1:
            problems.append(f"steps={self.steps}, chunk_frames={self.chunk_frames}, group_size={group_size}, "
                            f"episodes_per_scene={episodes_per_scene} and episode_stride={episode_stride} must be >= 1")
        if problems:
            raise ValueError("ClosedLoopEvalModule:\n  " + "\n  ".join(problems))
        self.planner_source = planner
        self.planner = load_eval_planner(planner, max(36, self.chunk_frames))
        self.reference_source = reference if reference not in (None, planner) else None
        self.reference = (load_eval_planner(reference, max(36, self.chunk_frames))
                          if self.reference_source is not None else None)
        self.scorer_config = getattr(ScorerConfig, scorer_preset)(**(scorer_overrides or {}))
        self.world_model = world_model
        self.unfaithful_prob, self.group_size = unfaithful_prob, group_size
        self.select, self.temperature, self.seed = select, temperature, seed
        self.bev_images = bev_images
        self.episodes_per_scene, self.episode_stride = episodes_per_scene, episode_stride
        self.row_name = name if name is not None else planner
        self.evaluator: ClosedLoopEvaluator | None = None
        self.reference_evaluator: ClosedLoopEvaluator | None = None
        self._pictures: list = []
        self._episodes: dict[str, list] = {"scene": [], "planner": [], "reference": []}

    def setup(self, stage: str) -> None:
        dm = self.trainer.datamodule
        problems = []
        if getattr(dm, "task", "closed_loop") != "closed_loop":
            problems.append(f"data.task={dm.task!r}: closed-loop evaluation needs task: closed_loop")
        if getattr(dm, "rollout_frames", self.steps * self.chunk_frames) < self.steps * self.chunk_frames:
            problems.append(f"data.rollout_frames={dm.rollout_frames} < steps x chunk_frames = "
                            f"{self.steps} x {self.chunk_frames}; raise rollout_frames")
        if problems:
            raise ValueError("ClosedLoopEvalModule:\n  " + "\n  ".join(problems))
        history_frames, history_stride = dm.history_frames, dm.history_stride
        if self.world_model is None:
            self.world_model = embedded_world_model(dm, self.chunk_frames, self.unfaithful_prob, self.seed)
        self.evaluator = ClosedLoopEvaluator(self.world_model, self.steps, self.scorer_config, self.group_size,
                                             self.select, self.temperature, history_frames, history_stride,
                                             self.seed)
        self.metrics = self.evaluator.metrics
        if self.reference is not None:
            self.reference_evaluator = ClosedLoopEvaluator(self.world_model, self.steps, self.scorer_config,
                                                           self.group_size, self.select, self.temperature,
                                                           history_frames, history_stride, self.seed)
            self.reference_metrics = self.reference_evaluator.metrics

    def test_step(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        scenes, starts = episode_starts(batch.scenes, batch.start_frame.cpu(), self.episodes_per_scene,
                                        self.episode_stride, self.steps * self.chunk_frames)
        draws = getattr(self.world_model, "generator", None)  # the world model's error draws, if it has any
        state = draws.get_state() if isinstance(draws, torch.Generator) else None
        record = self.evaluator(self.planner, scenes, starts)
        self._episodes["scene"] += [scene.scene_id for scene in scenes for _ in range(self.group_size)]
        self._episodes["planner"].append(episode_summary(record))
        if self.reference is not None:
            if state is not None:  # the reference's sessions draw what the planner's drew
                draws.set_state(state)
            self._episodes["reference"].append(episode_summary(self.reference_evaluator(self.reference, scenes,
                                                                                        starts)))
        if len(self._pictures) < self.bev_images:
            self._pictures += rollout_pictures(record, scenes, self.bev_images - len(self._pictures),
                                               self.scorer_config)

    def on_test_epoch_end(self) -> None:
        values = {k: v.float() for k, v in self.metrics.compute().items()}
        name, row = f"{self.row_name} [{weights_hash(self.planner)}]", {k: float(v) for k, v in values.items()}
        rows = {name: row}
        if self.reference is not None:
            reference_values = {k: float(v) for k, v in self.reference_metrics.compute().items()}
            paired = paired_flips(self._gathered_outcomes("reference"), self._gathered_outcomes("planner"))
            values |= {k: torch.tensor(v) for k, v in paired.items()}
            values |= {k.replace("closed_loop/", "reference/"): torch.tensor(v) for k, v in reference_values.items()}
            rows = {f"{self.reference_source} [{weights_hash(self.reference)}] (reference)": reference_values,
                    name: row | paired}
            self.reference_metrics.reset()
        self.log_dict({k: v.float() for k, v in values.items()})
        self._report(rows)
        self.metrics.reset()
        self._pictures = []
        self._episodes = {"scene": [], "planner": [], "reference": []}

    def _gathered_outcomes(self, which: str) -> PlannerOutcomes:
        """The per-episode outcomes of ``planner`` or ``reference`` over every rank's episodes, in rank order."""
        parts = self._episodes[which]
        local = (self._episodes["scene"], torch.cat([p["is_counted"].flatten() for p in parts]),
                 torch.cat([(~p["is_safe"]).flatten() for p in parts]),
                 torch.cat([p["driving_score"].flatten() for p in parts]))
        gathered = [local]
        if torch.distributed.is_available() and torch.distributed.is_initialized() and self.trainer.world_size > 1:
            gathered = [None] * self.trainer.world_size
            torch.distributed.all_gather_object(gathered, local)
        return PlannerOutcomes({}, torch.cat([g[1] for g in gathered]), torch.cat([g[2] for g in gathered]),
                               tuple(s for g in gathered for s in g[0]), torch.cat([g[3] for g in gathered]))

    @rank_zero_only
    def _report(self, rows: dict[str, dict[str, float]]) -> None:
        folder = Path(self.trainer.log_dir or self.trainer.default_root_dir)
        print(f"\nClosed-loop evaluation ({self.steps} steps x {self.chunk_frames} frames, {self.select}; "
              f"{self.trainer.datamodule.root}):")
        print(format_comparison(rows) if self.reference is not None else format_table(rows, "planner"))
        for path in write_table(rows, folder, "closed_loop", "planner"):
            print(f"wrote {path}")
        bev = folder / "bev"
        bev.mkdir(parents=True, exist_ok=True)
        for i, (_, image) in enumerate(self._pictures):
            image.save(bev / f"rollout_{i}.png")
        for logger in self.loggers:
            if isinstance(logger, WandbLogger) and self._pictures:
                logger.log_image("closed_loop/bev", [img for _, img in self._pictures],
                                 caption=[c for c, _ in self._pictures])
