"""Stage 2: scene-level closed-loop GRPO on world-model rollouts (paper Sec. 4.1, Sec. 4.3 Eqs. 8-13, Eq. 4,
Algorithms 1-2, App. F).

``python train.py fit --config configs/grpo.yaml`` trains a copy pi_theta of the pretrained planner against a
frozen world model. Every ``training_step`` is one iteration of Algorithm 1 and ONE optimizer step: the update
itself (select windows -> rollout -> AVFE filter -> returns -> group advantages -> hard-scene admission -> losses)
is ``roxdrive.grpo_update.GRPOUpdate``'s; this module adds alpha L_hard every ``HardSceneQueue.every_n_updates``
updates, steps the optimiser and logs (``roxdrive.stages.grpo_logging``). The RL gradient is clipped to
``optimisation.gradient_clip`` (10) and the revision gradient to the queue's (30) before they are summed into the
one AdamW step of Eq. 4 (Algorithm 1 lines 19-20), so ``trainer.global_step``, ``trainer.max_steps`` and the
learning-rate schedule all count RL updates.

The group modes are ``roxdrive.rollout.GROUP_MODES`` (``group.mode``), the scene selections
``roxdrive.grpo_update.SCENE_SELECTIONS`` (``selection.scenes``); the math and the hard-scene admission rule are
``roxdrive.grpo``'s, the filter rule ``roxdrive.faithfulness``'s. The AVFE filter and the queue are callbacks
(``roxdrive.callbacks.AVFEFilter``, ``roxdrive.callbacks.HardSceneQueue``) that attach themselves in their ``setup`` to
``avfe_filter`` (a ``roxdrive.faithfulness.RolloutFilter``) and ``hard_queue`` (a ``roxdrive.grpo.HardSceneReplay``);
without the filter every rollout is kept ("RL w. All Rollouts"), without the queue there is no revision. The step's
sections are timed with ``self.timer`` (logged as ``time/*``); ``roxdrive.callbacks.StageTimer`` adds the loop's time and
prints the run's summary.

All G sessions of a scene are opened, rolled out and scored on the rank that drew the scene, so a group's
statistics never cross ranks; under DDP only gradients are averaged.
"""

from __future__ import annotations

import copy
import random
from dataclasses import asdict
from typing import Any, Literal

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.loggers import WandbLogger
from torch import Tensor, nn

from roxdrive import grpo
from roxdrive.batches import ClosedLoopBatch
from roxdrive.checkpoints import CheckpointError, load_planner, load_stage_checkpoint, same_anchors, stamp
from roxdrive.evaluation import ClosedLoopEvaluator, ClosedLoopMetrics, episode_starts
from roxdrive.faithfulness import RolloutFilter
from roxdrive.grpo_update import (
    AdvantageConfig,
    GroupConfig,
    GRPOUpdate,
    OptimisationConfig,
    RegularisationConfig,
    SelectionConfig,
    UpdateResult,
    ValidationConfig,
    zero_through_parameters,
)
from roxdrive.losses import imitation_loss
from roxdrive.planner import Planner, parameter_groups
from roxdrive.rollout import RolloutRecord
from roxdrive.scoring import ScorerConfig
from roxdrive.stages.grpo_logging import timing_statistics, update_statistics
from roxdrive.tables import rollout_pictures
from roxdrive.timing import Timer
from roxdrive.vocabulary import VocabularyError
from roxdrive.world_model import EmbeddedWorldModel, SessionWorldModel, embedded_world_model

#: state_dict prefixes that are never saved: pi_ref is rebuilt from ``planner_checkpoint``, a world model that is an
#: ``nn.Module`` from its own config.
FROZEN_PREFIXES = ("reference.", "world_model.", "val_world_model.")


def _numpy_state() -> list:
    """NumPy's global RNG state in plain Python types (checkpoints load with ``weights_only=True``)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)]


def _python_state() -> list:
    """Python's global RNG state as lists (checkpoints load with ``weights_only=True``); ``random.setstate``
    takes it back as ``(version, tuple(internal), gauss)``."""
    version, internal, gauss = random.getstate()
    return [version, list(internal), gauss]


def setup_problems(dm: Any, policy: Planner, vocabulary_rate: float, world_model: SessionWorldModel,
                   val_world_model: SessionWorldModel, steps: int) -> list[str]:
    """What does not fit between the DataModule ``dm``, the policy and the world models (each a sentence that
    says which setting to change)."""
    chunk = world_model.chunk_frames
    problems = []
    if getattr(dm, "task", None) != "closed_loop":
        problems.append(f"data.init_args.task is {getattr(dm, 'task', None)!r}; set it to closed_loop")
    if steps * chunk > dm.rollout_frames:
        problems.append(f"group.steps x chunk_frames = {steps} x {chunk} exceeds data.init_args.rollout_frames="
                        f"{dm.rollout_frames}; raise rollout_frames or take fewer steps")
    if val_world_model.chunk_frames != chunk:
        problems.append(f"val_world_model generates {val_world_model.chunk_frames} frames per step, the training "
                        f"world model {chunk}; make them equal")
    if chunk > policy.horizon:
        problems.append(f"the world model's chunk_frames={chunk} exceeds the planner's horizon {policy.horizon}")
    if dm.future_frames != policy.horizon:
        problems.append(f"data.init_args.future_frames={dm.future_frames} must equal the planner's horizon "
                        f"{policy.horizon} (hard-scene revision reads expert futures)")
    history = getattr(policy, "history_frames", dm.history_frames)
    if history != dm.history_frames:
        problems.append(f"data.init_args.history_frames={dm.history_frames} but the planner reads {history}")
    for name, model in (("world_model", world_model), ("val_world_model", val_world_model)):
        camera = getattr(model, "camera", None)
        if camera is not None and camera != dm.camera_config():
            problems.append(f"the {name}'s camera {camera} differs from the data's {dm.camera_config()}")
        if abs(model.frame_rate - dm.frame_rate) > 1e-6:
            problems.append(f"{name} at {model.frame_rate} Hz, data at {dm.frame_rate} Hz")
        observed = getattr(model, "observed_history", None)
        if observed is not None and tuple(observed) != (dm.history_frames, dm.history_stride):
            problems.append(f"the {name} draws the frames of observed_history={tuple(observed)}, but the planner "
                            f"observes (history_frames, history_stride) = ({dm.history_frames}, "
                            f"{dm.history_stride}): set them equal")
    if abs(vocabulary_rate - dm.frame_rate) > 1e-6:
        problems.append(f"the planner's vocabulary is at {vocabulary_rate} Hz but the data runs at {dm.frame_rate} Hz")
    if getattr(dm, "stream_renderers", False) and not callable(getattr(world_model, "adopt_renderers", None)):
        problems.append(f"data.init_args.stream_renderers builds SceneRenderers for the embedded world model, but "
                        f"{type(world_model).__name__} draws its frames without them: set it false")
    return problems


# ------------------------------------------------------------------------------------------- module
class GRPOModule(pl.LightningModule):
    """Scene-level closed-loop GRPO (manual optimisation; one ``training_step`` = one RL update).

    Args:
        planner_checkpoint: the pretrain stage's checkpoint (``python train.py fit --config configs/pretrain.yaml``)
            or a GRPO checkpoint to start from; pi_theta is built from it and pi_ref is a frozen copy of it (the
            paper's reference is the pretrained planner). Another stage's checkpoint is a ``CheckpointError``.
        vocabulary: optional vocabulary file the checkpoint must have been trained on (mismatch:
            ``VocabularyError``).
        world_model: the frozen training world model (subclass mode, e.g. ``roxdrive.world_model.EmbeddedWorldModel``);
            None builds the embedded one with the DataModule's camera and history, ``chunk_frames`` 12 and
            ``unfaithful_prob`` (so that AVFE filtering has unfaithful sessions to catch).
        unfaithful_prob: the unfaithful-session probability of the embedded world model built when ``world_model``
            is None (0.2).
        val_world_model: the world model of the closed-loop validation; None builds the embedded one exactly as
            ``configs/eval.yaml`` does (faithful, the training model's ``chunk_frames``), so validation numbers
            and ``python train.py test --config configs/eval.yaml`` numbers are the same measurement.
        group: the group rollout: mode, size (its meaning is the mode's), steps, temperature (``GroupConfig``).
        scorer_preset, scorer_overrides: ``ScorerConfig.nuscenes`` or ``.inhouse`` and field overrides (the
            reward-term ablations: ``use_collision``, ``use_lane``, ``use_quality``).
        advantage: returns and advantages: gamma, a_max, eps, zero_std_tol, scale (``AdvantageConfig``).
        selection: which scenes an update learns from (``SelectionConfig``, ``roxdrive.grpo_update``).
        regularisation: the KL and entropy weights beta, lam (``RegularisationConfig``).
        optimisation: AdamW, its schedule and the RL gradient's clipping (``OptimisationConfig``).
        validation: the closed-loop validation's episodes and policy (``ValidationConfig``).
        picture_every_n_updates: BEV pictures of the rollouts to wandb every this many updates (0: never), and
            of the first validation batch.
        seed: seed of the rollout sampler (per rank: seed + global rank).

    Validation (``trainer.val_check_interval`` = every N updates, with ``check_val_every_n_epoch: null``)
    runs ``ClosedLoopEvaluator`` (greedy, one session per scene) on the closed-loop validation split and logs
    ``closed_loop/*``: collisions, lane violations, progress, comfort, clearance, driving score, and
    ``closed_loop/reference_{failures,driving_score}``, the pretrained planner's on the same episodes and draws.
    """

    #: the end-of-run summary (``roxdrive.callbacks.RunSummary``): (metric, unit, baseline metric, baseline name); the first
    #: is the progress bar's headline; the baselines are pi_ref's (the pretrained planner's) table on the same
    #: validation episodes, measured at the first validation of a run.
    summary_stage = "grpo"
    summary_metrics = (("closed_loop/failures", "episodes", "closed_loop/reference_failures", "pretrained planner"),
                       ("closed_loop/driving_score", "", "closed_loop/reference_driving_score", "pretrained planner"),
                       ("closed_loop/episodes", "", None, ""))

    def __init__(self, planner_checkpoint: str = "runs/pretrain/checkpoints/last.ckpt", vocabulary: str | None = None,
                 world_model: SessionWorldModel | None = None, unfaithful_prob: float = 0.2,
                 val_world_model: SessionWorldModel | None = None, group: GroupConfig = GroupConfig(),
                 scorer_preset: Literal["nuscenes", "inhouse"] = "nuscenes", scorer_overrides: dict | None = None,
                 advantage: AdvantageConfig = AdvantageConfig(), selection: SelectionConfig = SelectionConfig(),
                 regularisation: RegularisationConfig = RegularisationConfig(),
                 optimisation: OptimisationConfig = OptimisationConfig(),
                 validation: ValidationConfig = ValidationConfig(), picture_every_n_updates: int = 25, seed: int = 0):
        super().__init__()
        self.automatic_optimization = False
        problems = [*group.problems(), *advantage.problems(), *selection.problems(), *regularisation.problems(),
                    *optimisation.problems(), *validation.problems()]
        for name, value in (("picture_every_n_updates", picture_every_n_updates), ("unfaithful_prob", unfaithful_prob)):
            if value < 0:
                problems.append(f"{name}={value}: must be >= 0")
        if scorer_preset not in ("nuscenes", "inhouse"):
            problems.append(f"scorer_preset={scorer_preset!r}: choose nuscenes or inhouse")
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.group, self.advantage, self.selection = group, advantage, selection
        self.regularisation, self.optimisation, self.validation = regularisation, optimisation, validation
        # plain types only: checkpoints load with weights_only=True
        self.save_hyperparameters({"planner_checkpoint": planner_checkpoint, "vocabulary": vocabulary,
                                   "unfaithful_prob": unfaithful_prob, "scorer_preset": scorer_preset,
                                   "scorer_overrides": scorer_overrides, "picture_every_n_updates": picture_every_n_updates,
                                   "seed": seed, **{name: asdict(config) for name, config in (
                                       ("group", group), ("advantage", advantage), ("selection", selection),
                                       ("regularisation", regularisation), ("optimisation", optimisation),
                                       ("validation", validation))}})
        self.policy: Planner = load_planner(planner_checkpoint, vocabulary=vocabulary)
        self.planner_meta = load_stage_checkpoint(planner_checkpoint, ("pretrain", "grpo"))["roxdrive_meta"]
        self.reference = copy.deepcopy(self.policy).eval().requires_grad_(False)  # pi_ref, frozen
        self.world_model, self.val_world_model = world_model, val_world_model
        self.scorer_config = getattr(ScorerConfig, scorer_preset)(**(scorer_overrides or {}))
        self.updates = 0  # RL updates done (the schedule's clock; saved in checkpoints)
        self.timer = Timer()  # sections of every update (logged as time/*; roxdrive.callbacks.StageTimer sums the run)
        self.generator = torch.Generator().manual_seed(seed)
        self.evaluator: ClosedLoopEvaluator | None = None
        self.rule: GRPOUpdate | None = None  # built in setup, once the world model is known
        self.avfe_filter: RolloutFilter | None = None  # attached by roxdrive.callbacks.AVFEFilter in its setup
        self.hard_queue: grpo.HardSceneReplay | None = None  # attached by roxdrive.callbacks.HardSceneQueue in its setup
        self._resume_state: dict[str, Any] | None = None

    # ---------------------------------------------------------------------------------------- setup
    def setup(self, stage: str) -> None:
        """Check the DataModule against the policy, build the world models, the update rule and the evaluator."""
        dm, hp, g = self.trainer.datamodule, self.hparams, self.group
        if self.world_model is None:
            self.world_model = EmbeddedWorldModel(camera=dm.camera_config(), unfaithful_prob=hp.unfaithful_prob,
                                                  frame_rate=dm.frame_rate, seed=hp.seed,
                                                  context_frames=(dm.history_frames - 1) * dm.history_stride + 1)
        if self.val_world_model is None:
            self.val_world_model = embedded_world_model(dm, self.world_model.chunk_frames, seed=hp.seed)
        for model in (self.world_model, self.val_world_model):
            if isinstance(model, nn.Module):  # frozen: no gradients, no optimizer group, no DDP reduction
                model.eval().requires_grad_(False)
        problems = setup_problems(dm, self.policy, self.planner_meta["vocabulary"]["frame_rate"], self.world_model,
                                  self.val_world_model, g.steps)
        problems += g.mode_strategy().problems(self.policy.num_anchors)
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.generator = torch.Generator().manual_seed(hp.seed + self.trainer.global_rank)
        self.rule = GRPOUpdate(self.policy, self.reference, self.world_model, self.scorer_config, g, self.advantage,
                               self.selection, self.regularisation, self.generator, dm.history_frames,
                               dm.history_stride, self.timer)
        v = self.validation
        self.evaluator = ClosedLoopEvaluator(self.val_world_model, g.steps, self.scorer_config, v.group_size, v.select,
                                             g.temperature, seed=hp.seed, history_frames=dm.history_frames,
                                             history_stride=dm.history_stride)
        self.evaluator_generator_state = getattr(self.val_world_model, "generator", torch.Generator()).get_state()
        self.reference_metrics = ClosedLoopMetrics(self.scorer_config.quality_term)
        self.reference_table: dict[str, Tensor] | None = None  # pi_ref's validation table, measured once

    # -------------------------------------------------------------------------------------- training
    def on_train_batch_start(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        """The renderers the loader built for the batch's scenes (``stream_renderers``) go to the world model."""
        if batch.renderers is not None:
            self.world_model.adopt_renderers(batch.scenes, batch.renderers)

    def training_step(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        """One RL update (Algorithm 1 lines 5-20)."""
        with self.timer.section("update"):
            result = self.rule(batch, self.avfe_filter, self.hard_queue)  # lines 5-19: GRPOUpdate
            revision = self.revision_loss()                                # line 19: Eq. 12 when due
            grad_norms = self.update(result.terms["loss/total"], revision)  # line 20: Eq. 4
        self.log_update(result, revision, grad_norms)

    def revision_loss(self) -> dict[str, Tensor] | None:
        """L_hard (Eq. 12) on the queued scenes when this update is a revision update, else None.

        Every rank takes part (DDP): when any rank has hard scenes, a rank whose queue is empty
        (``is_queue_empty_on_rank``) contributes an exact zero, so the gradient is the average over ranks.
        """
        queue = self.hard_queue
        if queue is None or not queue.is_due(self.updates + 1):
            return None
        if not self.trainer.strategy.reduce_boolean_decision(len(queue) > 0, all=False):
            return None
        with self.timer.section("revision"):
            batch = queue.pop_batch(self.trainer.datamodule, self.world_model.chunk_frames)
            is_queue_empty_on_rank = batch is None
            if is_queue_empty_on_rank:
                loss, parts, samples = zero_through_parameters(self.policy), {}, 0
            else:
                out = self.policy(batch.to(self.device))
                loss, parts = imitation_loss(out.logits, out.trajectories, batch.future, anchors=self.policy.vocabulary)
                loss, samples = loss + zero_through_parameters(self.policy), len(batch)
        return {"revision/loss": loss, "revision/samples": torch.tensor(float(samples)),
                **{f"revision/{k}": v for k, v in parts.items() if k != "matched_index"}}

    def update(self, rl_loss: Tensor, revision: dict[str, Tensor] | None) -> dict[str, Tensor]:
        """One AdamW step on Eq. 4: the RL gradient clipped to ``gradient_clip``, plus (when due) the
        gradient of ``alpha L_hard`` clipped to the queue's ``gradient_clip``; then the schedule advances."""
        optimizer = self.optimizers()
        params = [p for p in self.policy.parameters() if p.requires_grad]
        with self.timer.section("backward"):
            optimizer.zero_grad()
            self.manual_backward(rl_loss)
            norms = {"train/grad_norm": torch.nn.utils.clip_grad_norm_(params, self.optimisation.gradient_clip)}
            if revision is not None:
                rl_grads = [p.grad.clone() for p in params]
                optimizer.zero_grad()
                self.manual_backward(self.hard_queue.alpha * revision["revision/loss"])
                norms["revision/grad_norm"] = torch.nn.utils.clip_grad_norm_(params, self.hard_queue.gradient_clip)
                for p, g in zip(params, rl_grads, strict=True):
                    p.grad.add_(g)
            optimizer.step()
        self.updates += 1
        self.lr_schedulers().step()
        return norms

    # --------------------------------------------------------------------------------------- logging
    def log_update(self, result: UpdateResult, revision: dict[str, Tensor] | None,
                   grad_norms: dict[str, Tensor]) -> None:
        """Per-update diagnostics (``roxdrive.stages.grpo_logging``), learning rates and timings."""
        stats = update_statistics(result, self.advantage.a_max, self.scorer_config.quality_term,
                                  len(self.hard_queue) if self.hard_queue is not None else 0, self.updates)
        stats |= {**grad_norms, **(revision or {})}
        groups = self.optimizers().param_groups
        names = ("heads", "backbone") if len(groups) == 2 else tuple(f"group{i}" for i in range(len(groups)))
        stats |= {f"lr/{name}": torch.tensor(group["lr"]) for name, group in zip(names, groups, strict=True)}
        stats |= timing_statistics(self.timer, result)
        scenes = len(result.batch)
        self.log_dict({k: torch.as_tensor(v, dtype=torch.float32).detach().cpu() for k, v in stats.items()},
                      batch_size=scenes)
        present = ~result.group.is_absent
        self.log("train/return", result.returns[present].mean().float(), prog_bar=True, batch_size=scenes)
        every = self.hparams.picture_every_n_updates
        if every and self.updates % every == 0:
            self.log_pictures("train/rollouts", result.record, result.batch.scenes)

    def log_pictures(self, key: str, record: RolloutRecord, scenes: list) -> None:
        """BEV pictures of the first session of up to four scenes, to every wandb logger."""
        pictures = rollout_pictures(record, scenes)
        for logger in self.loggers:
            if isinstance(logger, WandbLogger) and pictures:
                logger.log_image(key, [img for _, img in pictures], caption=[c for c, _ in pictures])

    # ------------------------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        """Every validation sees the same random draws of the world model and the sampler (comparable across
        updates)."""
        generator = getattr(self.evaluator.world_model, "generator", None)
        if generator is not None:
            generator.set_state(self.evaluator_generator_state)
        self.evaluator.generator.manual_seed(self.hparams.seed + self.global_rank)  # the same draws every time
        self.evaluator.metrics.reset()
        self.evaluator.metrics.to(self.device)
        self.reference_metrics.to(self.device)

    def validation_episodes(self, batch: ClosedLoopBatch) -> tuple[list, Tensor]:
        """Scenes and start frames ``[E]`` of the validation episodes of a batch (``validation.episodes_per_scene``)."""
        v = self.validation
        return episode_starts(batch.scenes, batch.start_frame, v.episodes_per_scene, v.episode_stride,
                              self.group.steps * self.evaluator.world_model.chunk_frames)

    def validation_step(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        scenes, starts = self.validation_episodes(batch)
        draws = self._validation_draws()
        record = self.evaluator(self.policy, scenes, starts)
        if self.reference_table is None:  # pi_ref is frozen: its table is measured once, on the same draws
            after = self._validation_draws()
            self._validation_draws(draws)
            self.reference_metrics.update(*self.evaluator.measure(self.reference, scenes, starts))
            self._validation_draws(after)
        if batch_idx == 0 and self.hparams.picture_every_n_updates:
            self.log_pictures("val/rollouts", record, scenes)

    def _validation_draws(self, state: tuple | None = None) -> tuple:
        """The validation's random state (world model, sampler); with ``state``, restore it."""
        generators = [g for g in (getattr(self.evaluator.world_model, "generator", None), self.evaluator.generator)
                      if g is not None]
        if state is not None:
            for generator, saved in zip(generators, state, strict=True):
                generator.set_state(saved)
        return tuple(g.get_state() for g in generators)

    def on_validation_epoch_end(self) -> None:
        """Log the closed-loop table (already summed over ranks by ``ClosedLoopMetrics``), and beside it the
        pretrained planner's failures and DS on the same episodes (``closed_loop/reference_*``)."""
        values = {k: v.float() for k, v in self.evaluator.metrics.compute().items()}
        if self.reference_table is None:
            table = self.reference_metrics.compute()
            self.reference_table = {f"closed_loop/reference_{k}": table[f"closed_loop/{k}"].float()
                                    for k in ("failures", "driving_score")}
        headline = self.summary_metrics[0][0]
        self.log(headline, values.pop(headline), prog_bar=True, sync_dist=False)
        self.log_dict({**values, **self.reference_table}, sync_dist=False)

    # ---------------------------------------------------------------------------------- optimisation
    def configure_optimizers(self):
        """AdamW over pi_theta only: the heads at ``lr``, the rest at ``backbone_lr_scale * lr``."""
        o = self.optimisation
        optimizer = torch.optim.AdamW(parameter_groups(self.policy, o.lr, o.backbone_lr_scale, o.weight_decay))
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, o.multiplier)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    # ----------------------------------------------------------------------------------- checkpoints
    def state_dict(self, *args, **kwargs) -> dict[str, Any]:
        """The trainable policy only: pi_ref is rebuilt from ``planner_checkpoint``, the world models from their
        configs."""
        state = super().state_dict(*args, **kwargs)
        for key in [k for k in state if k.startswith(FROZEN_PREFIXES)]:
            del state[key]
        return state

    def load_state_dict(self, state_dict: dict[str, Any], strict: bool = True, assign: bool = False):
        """Load the policy; the frozen parts' keys may be absent (they are never saved)."""
        result = super().load_state_dict(state_dict, strict=False, assign=assign)
        missing = [k for k in result.missing_keys if not k.startswith(FROZEN_PREFIXES)]
        if strict and (missing or result.unexpected_keys):
            raise CheckpointError(f"GRPO checkpoint does not fit the policy: missing {missing}, unexpected "
                                  f"{result.unexpected_keys}")
        return result

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Stamp the checkpoint as ``grpo`` (``load_planner`` reads the policy from ``policy.*``) and keep the
        training state: update counter and every random stream."""
        planner = dict(self.planner_meta["planner"], state_prefix="policy.")
        stamp(checkpoint, "grpo", planner=planner, vocabulary=self.planner_meta["vocabulary"])
        checkpoint["roxdrive_grpo"] = {
            "updates": self.updates, "generator": self.generator.get_state(),
            "world_model_generator": getattr(self.world_model, "generator", torch.Generator()).get_state(),
            "torch": torch.get_rng_state(), "numpy": _numpy_state(), "python": _python_state()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Resume (``--ckpt_path``): refuse another stage's checkpoint or another vocabulary, restore the counter."""
        state = checkpoint.get("roxdrive_grpo")
        if state is None:
            raise CheckpointError(f"this checkpoint was written by stage {checkpoint.get('roxdrive_stage')!r} and has "
                                  "no GRPO training state (roxdrive_grpo); --ckpt_path resumes only from a checkpoint "
                                  "written by `python train.py fit --config configs/grpo.yaml`")
        saved = checkpoint.get("roxdrive_meta", {}).get("vocabulary", {}).get("anchors")
        current = self.policy.vocabulary.detach().cpu()
        if not same_anchors(saved, current):
            raise VocabularyError("the GRPO checkpoint was trained on another vocabulary than the policy built from "
                                  f"{self.hparams.planner_checkpoint}; resume with the planner_checkpoint it started from")
        self.updates = int(state["updates"])
        self._resume_state = state

    def on_train_start(self) -> None:
        """After a resume, restore the random streams (rollout sampler, world-model draws, global RNGs)."""
        state = self._resume_state
        if state is None:
            return
        self.generator.set_state(state["generator"])
        if hasattr(self.world_model, "generator"):
            self.world_model.generator.set_state(state["world_model_generator"])
        torch.set_rng_state(state["torch"])
        kind, keys, pos, has_gauss, cached = state["numpy"]
        np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
        version, internal, gauss = state["python"]
        random.setstate((version, tuple(internal), gauss))
        self._resume_state = None
