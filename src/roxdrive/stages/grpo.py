"""Stage 2: scene-level closed-loop GRPO on world-model rollouts (paper Sec. 4.1, Sec. 4.3 Eqs. 8-13, Eq. 4,
Algorithms 1-2, App. F).

``python train.py fit --config configs/grpo.yaml`` trains a copy pi_theta of the pretrained planner against a
frozen world model. Every ``training_step`` is one iteration of Algorithm 1 and ONE optimizer step: rollout ->
score -> AVFE filter -> returns -> group advantages -> hard-scene admission -> losses -> update -> log. Every
``HardSceneQueue.every_n_updates`` updates the update also minimises alpha L_hard on the queued scenes: the
RL gradient is clipped to ``gradient_clip`` (10) and the revision gradient to the queue's (30) before they
are summed into the one AdamW step of Eq. 4 (Algorithm 1 lines 19-20), so ``trainer.global_step``,
``trainer.max_steps`` and the learning-rate schedule all count RL updates.

The rollouts come from ``roxdrive.rollout.group_rollout`` (``group_mode``: ``sample``, G independent sampled
sessions per scene, in-house; ``tree``, ``group_size`` branches per decision step expanded to up to
``group_size ** steps`` leaves, nuScenes 6 x 6 = 36, a branch that ends early being ONE member of the group);
the math and the hard-scene admission rule are ``roxdrive.grpo``'s, the filter rule ``roxdrive.faithfulness``'s.
The AVFE filter and the queue are callbacks (``callbacks.AVFEFilter``, ``callbacks.HardSceneQueue``) that
attach themselves in their ``setup`` to ``avfe_filter`` (a ``roxdrive.faithfulness.RolloutFilter``) and
``hard_queue`` (a ``roxdrive.grpo.HardSceneReplay``); without the filter every rollout is kept ("RL w. All
Rollouts"), without the queue there is no revision. The step's sections are timed with ``self.timer`` (logged
as ``time/*``); ``callbacks.StageTimer`` adds the loop's time and prints the run's summary.

All G sessions of a scene are opened, rolled out and scored on the rank that drew the scene, so a group's
statistics never cross ranks; under DDP only gradients are averaged.
"""

from __future__ import annotations

import copy
import random
from dataclasses import dataclass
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
from roxdrive.faithfulness import FilterResult, RolloutFilter
from roxdrive.losses import imitation_loss
from roxdrive.planner import Planner, parameter_groups
from roxdrive.reports import embedded_world_model, rollout_pictures
from roxdrive.rollout import RolloutRecord, group_rollout, observation_rows, rollout
from roxdrive.scoring import ScorerConfig
from roxdrive.timing import Timer
from roxdrive.vocabulary import VocabularyError
from roxdrive.world_model import EmbeddedWorldModel, SessionWorldModel

#: state_dict prefixes that are never saved: pi_ref is rebuilt from ``planner_checkpoint``, a world model that is an
#: ``nn.Module`` from its own config.
FROZEN_PREFIXES = ("reference.", "world_model.", "val_world_model.")


@dataclass
class UpdateResult:
    """Everything one RL update produced, for the per-update log (shapes: B scenes, G group members)."""

    record: RolloutRecord  #: the group's rollouts
    is_absent: Tensor  #: [B, G] bool, a duplicate leaf of a tree branch that ended early (not a group member)
    keep: Tensor  #: [B, G] bool, the kept group G* (faithful, session not failed, present)
    returns: Tensor  #: [B, G] float64, R_g
    advantages: grpo.GroupAdvantages  #: A_g and the group masks (Eq. 9)
    filtered: FilterResult | None  #: the AVFE filter's verdicts (None without the filter)
    is_hard: Tensor  #: [B] bool, scenes that met no safety-progress criterion
    terms: dict[str, Tensor]  #: the losses (``loss/*``) and the log-prob gap
    revision: dict[str, Tensor] | None  #: L_hard and its parts on a revision update
    grad_norms: dict[str, Tensor]  #: gradient norms before clipping
    outcomes: grpo.GroupOutcomes  #: mixed / all-safe / all-failed kept groups, before scene selection
    is_greedy_failure: Tensor | None  #: [candidates] bool, the mined windows' greedy outcome (greedy_failures)


def _numpy_state() -> list:
    """NumPy's global RNG state in plain Python types (checkpoints load with ``weights_only=True``)."""
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return [kind, keys.tolist(), int(pos), int(has_gauss), float(cached)]


def _python_state() -> list:
    """Python's global RNG state as lists (checkpoints load with ``weights_only=True``); ``random.setstate``
    takes it back as ``(version, tuple(internal), gauss)``."""
    version, internal, gauss = random.getstate()
    return [version, list(internal), gauss]


def _fraction(flag: Tensor, mask: Tensor) -> Tensor:
    """Share of ``flag`` among the entries in ``mask`` (NaN when the mask is empty)."""
    count = mask.sum()
    return (flag & mask).sum() / count if count > 0 else torch.tensor(float("nan"))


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
            ``unfaithful_prob`` 0.2 (so that AVFE filtering has unfaithful sessions to catch).
        val_world_model: the world model of the closed-loop validation; None builds the embedded one exactly as
            ``configs/eval.yaml`` does (faithful, the training model's ``chunk_frames``), so validation numbers
            and ``python train.py test --config configs/eval.yaml`` numbers are the same measurement.
        group_mode: ``sample`` (G independent sessions), ``tree`` (enumerate and expand; module docstring) or
            ``first`` (ours: G distinct first decisions, then the greedy policy, ``rollout.first_decision_rollout``;
            the losses read the first decision only, the one the group's returns compare).
        group_size: G sessions per scene (sample) or the branching factor b (tree; logical group b^L).
            Paper: in-house 4 (sample), nuScenes 6 (tree, 6 x 6). Needs G >= 2 (and K >= b in tree mode).
        steps: decision steps L of a rollout; with the world model's ``chunk_frames`` the horizon is
            ``steps * chunk_frames`` frames (nuScenes 2 x 24, in-house 10 x 8, embedded 4 x 12), at most the
            DataModule's ``rollout_frames``.
        temperature: sampling temperature of softmax(z / temperature) (paper 1.0); the losses use the same.
        scorer_preset, scorer_overrides: ``ScorerConfig.nuscenes`` or ``.inhouse`` and field overrides (the
            reward-term ablations: ``use_collision``, ``use_lane``, ``use_quality``).
        gamma: discount per decision step (paper 0.99).
        a_max: advantage clipping A_max (3.0); eps: Eq. 9's epsilon (1e-12); zero_std_tol: a kept
            group whose return std is at or below this counts as all-equal (zero advantages, not round-off
            noise divided by eps).
        beta: KL weight (nuScenes 0.4, in-house 0.01); lam: entropy weight lambda (1e-3).
        lr: AdamW base learning rate of the heads (1e-4); backbone_lr_scale: the rest at this fraction (0.1);
            weight_decay: AdamW weight decay (0.01).
        lr_milestones, lr_values: the base learning rate becomes ``lr_values[i]`` after ``lr_milestones[i]`` RL
            updates (paper 3e-5 after 50, 1e-5 after 100); the backbone keeps its ``backbone_lr_scale``.
        gradient_clip: gradient-norm clipping of the RL gradient (10.0; in-house 1.0); the revision gradient's
            (30.0), alpha and cadence are the ``HardSceneQueue``'s.
        val_episodes_per_scene, val_episode_stride: closed-loop validation episodes per validation scene, started
            ``val_episode_stride`` frames apart from the DataModule's start frame (those whose horizon fits the
            scene); 1 (the default) is ``configs/eval.yaml``'s protocol, more gives a larger table from few scenes.
        val_select, val_group_size: greedy ``argmax`` with one session per episode (the default, as
            ``configs/eval.yaml``), or ``sample`` at ``temperature`` with ``val_group_size`` sessions per episode
            (the stochastic policy that RL optimises; every session counts in the table).
        picture_every_n_updates: BEV pictures of the rollouts to wandb every this many updates (0: never), and
            of the first validation batch.
        seed: seed of the rollout sampler (per rank: seed + global rank).
        advantage_scale: the divisor of Eq. 9 (``roxdrive.grpo.group_advantages``): ``group`` (the paper's sigma_R
            per scene), ``batch`` (one std of all kept returns, TRL's ``scale_rewards="batch"``) or ``none``
            (centred only, Dr. GRPO). With ``group`` an all-safe group's centimetre progress differences get the
            same +-1 advantages as a crash-versus-safe group's (docs/grpo.md measures the difference).
        scene_selection: which of the batch's scenes an update learns from (ours; docs/grpo.md): ``all`` (the
            paper's), ``mixed`` (DAPO's dynamic sampling: after the rollout, only groups whose kept rollouts
            include a failure and a safe one stay in G*; the others carry no safety signal) or
            ``greedy_failures`` (failure mining: before the group rollout, the current policy drives each window
            greedily once, and only the windows where it fails are rolled out as groups). Both draw from the
            DataModule's training windows only; make its ``batch_size`` the candidate windows per update.
        scenes_per_update: with ``mixed`` or ``greedy_failures``, at most this many selected scenes per update
            (the first ones in batch order; None: all). A mining batch with no greedy failure keeps its first
            ``scenes_per_update`` windows.
        mined_share: with ``greedy_failures`` and ``scenes_per_update``, the share of the update's scenes taken from
            the greedy failures (at most); the rest are the first other windows of the batch, whose groups keep
            teaching progress where the policy is already safe (1.0: failures only).

    Validation (``trainer.val_check_interval`` = every N updates, with ``check_val_every_n_epoch: null``)
    runs ``ClosedLoopEvaluator`` (greedy, one session per scene) on the closed-loop validation split and logs
    ``closed_loop/*``: collisions, lane violations, progress, comfort, clearance, driving score, and
    ``closed_loop/reference_{failures,driving_score}``, the pretrained planner's on the same episodes and draws.
    """

    #: the end-of-run summary (``callbacks.RunSummary``): (metric, unit, baseline metric, baseline name); the first
    #: is the progress bar's headline; the baselines are pi_ref's (the pretrained planner's) table on the same
    #: validation episodes, measured at the first validation of a run.
    summary_stage = "grpo"
    summary_metrics = (("closed_loop/failures", "episodes", "closed_loop/reference_failures", "pretrained planner"),
                       ("closed_loop/driving_score", "", "closed_loop/reference_driving_score", "pretrained planner"),
                       ("closed_loop/episodes", "", None, ""))

    def __init__(self, planner_checkpoint: str = "runs/pretrain/checkpoints/last.ckpt", vocabulary: str | None = None,
                 world_model: SessionWorldModel | None = None, val_world_model: SessionWorldModel | None = None,
                 group_mode: Literal["sample", "tree", "first"] = "sample", group_size: int = 4, steps: int = 4,
                 temperature: float = 1.0, scorer_preset: Literal["nuscenes", "inhouse"] = "nuscenes",
                 scorer_overrides: dict | None = None, gamma: float = 0.99, a_max: float = 3.0, eps: float = 1e-12,
                 zero_std_tol: float = 1e-6, beta: float = 0.4, lam: float = 1e-3, lr: float = 1e-4,
                 backbone_lr_scale: float = 0.1, weight_decay: float = 0.01, lr_milestones: list[int] | None = None,
                 lr_values: list[float] | None = None, gradient_clip: float = 10.0, val_episodes_per_scene: int = 1,
                 val_episode_stride: int = 48, val_select: Literal["argmax", "sample"] = "argmax",
                 val_group_size: int = 1, picture_every_n_updates: int = 25, seed: int = 0,
                 advantage_scale: grpo.AdvantageScale = "group",
                 scene_selection: Literal["all", "mixed", "greedy_failures"] = "all",
                 scenes_per_update: int | None = None, mined_share: float = 1.0):
        super().__init__()
        self.automatic_optimization = False
        lr_milestones = [50, 100] if lr_milestones is None else list(lr_milestones)
        lr_values = [3e-5, 1e-5] if lr_values is None else list(lr_values)
        problems = []
        if group_mode not in ("sample", "tree", "first"):
            problems.append(f"group_mode={group_mode!r}: choose sample, tree or first")
        if group_size < 2:
            problems.append(f"group_size={group_size}: GRPO needs G >= 2 rollouts per scene")
        for name, value in (("steps", steps), ("val_episodes_per_scene", val_episodes_per_scene),
                            ("val_episode_stride", val_episode_stride), ("val_group_size", val_group_size)):
            if value < 1:
                problems.append(f"{name}={value}: must be >= 1")
        for name, value in (("temperature", temperature), ("a_max", a_max), ("lr", lr),
                            ("backbone_lr_scale", backbone_lr_scale), ("gradient_clip", gradient_clip)):
            if not value > 0:
                problems.append(f"{name}={value}: must be > 0")
        for name, value in (("eps", eps), ("zero_std_tol", zero_std_tol), ("beta", beta), ("lam", lam),
                            ("weight_decay", weight_decay), ("picture_every_n_updates", picture_every_n_updates)):
            if value < 0:
                problems.append(f"{name}={value}: must be >= 0")
        if not 0 < gamma <= 1:
            problems.append(f"gamma={gamma}: must lie in (0, 1]")
        if (len(lr_milestones) != len(lr_values) or lr_milestones != sorted(lr_milestones)
                or any(v <= 0 for v in lr_values)):
            problems.append(f"lr_milestones={lr_milestones} and lr_values={lr_values}: need equal lengths, "
                            "increasing milestones and positive values")
        if val_select not in ("argmax", "sample"):
            problems.append(f"val_select={val_select!r}: choose argmax or sample")
        if advantage_scale not in grpo.ADVANTAGE_SCALES:
            problems.append(f"advantage_scale={advantage_scale!r}: choose one of {', '.join(grpo.ADVANTAGE_SCALES)}")
        if scene_selection not in ("all", "mixed", "greedy_failures"):
            problems.append(f"scene_selection={scene_selection!r}: choose all, mixed or greedy_failures")
        if not 0.0 <= mined_share <= 1.0:
            problems.append(f"mined_share={mined_share}: must lie in [0, 1]")
        if scenes_per_update is not None and scenes_per_update < 1:
            problems.append(f"scenes_per_update={scenes_per_update}: must be >= 1 (or null for all)")
        if scorer_preset not in ("nuscenes", "inhouse"):
            problems.append(f"scorer_preset={scorer_preset!r}: choose nuscenes or inhouse")
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.save_hyperparameters(ignore=["world_model", "val_world_model"])
        self.policy: Planner = load_planner(planner_checkpoint, vocabulary=vocabulary)
        self.planner_meta = load_stage_checkpoint(planner_checkpoint, ("pretrain", "grpo"))["roxdrive_meta"]
        self.reference = copy.deepcopy(self.policy).eval().requires_grad_(False)  # pi_ref, frozen
        self.world_model, self.val_world_model = world_model, val_world_model
        self.scorer_config = getattr(ScorerConfig, scorer_preset)(**(scorer_overrides or {}))
        self.lr_milestones, self.lr_values = lr_milestones, lr_values
        self.updates = 0  # RL updates done (the schedule's clock; saved in checkpoints)
        self.timer = Timer()  # sections of every update (logged as time/*; callbacks.StageTimer sums the run)
        self.generator = torch.Generator().manual_seed(seed)
        self.evaluator: ClosedLoopEvaluator | None = None
        self.avfe_filter: RolloutFilter | None = None  # attached by callbacks.AVFEFilter in its setup
        self.hard_queue: grpo.HardSceneReplay | None = None  # attached by callbacks.HardSceneQueue in its setup
        self._resume_state: dict[str, Any] | None = None

    # ---------------------------------------------------------------------------------------- setup
    def setup(self, stage: str) -> None:
        """Check the DataModule against the policy and build the world models and the evaluator."""
        dm = self.trainer.datamodule
        hp = self.hparams
        context = (dm.history_frames - 1) * dm.history_stride + 1
        if self.world_model is None:
            self.world_model = EmbeddedWorldModel(camera=dm.camera_config(), unfaithful_prob=0.2,
                                                  frame_rate=dm.frame_rate, context_frames=context, seed=hp.seed)
        chunk = self.world_model.chunk_frames
        if self.val_world_model is None:
            self.val_world_model = embedded_world_model(dm, chunk, seed=hp.seed)
        for model in (self.world_model, self.val_world_model):
            if isinstance(model, nn.Module):  # frozen: no gradients, no optimizer group, no DDP reduction
                model.eval().requires_grad_(False)
        problems = []
        if getattr(dm, "task", None) != "closed_loop":
            problems.append(f"data.init_args.task is {getattr(dm, 'task', None)!r}; set it to closed_loop")
        if hp.steps * chunk > dm.rollout_frames:
            problems.append(f"steps x chunk_frames = {hp.steps} x {chunk} exceeds data.init_args.rollout_frames="
                            f"{dm.rollout_frames}; raise rollout_frames or take fewer steps")
        if self.val_world_model.chunk_frames != chunk:
            problems.append(f"val_world_model generates {self.val_world_model.chunk_frames} frames per step, the "
                            f"training world model {chunk}; make them equal")
        if chunk > self.policy.horizon:
            problems.append(f"the world model's chunk_frames={chunk} exceeds the planner's horizon "
                            f"{self.policy.horizon}")
        if dm.future_frames != self.policy.horizon:
            problems.append(f"data.init_args.future_frames={dm.future_frames} must equal the planner's horizon "
                            f"{self.policy.horizon} (hard-scene revision reads expert futures)")
        history = getattr(self.policy, "history_frames", dm.history_frames)
        if history != dm.history_frames:
            problems.append(f"data.init_args.history_frames={dm.history_frames} but the planner reads {history}")
        for name, model in (("world_model", self.world_model), ("val_world_model", self.val_world_model)):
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
        vocab_rate = self.planner_meta["vocabulary"]["frame_rate"]
        if abs(vocab_rate - dm.frame_rate) > 1e-6:
            problems.append(f"the planner's vocabulary is at {vocab_rate} Hz but the data runs at {dm.frame_rate} Hz")
        if self.hard_queue is not None and getattr(dm, "train_stream", False):
            problems.append("the HardSceneQueue revises logged states of the training split's scenes, but with "
                            "data.init_args.train_stream the training scenes are generated and not stored; drop the "
                            "queue callback or the stream")
        if getattr(dm, "stream_renderers", False) and not callable(getattr(self.world_model, "adopt_renderers", None)):
            problems.append(f"data.init_args.stream_renderers builds SceneRenderers for the embedded world model, but "
                            f"{type(self.world_model).__name__} draws its frames without them: set it false")
        if hp.group_mode in ("tree", "first") and self.policy.num_anchors < hp.group_size:
            problems.append(f"{hp.group_mode} mode enumerates group_size={hp.group_size} distinct candidates of K="
                            f"{self.policy.num_anchors}")
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.history = dict(history_frames=dm.history_frames, history_stride=dm.history_stride)
        self.generator = torch.Generator().manual_seed(hp.seed + self.trainer.global_rank)
        self.evaluator = ClosedLoopEvaluator(self.val_world_model, hp.steps, self.scorer_config, hp.val_group_size,
                                             hp.val_select, hp.temperature, seed=hp.seed, **self.history)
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
        hp = self.hparams
        with self.timer.section("update"):
            batch, mined = self.mine_failures(batch)                        # (ours) scene_selection greedy_failures
            record, is_absent, state_of = self.rollout(batch)               # lines 5-13: rollout, dense scoring
            is_faithful, filtered = self.filter_rollouts(record)           # line 14: AVFE filter (Algorithm 2)
            keep = is_faithful & ~record.is_session_failed & ~is_absent     # (B, G) the group G* of each scene
            outcomes = grpo.group_outcomes((record.is_terminal & record.is_valid).any(-1), keep)
            keep = keep & self.informative(outcomes)[:, None]               # (ours) scene_selection mixed
            returns = grpo.discounted_returns(record.reward, record.is_valid, hp.gamma)  # line 15: R_g (B, G)
            adv = grpo.group_advantages(returns, keep, hp.a_max, hp.eps, hp.zero_std_tol,
                                        hp.advantage_scale)                 # line 15: Eq. 9
            is_hard = self.admit_hard_scenes(batch, record, is_absent)      # lines 16-18: D_hard
            terms = self.rl_losses(record, state_of, adv.advantage, keep)   # line 19: Eqs. 10-11, 13
            revision = self.revision_loss()                                 # line 19: Eq. 12 when due
            grad_norms = self.update(terms["loss/total"], revision)         # line 20: Eq. 4
        self.log_update(batch, UpdateResult(record, is_absent, keep, returns, adv, filtered, is_hard, terms, revision,
                                            grad_norms, outcomes, mined))

    @torch.no_grad()
    def mine_failures(self, batch: ClosedLoopBatch) -> tuple[ClosedLoopBatch, Tensor | None]:
        """``scene_selection: greedy_failures``: the windows of ``batch`` where one greedy rollout of pi_theta
        fails (``roxdrive.grpo.first_selected``: at most ``mined_share * scenes_per_update``, the update filled up
        to ``scenes_per_update`` with the first other windows), and ``is_greedy_failure [B]`` over the
        candidates; other selections return the batch as it is and None."""
        hp = self.hparams
        if hp.scene_selection != "greedy_failures":
            return batch, None
        with self.timer.section("mining"):
            was_training = self.policy.training
            self.policy.eval()
            greedy = rollout(self.policy, self.world_model, batch.scenes, batch.start_frame.cpu(), 1, hp.steps,
                             self.scorer_config, "argmax", **self.history)
            self.policy.train(was_training)
        is_greedy_failure = (greedy.is_terminal & greedy.is_valid).any(-1)[:, 0]  # (B,)
        limit = hp.scenes_per_update
        mined = None if limit is None else int(round(hp.mined_share * limit))
        chosen = grpo.first_selected(is_greedy_failure, mined)
        if limit is not None:  # the rest of the update: the first other windows
            chosen |= grpo.first_selected(~chosen, limit - int(chosen.sum()))
        elif not chosen.any():  # nothing failed: every window, so that the update still runs
            chosen = torch.ones_like(chosen)
        index = torch.nonzero(chosen).flatten().tolist()
        return ClosedLoopBatch(scenes=[batch.scenes[i] for i in index], start_frame=batch.start_frame[index],
                               scene_id=[batch.scene_id[i] for i in index]), is_greedy_failure

    def informative(self, outcomes: grpo.GroupOutcomes) -> Tensor:
        """``[B]`` the groups that stay in G*: all of them, or with ``scene_selection: mixed`` the first
        ``scenes_per_update`` groups with mixed failure outcomes (dynamic sampling)."""
        if self.hparams.scene_selection != "mixed":
            return torch.ones_like(outcomes.is_mixed_group)
        return grpo.first_selected(outcomes.is_mixed_group, self.hparams.scenes_per_update)

    @torch.no_grad()
    def rollout(self, batch: ClosedLoopBatch) -> tuple[RolloutRecord, Tensor, Tensor]:
        """G sessions per scene (``roxdrive.rollout.group_rollout``, sample or tree mode);
        ``(record, is_absent [B, G], state_of [B, G, L])``."""
        hp = self.hparams
        with self.timer.section("rollout"):
            return group_rollout(hp.group_mode, self.policy, self.world_model, batch.scenes, batch.start_frame.cpu(),
                                 hp.group_size, hp.steps, self.scorer_config, hp.temperature, self.generator,
                                 timer=self.timer, **self.history)

    def filter_rollouts(self, record: RolloutRecord) -> tuple[Tensor, FilterResult | None]:
        """``is_faithful [B, G]`` from the AVFE filter (all True without the callback) and its full result."""
        if self.avfe_filter is None:
            return torch.ones_like(record.is_session_failed), None
        with self.timer.section("avfe"):
            result = self.avfe_filter.filter(record)
        return result.is_faithful, result

    def admit_hard_scenes(self, batch: ClosedLoopBatch, record: RolloutRecord, is_absent: Tensor) -> Tensor:
        """``is_hard [B]``: no rollout that ran met the safety-progress criterion (raw outcomes: terminal events,
        progress relative to the log; ``roxdrive.grpo.is_hard_scene``), queued when the queue exists."""
        is_terminal = (record.is_terminal & record.is_valid).any(-1)  # (B, G)
        ran = ~record.is_session_failed & ~is_absent  # (B, G)
        achieved, expert = grpo.rollout_progress(batch.scenes, record.executed, record.start_xyyaw, record.start_frame,
                                            record.is_valid, self.scorer_config.e_max)
        ratio = self.hard_queue.min_progress_ratio if self.hard_queue is not None else 0.5
        is_hard = grpo.is_hard_scene(is_terminal, achieved, expert, ran, ratio)
        if self.hard_queue is not None:
            self.hard_queue.admit(batch.scene_id, batch.start_frame.cpu(), is_hard)
        return is_hard

    def policy_logits(self, record: RolloutRecord, state_of: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Logits ``[N, K]`` of pi_theta (with gradients) and pi_ref at the stored observations of ``rows [N]``
        (flat B*G*L indices), each distinct state run once."""
        ids, inverse = torch.unique(state_of.flatten()[rows], return_inverse=True)
        first = torch.zeros(len(ids), dtype=torch.long).scatter_(0, inverse, rows)  # a row per distinct state
        obs = observation_rows(record.observations(), first).to(self.device)
        with self.timer.section("policy"):
            logits = self.policy(obs).logits / self.hparams.temperature  # (U, K)
            with torch.no_grad():
                ref_logits = self.reference(obs).logits / self.hparams.temperature
        inverse = inverse.to(self.device)
        return logits[inverse], ref_logits[inverse]

    def rl_losses(self, record: RolloutRecord, state_of: Tensor, advantage: Tensor, keep: Tensor) -> dict[str, Tensor]:
        """L_cl-grpo (Eqs. 10-11), L_kl and L_ae (Eq. 13) over the kept group, and the RL total of Eq. 4.

        ``is_step_used [B, G, L]``: the valid steps of kept rollouts, the only ones whose log-probabilities,
        KL and entropy reach the gradient; everything else contributes an exact zero. ``train/logprob_gap``
        (mean) and ``train/logprob_gap_max`` compare the log-probability recorded at rollout time with the one
        recomputed here with gradients over those steps: 0 up to float noise for this on-policy update.
        """
        is_step_used = record.is_valid & keep[..., None]  # (B, G, L)
        if self.hparams.group_mode == "first":  # the later decisions are greedy, not drawn from pi_theta
            is_step_used = is_step_used & (torch.arange(record.steps) == 0)
        rows = torch.nonzero(is_step_used.flatten()).flatten()
        shape = is_step_used.shape
        logp = torch.zeros(shape.numel(), device=self.device)
        kl, entropy = torch.zeros_like(logp), torch.zeros_like(logp)
        if len(rows):
            logits, ref_logits = self.policy_logits(record, state_of, rows)
            index = record.index.flatten()[rows].to(self.device)
            at = (rows.to(self.device),)
            logp = logp.index_put(at, grpo.selected_logprob(logits, index))
            kl = kl.index_put(at, grpo.categorical_kl(logits, ref_logits))
            entropy = entropy.index_put(at, grpo.categorical_entropy(logits))
        gap = (logp.detach()[rows.to(self.device)].cpu() - record.log_prob.flatten()[rows]).abs()  # (N,)
        is_step_used, keep, advantage = is_step_used.to(self.device), keep.to(self.device), advantage.to(self.device)
        l_grpo = grpo.cl_grpo_loss(advantage.float(), grpo.rollout_logprob(logp.view(shape), is_step_used), keep)
        l_kl = grpo.regularization(kl.view(shape), is_step_used, keep)
        l_ae = grpo.regularization(entropy.view(shape), is_step_used, keep)
        total = grpo.total_loss(l_grpo, l_kl, l_ae, self.hparams.beta, self.hparams.lam)
        # + an exact zero through every parameter: DDP (find_unused_parameters=False) needs a gradient for all
        none = torch.tensor(float("nan"))
        return {"loss/cl_grpo": l_grpo, "loss/kl": l_kl, "loss/entropy": l_ae,
                "loss/total": total + self.zero_through_parameters(),
                "train/logprob_gap": gap.mean() if len(rows) else none,
                "train/logprob_gap_max": gap.max() if len(rows) else none}

    def zero_through_parameters(self) -> Tensor:
        """An exact 0 connected to every trainable parameter (keeps DDP's gradient all-reduce in step)."""
        return sum(p.sum() for p in self.policy.parameters() if p.requires_grad) * 0.0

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
                loss, parts, samples = self.zero_through_parameters(), {}, 0
            else:
                out = self.policy(batch.to(self.device))
                loss, parts = imitation_loss(out.logits, out.trajectories, batch.future, anchors=self.policy.vocabulary)
                loss, samples = loss + self.zero_through_parameters(), len(batch)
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
            norms = {"train/grad_norm": torch.nn.utils.clip_grad_norm_(params, self.hparams.gradient_clip)}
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
    def log_update(self, batch: ClosedLoopBatch, result: UpdateResult) -> None:
        """Per-update diagnostics: returns, advantages, masks, losses, KL, entropy, the rollout-vs-recomputed
        log-prob gap, learning rates, timings."""
        record, returns, adv, keep, filtered = (result.record, result.returns, result.advantages, result.keep,
                                                result.filtered)
        is_absent = result.is_absent
        present = ~is_absent  # (B, G) distinct group members
        judged = present & ~record.is_session_failed  # (B, G) sessions the filter saw
        is_terminal = (record.is_terminal & record.is_valid).any(-1)  # (B, G)
        kept_adv = adv.advantage[keep]
        none = torch.tensor(float("nan"))
        stats = {
            "train/return_mean": returns[present].mean(), "train/return_std": returns[present].std(correction=0),
            "train/return_kept_mean": returns[keep].mean() if keep.any() else none,
            "train/advantage_mean": kept_adv.mean() if len(kept_adv) else none,
            "train/advantage_std": kept_adv.std(correction=0) if len(kept_adv) else none,
            "train/advantage_abs": kept_adv.abs().mean() if len(kept_adv) else none,
            "train/advantage_clipped": (kept_adv.abs() >= self.hparams.a_max).float().mean() if len(kept_adv) else none,
            "train/kept_fraction": _fraction(keep, present),
            "train/session_failed_fraction": _fraction(record.is_session_failed, present),
            "train/terminal_rate": _fraction(is_terminal, present),
            "train/collision_rate": _fraction((record.is_collision & record.is_terminal & record.is_valid).any(-1),
                                              present),
            "train/lane_violation_rate": _fraction(
                (record.is_lane_violation & record.is_terminal & record.is_valid).any(-1), present),
            "train/zero_std_group_fraction": adv.is_zero_std_group.float().mean(),
            "train/skipped_group_fraction": adv.is_skipped_group.float().mean(),
            "train/group_members": present.sum(-1).float().mean(),
            "train/hard_scene_fraction": result.is_hard.float().mean(),
            "train/queue_size": torch.tensor(float(len(self.hard_queue) if self.hard_queue is not None else 0)),
            "train/updates": torch.tensor(float(self.updates)),
            "train/reward_step_mean": record.reward[record.is_valid].mean(),
            **{f"train/{name}": getattr(record, name)[record.is_valid].mean()
               for name in ("q_prog", "q_comf", "q_obj", "q_lane")},
            # every revision key at every update (NaN, 0 samples between revisions): a logger would otherwise
            # repeat the last revision's values until the next one
            "revision/loss": none, "revision/classification": none, "revision/regression": none,
            "revision/grad_norm": none, "revision/samples": torch.tensor(0.0),
            **result.terms, **result.grad_norms, **(result.revision or {}),
        }
        outcomes = result.outcomes  # group statistics before scene selection: how much of a batch can teach safety
        stats |= {"train/mixed_group_fraction": outcomes.is_mixed_group.float().mean(),
                  "train/all_safe_group_fraction": outcomes.is_all_safe_group.float().mean(),
                  "train/all_failed_group_fraction": outcomes.is_all_failed_group.float().mean(),
                  "train/all_safe_advantage_share": grpo.advantage_share(adv.advantage, outcomes.is_all_safe_group),
                  "train/mixed_advantage_share": grpo.advantage_share(adv.advantage, outcomes.is_mixed_group)}
        if result.is_greedy_failure is not None:
            stats["train/greedy_failure_fraction"] = result.is_greedy_failure.float().mean()
        if self.scorer_config.quality_term == "centering":  # the in-house preset's q_ctr (NaN off-lane)
            stats["train/q_ctr"] = record.q_ctr[record.is_valid].nanmean()
        if filtered is not None:
            eligible = judged & filtered.is_eligible
            truth = record.is_faithful  # the world model's own error draw (all True when it reports none)
            stats |= {"train/faithful_fraction": _fraction(filtered.is_faithful, judged),
                      "train/avfe_eligible_fraction": _fraction(filtered.is_eligible, judged),
                      "train/avfe_rejected_fraction": _fraction(~filtered.is_faithful, eligible),
                      "train/avfe_caught_unfaithful": _fraction(~filtered.is_faithful, eligible & ~truth),
                      "train/avfe_rejected_faithful": _fraction(~filtered.is_faithful, eligible & truth)}
        else:
            stats["train/faithful_fraction"] = torch.tensor(1.0)
        groups = self.optimizers().param_groups
        names = ("heads", "backbone") if len(groups) == 2 else tuple(f"group{i}" for i in range(len(groups)))
        stats |= {f"lr/{name}": torch.tensor(group["lr"]) for name, group in zip(names, groups, strict=True)}
        t = self.timer.seconds  # rollout = world_model + rollout_policy + the rest (scoring and glue)
        t["rollout_scoring_and_glue"] = t["rollout"] - t["world_model"] - t["rollout_policy"]
        seconds = self.timer.pop()
        sessions = int(present.sum())
        self.timer.count("rollouts", sessions)
        self.timer.count("session_chunks", int(record.is_valid.sum()))  # valid steps: the chunks driven
        stats |= {f"time/{k}": torch.tensor(v) for k, v in seconds.items()}
        stats["time/rollouts_per_s"] = torch.tensor(sessions / max(seconds.get("update", 0.0), 1e-9))
        self.log_dict({k: torch.as_tensor(v, dtype=torch.float32).detach().cpu() for k, v in stats.items()},
                      batch_size=len(batch))
        self.log("train/return", returns[present].mean().float(), prog_bar=True, batch_size=len(batch))
        every = self.hparams.picture_every_n_updates
        if every and self.updates % every == 0:
            self.log_pictures("train/rollouts", record, batch.scenes)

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
        """Scenes and start frames ``[E]`` of the validation episodes of a batch (``val_episodes_per_scene``)."""
        hp = self.hparams
        return episode_starts(batch.scenes, batch.start_frame, hp.val_episodes_per_scene, hp.val_episode_stride,
                              hp.steps * self.evaluator.world_model.chunk_frames)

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
    def lr_multiplier(self, update: int) -> float:
        """Base-lr multiplier after ``update`` RL updates: ``lr_values[i] / lr`` past ``lr_milestones[i]``."""
        value = self.hparams.lr
        for milestone, lr in zip(self.lr_milestones, self.lr_values, strict=True):
            if update >= milestone:
                value = lr
        return value / self.hparams.lr

    def configure_optimizers(self):
        """AdamW over pi_theta only: the heads at ``lr``, the rest at ``backbone_lr_scale * lr``."""
        hp = self.hparams
        optimizer = torch.optim.AdamW(parameter_groups(self.policy, hp.lr, hp.backbone_lr_scale, hp.weight_decay))
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, self.lr_multiplier)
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
