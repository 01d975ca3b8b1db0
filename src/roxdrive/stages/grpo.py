"""Stage 2: scene-level closed-loop GRPO on world-model rollouts (paper Sec. "Method Overview", Sec.
"Scene-Level Closed-Loop GRPO" Eqs. dense_reward-regularization, Eq. total_loss, Algorithms 1-2, appendix
"More Implementation Details").

``python train.py fit --config configs/grpo.yaml`` trains a copy pi_theta of the pretrained planner against a
frozen world model: every ``training_step`` is one RL update (Algorithm 1): rollout -> score -> AVFE filter ->
returns -> group advantages -> hard-scene admission -> loss -> update -> log, and every ``every_n_updates``
updates the hard-scene queue is revised with L_hard. The AVFE filter and the queue are callbacks
(``callbacks.AVFEFilter``, ``callbacks.HardSceneQueue``) found in ``trainer.callbacks`` by type; without the
filter every rollout is kept ("RL w. All Rollouts"), without the queue there is no revision.

Group modes (``group_mode``):

* ``sample`` (in-house): G independent sessions per scene, each step's candidate drawn from
  softmax(z / temperature) (``roxdrive.evaluation.rollout``).
* ``tree`` (nuScenes): at every decision step each live session enumerates ``group_size`` distinct candidates,
  drawn without replacement from softmax(z / temperature) (Gumbel top-k), and each non-terminal branch is
  expanded again, giving a logical group of up to ``group_size ** steps`` trajectories (6 x 6 = 36). A branch
  that ends early is ONE member of the group (its duplicate leaves are masked by ``is_absent``). Branching
  forks world-model sessions, so the world model's session state must live in ``Sessions`` (true of every
  ``SessionWorldModel``).
"""

from __future__ import annotations

import copy
import random
import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import fields, replace
from typing import Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.loggers import WandbLogger
from torch import Tensor, nn

from callbacks.avfe_filter import AVFEFilter
from callbacks.hard_scene_queue import HardSceneQueue, is_hard_scene
from datamodules.batches import ClosedLoopBatch
from roxdrive import grpo
from roxdrive.checkpoints import CheckpointError, load_stage_checkpoint, stamp
from roxdrive.evaluation import ClosedLoopEvaluator, RolloutRecord, rollout, rollout_pictures
from roxdrive.losses import imitation_loss
from roxdrive.planner import Planner, PlannerOutput, parameter_groups
from roxdrive.scoring import ScorerConfig
from roxdrive.stages.pretrain import load_planner
from roxdrive.world_model import EmbeddedWorldModel, Sessions, SessionWorldModel

FROZEN_PREFIXES = ("reference.",)


# ------------------------------------------------------------------------------------------ timing
class Timer:
    """Wall-clock seconds per named section, accumulated until ``pop``."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - start

    def pop(self) -> dict[str, float]:
        out, self.seconds = dict(self.seconds), defaultdict(float)
        return out


class _TimedPlanner(nn.Module):
    """The planner, with its forward time counted as ``rollout_policy``."""

    def __init__(self, planner: nn.Module, timer: Timer):
        super().__init__()
        self.planner, self.timer = planner, timer

    def forward(self, obs: Any) -> PlannerOutput:
        with self.timer.section("rollout_policy"):
            return self.planner(obs)


class _TimedWorldModel:
    """A world model with its ``reset`` / ``step`` time counted as ``world_model``; keeps the last step's sessions
    and, when ``fork_from`` is given, opens its sessions by forking those instead of resetting (tree mode)."""

    def __init__(self, base: Any, timer: Timer, fork_from: Sessions | None = None, repeats: int = 1):
        self.base, self.timer, self.fork_from, self.repeats = base, timer, fork_from, repeats
        self.frame_rate, self.chunk_frames, self.cameras = base.frame_rate, base.chunk_frames, base.cameras
        self.last_sessions: Sessions | None = None

    def reset(self, scenes, start_frames, group_size) -> Sessions:
        if self.fork_from is not None:
            return fork_sessions(self.fork_from, self.repeats)
        with self.timer.section("world_model"):
            return self.base.reset(scenes, start_frames, group_size)

    def step(self, sessions: Sessions, actions: Tensor):
        with self.timer.section("world_model"):
            result = self.base.step(sessions, actions)
        self.last_sessions = result.sessions
        return result


# ------------------------------------------------------------------------------------- tree rollout
def fork_sessions(sessions: Sessions, repeats: int) -> Sessions:
    """Each session copied ``repeats`` times, copies adjacent (session s -> rows s * repeats ... ), so a scene's
    ``group_size`` becomes ``group_size * repeats``; every per-session tensor, list and state entry is copied."""
    S = len(sessions)

    def rep(value: Any) -> Any:
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == S:
            return value.repeat_interleave(repeats, dim=0)
        if isinstance(value, list) and len(value) == S and value is not sessions.scenes:
            return [v for v in value for _ in range(repeats)]
        return value

    changes = {f.name: rep(getattr(sessions, f.name)) for f in fields(sessions)
               if f.name not in ("scenes", "group_size", "state")}
    return replace(sessions, **changes, group_size=sessions.group_size * repeats,
                   state={k: rep(v) for k, v in sessions.state.items()})


class _EnumeratingPlanner(nn.Module):
    """Tree mode: rows come in blocks of ``branches`` copies of one state; row j of a block is forced (one-hot
    logits, taken by ``argmax``) onto the j-th of ``branches`` distinct candidates drawn without replacement
    from softmax(z / temperature) of that state (Gumbel top-k)."""

    def __init__(self, planner: nn.Module, branches: int, temperature: float, generator: torch.Generator):
        super().__init__()
        self.planner, self.branches, self.temperature, self.generator = planner, branches, temperature, generator

    def forward(self, obs: Any) -> PlannerOutput:
        out = self.planner(obs)
        logits = out.logits.detach().float().cpu()  # (S, K)
        parents = logits[:: self.branches] / self.temperature  # (P, K)
        gumbel = -torch.log(-torch.log(torch.rand(parents.shape, generator=self.generator).clamp_min(1e-20)))
        chosen = (parents + gumbel).topk(self.branches, dim=-1).indices.flatten()  # (S,) row p*b+j -> j-th draw
        forced = torch.full_like(logits, -1e9).scatter_(1, chosen[:, None], 0.0)
        return PlannerOutput(trajectories=out.trajectories, logits=forced.to(out.logits.device))


def tree_rollout(planner: nn.Module, world_model: Any, scenes: list, start_frames: Tensor, branches: int,
                 steps: int, scorer_config: ScorerConfig, temperature: float, generator: torch.Generator,
                 history_frames: int, history_stride: int, timer: Timer) -> tuple[RolloutRecord, Tensor, Tensor]:
    """Tree-mode rollout: ``steps`` stages of one decision step, each expanding every session ``branches``
    ways (see the module docstring). Built from ``roxdrive.evaluation.rollout`` stage by stage.

    Returns ``(record, is_absent [B, b^L], state_of [B, b^L, L])``: the record over the b^L leaves (leaf g's
    stage-l step is its stage-l ancestor's), the duplicate leaves of branches that ended early, and an id of
    the state each step was decided in (siblings share it; the policy is re-run once per state).
    """
    B, b, Lh = len(scenes), branches, steps
    stages: list[RolloutRecord] = []
    wm = _TimedWorldModel(world_model, timer)
    enum = _EnumeratingPlanner(planner, b, temperature, generator)
    for stage in range(Lh):
        stages.append(rollout(enum, wm, scenes, start_frames + stage * world_model.chunk_frames, b ** (stage + 1), 1,
                              scorer_config, "argmax", 1.0, None, history_frames, history_stride))
        ended = stages[-1].is_terminal[:, :, 0].reshape(-1)  # rollout() deactivates terminal sessions itself
        last = replace(wm.last_sessions, is_active=wm.last_sessions.is_active & ~ended,
                       consumed_generated=stages[-1].consumed_generated.reshape(-1))
        wm = _TimedWorldModel(world_model, timer, fork_from=last, repeats=b)
    G = b**Lh
    leaf = torch.arange(G)
    grids: dict[str, Any] = {}
    for f in fields(RolloutRecord):
        first = getattr(stages[0], f.name)
        if isinstance(first, Tensor) and first.dim() >= 3 and first.shape[:3] == (B, b, 1):
            grids[f.name] = torch.cat([getattr(rec, f.name)[:, leaf // b ** (Lh - 1 - stage)]
                                       for stage, rec in enumerate(stages)], dim=2)  # (B, G, L, ...)
    final = stages[-1]
    chunk = final.chunk_frames
    video_valid = torch.cat([torch.ones(B, G, 1, dtype=torch.bool), grids["is_valid"].repeat_interleave(chunk, -1)], -1)
    record = RolloutRecord(scene_id=final.scene_id, group_size=G, chunk_frames=chunk, **grids, video=final.video,
                           video_valid=video_valid, is_session_failed=final.is_session_failed,
                           failure_reason=final.failure_reason, consumed_generated=final.consumed_generated,
                           is_faithful=final.is_faithful)
    child = torch.stack([(leaf // b ** (Lh - 1 - stage)) % b for stage in range(Lh)], -1)  # (G, L) branch per stage
    is_absent = (~record.is_valid & (child != 0)).any(-1)  # (B, G) a copy of a branch that had already ended
    node = torch.stack([leaf // b ** (Lh - stage) for stage in range(Lh)], -1)  # (G, L) the deciding state's node
    state_of = (torch.arange(B)[:, None, None] * Lh + torch.arange(Lh)) * G + node  # (B, G, L)
    return record, is_absent, state_of


# ------------------------------------------------------------------------------------------- module
class GRPOModule(L.LightningModule):
    """Scene-level closed-loop GRPO (manual optimisation; one ``training_step`` = one RL update).

    Args:
        planner_checkpoint: the pretrain stage's checkpoint (``python train.py fit --config configs/pretrain.yaml``)
            or a GRPO checkpoint to continue from; pi_theta is built from it and pi_ref is a frozen copy.
        vocabulary: optional vocabulary file the checkpoint must have been trained on (mismatch: an error).
        world_model: the frozen world model (subclass mode, e.g. ``roxdrive.world_model.EmbeddedWorldModel``);
            None builds the embedded one with the DataModule's camera, ``chunk_frames`` 12 and
            ``unfaithful_prob`` 0.2 (so that AVFE filtering has unfaithful sessions to catch).
        group_mode: ``sample`` (G independent sessions) or ``tree`` (enumerate and expand; module docstring).
        group_size: G sessions per scene (sample) or the branching factor b (tree; logical group b^L).
            Paper: in-house 4 (sample), nuScenes 6 (tree, 6 x 6). Needs G >= 2 (and K >= b in tree mode).
        steps: decision steps L of a rollout; with the world model's ``chunk_frames`` the horizon is
            ``steps * chunk_frames`` frames (nuScenes 2 x 24, in-house 10 x 8, embedded 4 x 12), at most the
            DataModule's ``rollout_frames``.
        temperature: sampling temperature of softmax(z / temperature) (paper 1.0); the loss uses the same.
        scorer_preset, scorer_overrides: ``ScorerConfig.nuscenes`` or ``.inhouse`` and field overrides.
        gamma: discount per decision step (paper 0.99).
        a_max: advantage clipping A_max (3.0); eps: Eq. advantage's epsilon (1e-12); zero_std_tol: a kept
            group whose return std is at or below this counts as all-equal (zero advantages).
        beta: KL weight (nuScenes 0.4, in-house 0.01); lam: entropy weight lambda (1e-3).
        lr: AdamW base learning rate of the heads (1e-4); backbone_lr_scale: the rest at this fraction (0.1);
            weight_decay: AdamW weight decay (0.01).
        lr_milestones, lr_values: the base learning rate becomes ``lr_values[i]`` after ``lr_milestones[i]`` RL
            updates (paper 3e-5 after 50, 1e-5 after 100); the backbone keeps its ``backbone_lr_scale``.
        gradient_clip: gradient-norm clipping of the RL step (10.0); the revision step's (30.0) is the queue's.
        picture_every_n_updates: BEV pictures of the rollouts to wandb every this many updates (0: never).
        seed: seed of the rollout sampler (per rank: seed + global rank).

    Validation (``trainer.val_check_interval`` = every N updates) runs ``ClosedLoopEvaluator`` (greedy, one
    session per scene) on the closed-loop validation split and logs ``closed_loop/*``.
    """

    def __init__(self, planner_checkpoint: str = "runs/pretrain/checkpoints/last.ckpt", vocabulary: str | None = None,
                 world_model: SessionWorldModel | None = None, group_mode: Literal["sample", "tree"] = "sample",
                 group_size: int = 4, steps: int = 4, temperature: float = 1.0,
                 scorer_preset: Literal["nuscenes", "inhouse"] = "nuscenes", scorer_overrides: dict | None = None,
                 gamma: float = 0.99, a_max: float = 3.0, eps: float = 1e-12, zero_std_tol: float = 1e-6,
                 beta: float = 0.4, lam: float = 1e-3, lr: float = 1e-4, backbone_lr_scale: float = 0.1,
                 weight_decay: float = 0.01, lr_milestones: list[int] | None = None,
                 lr_values: list[float] | None = None, gradient_clip: float = 10.0,
                 picture_every_n_updates: int = 25, seed: int = 0):
        super().__init__()
        self.automatic_optimization = False
        lr_milestones = [50, 100] if lr_milestones is None else list(lr_milestones)
        lr_values = [3e-5, 1e-5] if lr_values is None else list(lr_values)
        problems = []
        if group_mode not in ("sample", "tree"):
            problems.append(f"group_mode={group_mode!r}: choose sample or tree")
        if group_size < 2:
            problems.append(f"group_size={group_size}: GRPO needs G >= 2 rollouts per scene")
        if steps < 1:
            problems.append(f"steps={steps}: must be >= 1")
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
        if len(lr_milestones) != len(lr_values) or lr_milestones != sorted(lr_milestones):
            problems.append(f"lr_milestones={lr_milestones} and lr_values={lr_values}: need equal lengths and "
                            "increasing milestones")
        if scorer_preset not in ("nuscenes", "inhouse"):
            problems.append(f"scorer_preset={scorer_preset!r}: choose nuscenes or inhouse")
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.save_hyperparameters(ignore=["world_model"])
        self.policy: Planner = load_planner(planner_checkpoint, vocabulary=vocabulary)
        self.planner_meta = load_stage_checkpoint(planner_checkpoint, ("pretrain", "grpo"))["roxdrive_meta"]
        self.reference = copy.deepcopy(self.policy).eval().requires_grad_(False)  # pi_ref, frozen
        self.world_model = world_model
        self.scorer_config = getattr(ScorerConfig, scorer_preset)(**(scorer_overrides or {}))
        self.lr_milestones, self.lr_values = lr_milestones, lr_values
        self.updates = 0  # RL updates done (the schedule's clock; saved in checkpoints)
        self.timer = Timer()
        self.generator = torch.Generator().manual_seed(seed)
        self.evaluator: ClosedLoopEvaluator | None = None
        self.avfe_filter: AVFEFilter | None = None
        self.hard_queue: HardSceneQueue | None = None

    # ---------------------------------------------------------------------------------------- setup
    def setup(self, stage: str) -> None:
        """Check the DataModule against the policy and build the world model and the evaluator."""
        dm = self.trainer.datamodule
        hp = self.hparams
        if self.world_model is None:
            self.world_model = EmbeddedWorldModel(camera=dm.camera_config(), unfaithful_prob=0.2, seed=hp.seed)
        problems = []
        if getattr(dm, "task", None) != "closed_loop":
            problems.append(f"data.init_args.task is {getattr(dm, 'task', None)!r}; set it to closed_loop")
        chunk = self.world_model.chunk_frames
        if hp.steps * chunk > dm.rollout_frames:
            problems.append(f"steps x chunk_frames = {hp.steps} x {chunk} exceeds data.init_args.rollout_frames="
                            f"{dm.rollout_frames}; raise rollout_frames or take fewer steps")
        if chunk > self.policy.horizon:
            problems.append(f"the world model's chunk_frames={chunk} exceeds the planner's horizon "
                            f"{self.policy.horizon}")
        if dm.future_frames != self.policy.horizon:
            problems.append(f"data.init_args.future_frames={dm.future_frames} must equal the planner's horizon "
                            f"{self.policy.horizon} (hard-scene revision reads expert futures)")
        history = getattr(self.policy, "history_frames", dm.history_frames)
        if history != dm.history_frames:
            problems.append(f"data.init_args.history_frames={dm.history_frames} but the planner reads {history}")
        camera = getattr(self.world_model, "camera", None)
        if camera is not None and camera != dm.camera_config():
            problems.append(f"the world model's camera {camera} differs from the data's {dm.camera_config()}")
        if abs(self.world_model.frame_rate - dm.frame_rate) > 1e-6:
            problems.append(f"world model at {self.world_model.frame_rate} Hz, data at {dm.frame_rate} Hz")
        if hp.group_mode == "tree" and self.policy.num_anchors < hp.group_size:
            problems.append(f"tree mode enumerates group_size={hp.group_size} distinct candidates of K="
                            f"{self.policy.num_anchors}")
        if problems:
            raise ValueError("GRPOModule: " + "; ".join(problems))
        self.history = dict(history_frames=dm.history_frames, history_stride=dm.history_stride)
        self.generator = torch.Generator().manual_seed(hp.seed + self.trainer.global_rank)
        evaluation_model = copy.deepcopy(self.world_model)
        self.evaluator = ClosedLoopEvaluator(evaluation_model, hp.steps, self.scorer_config, **self.history)
        self.evaluator_generator_state = getattr(evaluation_model, "generator", torch.Generator()).get_state()
        self.avfe_filter = next((c for c in self.trainer.callbacks if isinstance(c, AVFEFilter)), None)
        self.hard_queue = next((c for c in self.trainer.callbacks if isinstance(c, HardSceneQueue)), None)

    # -------------------------------------------------------------------------------------- training
    def training_step(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        """One RL update (Algorithm 1 lines 5-22)."""
        record, is_absent, state_of = self.rollout(batch)                 # lines 5-12: rollout and dense scoring
        is_faithful, filtered = self.filter_rollouts(record)             # line 13: AVFE filter (Algorithm 2)
        keep = is_faithful & ~record.is_session_failed & ~is_absent       # the group G* of every scene
        returns = grpo.discounted_returns(record.reward, record.is_valid, self.hparams.gamma)  # (B, G)
        adv = grpo.group_advantages(returns, keep, self.hparams.a_max, self.hparams.eps, self.hparams.zero_std_tol)
        is_hard = self.admit_hard_scenes(batch, record, keep)             # lines 15-17: the hard-scene queue
        terms = self.rl_losses(record, state_of, adv.advantage, keep)     # line 18: Eqs. 11, 13
        grad_norm = self.optimise(terms["loss/total"], self.hparams.gradient_clip, step_schedule=True)  # line 19
        revision = self.revise_hard_scenes()                              # alpha L_hard every N updates
        self.log_update(batch, record, returns, adv, keep, is_absent, filtered, is_hard, terms, grad_norm, revision)

    @torch.no_grad()
    def rollout(self, batch: ClosedLoopBatch) -> tuple[RolloutRecord, Tensor, Tensor]:
        """G sessions per scene (sample or tree mode); ``(record, is_absent [B, G], state_of [B, G, L])``."""
        hp = self.hparams
        start = batch.start_frame.cpu()
        planner = _TimedPlanner(self.policy, self.timer)
        with self.timer.section("rollout"):
            if hp.group_mode == "tree":
                return tree_rollout(planner, self.world_model, batch.scenes, start, hp.group_size, hp.steps,
                                    self.scorer_config, hp.temperature, self.generator, timer=self.timer,
                                    **self.history)
            record = rollout(planner, _TimedWorldModel(self.world_model, self.timer), batch.scenes, start,
                             hp.group_size, hp.steps, self.scorer_config, "sample", hp.temperature, self.generator,
                             **self.history)
        B, G, Lh = record.index.shape
        return record, torch.zeros(B, G, dtype=torch.bool), torch.arange(B * G * Lh).view(B, G, Lh)

    def filter_rollouts(self, record: RolloutRecord) -> tuple[Tensor, Any]:
        """``is_faithful [B, G]`` from the AVFE filter (all True without the callback) and its full result."""
        if self.avfe_filter is None:
            return torch.ones_like(record.is_session_failed), None
        with self.timer.section("avfe"):
            result = self.avfe_filter.filter(record)
        return result.is_faithful, result

    def admit_hard_scenes(self, batch: ClosedLoopBatch, record: RolloutRecord, keep: Tensor) -> Tensor:
        """``is_hard [B]`` on raw outcomes (terminal events, mean raw q_prog), queued when the queue exists."""
        is_terminal = (record.is_terminal & record.is_valid).any(-1)  # (B, G)
        progress = grpo.masked_step_mean(record.q_prog, record.is_valid)  # (B, G)
        min_progress = self.hard_queue.min_progress if self.hard_queue is not None else 0.5
        is_hard = is_hard_scene(is_terminal, progress, keep, min_progress)
        if self.hard_queue is not None:
            self.hard_queue.admit(batch.scene_id, batch.start_frame.cpu(), is_hard)
        return is_hard

    def policy_logits(self, record: RolloutRecord, state_of: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Logits ``[N, K]`` of pi_theta (with gradients) and pi_ref at the stored observations of ``rows [N]``
        (flat B*G*L indices), each distinct state run once."""
        ids, inverse = torch.unique(state_of.flatten()[rows], return_inverse=True)
        first = torch.zeros(len(ids), dtype=torch.long).scatter_(0, inverse, rows)  # a row per distinct state
        obs = record.observations()
        obs = replace(obs, frames=obs.frames[first], speed=obs.speed[first], acceleration=obs.acceleration[first],
                      command=obs.command[first], scene_id=[obs.scene_id[i] for i in first.tolist()]).to(self.device)
        with self.timer.section("policy"):
            logits = self.policy(obs).logits / self.hparams.temperature  # (U, K)
            with torch.no_grad():
                ref_logits = self.reference(obs).logits / self.hparams.temperature
        return logits[inverse.to(self.device)], ref_logits[inverse.to(self.device)]

    def rl_losses(self, record: RolloutRecord, state_of: Tensor, advantage: Tensor, keep: Tensor) -> dict[str, Tensor]:
        """L_cl-grpo (Eq. cl_grpo_loss), L_kl and L_ae (Eq. regularization) and their total (Eq. total_loss)."""
        valid = record.is_valid & keep[..., None]  # (B, G, L) steps that enter a loss
        rows = torch.nonzero(valid.flatten()).flatten()
        shape = valid.shape
        logp = torch.zeros(shape.numel(), device=self.device)
        kl, entropy = torch.zeros_like(logp), torch.zeros_like(logp)
        if len(rows):
            logits, ref_logits = self.policy_logits(record, state_of, rows)
            index = record.index.flatten()[rows].to(self.device)
            logp = logp.index_put((rows.to(self.device),), grpo.selected_logprob(logits, index))
            kl = kl.index_put((rows.to(self.device),), grpo.categorical_kl(logits, ref_logits))
            entropy = entropy.index_put((rows.to(self.device),), grpo.categorical_entropy(logits))
        else:  # nothing kept on this rank: a zero that still reaches every parameter (DDP needs all grads)
            logp = logp + self.zero_through_parameters()
        valid, keep, advantage = valid.to(self.device), keep.to(self.device), advantage.to(self.device)
        l_grpo = grpo.cl_grpo_loss(advantage.float(), grpo.rollout_logprob(logp.view(shape), valid), keep)
        l_kl = grpo.regularization(kl.view(shape), valid, keep)
        l_ae = grpo.regularization(entropy.view(shape), valid, keep)
        total = grpo.total_loss(l_grpo, l_kl, l_ae, self.hparams.beta, self.hparams.lam)
        return {"loss/cl_grpo": l_grpo, "loss/kl": l_kl, "loss/entropy": l_ae, "loss/total": total}

    def zero_through_parameters(self) -> Tensor:
        """An exact 0 connected to every trainable parameter (keeps DDP's gradient all-reduce in step)."""
        return sum(p.sum() for p in self.policy.parameters() if p.requires_grad) * 0.0

    def optimise(self, loss: Tensor, clip: float, step_schedule: bool) -> Tensor:
        """Backward, clip the gradient norm to ``clip``, step AdamW; advance the schedule after an RL update."""
        optimizer = self.optimizers()
        with self.timer.section("backward"):
            optimizer.zero_grad()
            self.manual_backward(loss)
            grad_norm = torch.nn.utils.clip_grad_norm_([p for p in self.policy.parameters() if p.requires_grad], clip)
            optimizer.step()
        if step_schedule:
            self.updates += 1
            self.lr_schedulers().step()
        return grad_norm

    def revise_hard_scenes(self) -> dict[str, Tensor] | None:
        """Expert-guided revision alpha L_hard (Eq. hard_revision_loss) on the queued scenes when it is due.

        Every rank takes part (DDP): when any rank has hard scenes, a rank with an empty queue backs up an
        exact zero (``is_queue_empty_on_rank``), so the gradient is the average over ranks.
        """
        queue = self.hard_queue
        if queue is None or not queue.is_due(self.updates):
            return None
        has_scenes = self.trainer.strategy.reduce_boolean_decision(len(queue) > 0, all=False)
        if not has_scenes:
            return None
        with self.timer.section("revision"):
            batch = queue.pop_batch(self.trainer.datamodule, self.world_model.chunk_frames)
            is_queue_empty_on_rank = batch is None
            if is_queue_empty_on_rank:
                loss, parts = self.zero_through_parameters(), {}
            else:
                out = self.policy(batch.to(self.device))
                loss, parts = imitation_loss(out.logits, out.trajectories, batch.future, anchors=self.policy.vocabulary)
            grad_norm = self.optimise(queue.alpha * loss, queue.gradient_clip, step_schedule=False)
        return {"revision/loss": loss.detach(), "revision/grad_norm": grad_norm, "revision/samples":
                torch.tensor(0.0 if is_queue_empty_on_rank else float(len(batch))),
                **{f"revision/{k}": v for k, v in parts.items() if k != "matched_index"}}

    # --------------------------------------------------------------------------------------- logging
    def log_update(self, batch: ClosedLoopBatch, record: RolloutRecord, returns: Tensor, adv: grpo.GroupAdvantages,
                   keep: Tensor, is_absent: Tensor, filtered: Any, is_hard: Tensor, terms: dict[str, Tensor],
                   grad_norm: Tensor, revision: dict[str, Tensor] | None) -> None:
        """Per-update diagnostics: returns, advantages, masks, losses, KL, entropy, learning rates, timings."""
        present = ~is_absent  # (B, G) distinct group members
        is_terminal = (record.is_terminal & record.is_valid).any(-1)  # (B, G)
        kept_adv = adv.advantage[keep]
        stats = {
            "train/return_mean": returns[present].mean(), "train/return_std": returns[present].std(correction=0),
            "train/advantage_mean": kept_adv.mean() if len(kept_adv) else torch.tensor(0.0),
            "train/advantage_abs": kept_adv.abs().mean() if len(kept_adv) else torch.tensor(0.0),
            "train/advantage_clipped": (kept_adv.abs() >= self.hparams.a_max).float().mean()
            if len(kept_adv) else torch.tensor(0.0),
            "train/kept_fraction": keep[present].float().mean(),
            "train/faithful_fraction": (filtered.is_faithful[present & ~record.is_session_failed].float().mean()
                                        if filtered is not None else torch.tensor(1.0)),
            "train/avfe_eligible_fraction": (filtered.is_eligible[present].float().mean()
                                             if filtered is not None else torch.tensor(0.0)),
            "train/session_failed_fraction": record.is_session_failed[present].float().mean(),
            "train/terminal_rate": is_terminal[present].float().mean(),
            "train/collision_rate": (record.is_collision & record.is_terminal & record.is_valid).any(-1)[present]
            .float().mean(),
            "train/zero_std_group_fraction": adv.is_zero_std_group.float().mean(),
            "train/skipped_group_fraction": adv.is_skipped_group.float().mean(),
            "train/group_members": present.sum(-1).float().mean(),
            "train/hard_scene_fraction": is_hard.float().mean(),
            "train/queue_size": torch.tensor(float(len(self.hard_queue) if self.hard_queue is not None else 0)),
            "train/grad_norm": grad_norm, "train/updates": torch.tensor(float(self.updates)),
            "train/reward_step_mean": record.reward[record.is_valid].mean(),
            "train/q_prog": record.q_prog[record.is_valid].mean(), "train/q_comf": record.q_comf[record.is_valid].mean(),
            "train/q_obj": record.q_obj[record.is_valid].mean(), "train/q_lane": record.q_lane[record.is_valid].mean(),
            **{f"train/{k}": v for k, v in terms.items()}, **(revision or {}),
        }
        for i, group in enumerate(self.optimizers().param_groups):
            stats[f"lr/group{i}"] = torch.tensor(group["lr"])
        seconds = self.timer.pop()
        stats |= {f"time/{k}": torch.tensor(v) for k, v in seconds.items()}
        stats["time/rollout_scoring_and_glue"] = torch.tensor(seconds.get("rollout", 0.0) - seconds.get("world_model", 0.0)
                                                      - seconds.get("rollout_policy", 0.0))
        self.log_dict({k: torch.as_tensor(v, dtype=torch.float32).detach().cpu() for k, v in stats.items()},
                      batch_size=len(batch), prog_bar=False)
        self.log("train/return", returns[present].mean().float(), prog_bar=True, batch_size=len(batch))
        every = self.hparams.picture_every_n_updates
        if every and self.updates % every == 0:
            self.log_pictures("train/rollouts", record, batch)

    def log_pictures(self, key: str, record: RolloutRecord, batch: ClosedLoopBatch) -> None:
        pictures = rollout_pictures(record, batch.scenes)
        for logger in self.loggers:
            if isinstance(logger, WandbLogger) and pictures:
                logger.log_image(key, [img for _, img in pictures], caption=[c for c, _ in pictures])

    # ------------------------------------------------------------------------------------ validation
    def on_validation_epoch_start(self) -> None:
        """Every validation sees the same world-model error draws (comparable across updates)."""
        generator = getattr(self.evaluator.world_model, "generator", None)
        if generator is not None:
            generator.set_state(self.evaluator_generator_state)
        self.evaluator.metrics.reset()

    def validation_step(self, batch: ClosedLoopBatch, batch_idx: int) -> None:
        record = self.evaluator(self.policy, batch.scenes, batch.start_frame.cpu())
        every = self.hparams.picture_every_n_updates
        if batch_idx == 0 and every:
            self.log_pictures("val/rollouts", record, batch)

    def on_validation_epoch_end(self) -> None:
        self.log_dict({k: v.float() for k, v in self.evaluator.metrics.compute().items()}, sync_dist=False)

    # ---------------------------------------------------------------------------------- optimisation
    def lr_multiplier(self, update: int) -> float:
        """Base-lr multiplier after ``update`` RL updates: ``lr_values[i] / lr`` past ``lr_milestones[i]``."""
        value = self.hparams.lr
        for milestone, lr in zip(self.lr_milestones, self.lr_values, strict=True):
            if update >= milestone:
                value = lr
        return value / self.hparams.lr

    def configure_optimizers(self):
        hp = self.hparams
        optimizer = torch.optim.AdamW(parameter_groups(self.policy, hp.lr, hp.backbone_lr_scale, hp.weight_decay))
        schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, self.lr_multiplier)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    # ----------------------------------------------------------------------------------- checkpoints
    def state_dict(self, *args, **kwargs) -> dict[str, Any]:
        """The trainable policy only: pi_ref is rebuilt from ``planner_checkpoint``, the world model from its config."""
        state = super().state_dict(*args, **kwargs)
        for key in [k for k in state if k.startswith(FROZEN_PREFIXES)]:
            del state[key]
        return state

    def load_state_dict(self, state_dict: dict[str, Any], strict: bool = True, assign: bool = False):
        """Load the policy; the frozen reference's keys may be absent (they are never saved)."""
        result = super().load_state_dict(state_dict, strict=False, assign=assign)
        missing = [k for k in result.missing_keys if not k.startswith(FROZEN_PREFIXES)]
        if strict and (missing or result.unexpected_keys):
            raise CheckpointError(f"GRPO checkpoint does not fit the policy: missing {missing}, unexpected "
                                  f"{result.unexpected_keys}")
        return result

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        planner = dict(self.planner_meta["planner"], state_prefix="policy.")
        stamp(checkpoint, "grpo", planner=planner, vocabulary=self.planner_meta["vocabulary"])
        checkpoint["roxdrive_grpo"] = {
            "updates": self.updates, "generator": self.generator.get_state(),
            "world_model_generator": getattr(self.world_model, "generator", torch.Generator()).get_state(),
            "torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Resume: the update counter and every random stream (rollout sampler, world-model draws, global RNGs)."""
        state = checkpoint.get("roxdrive_grpo")
        if state is None:
            raise CheckpointError("this checkpoint has no GRPO training state (roxdrive_grpo); resume only from a "
                                  "checkpoint written by `python train.py fit --config configs/grpo.yaml`")
        self.updates = int(state["updates"])
        self._resume_state = state

    def on_train_start(self) -> None:
        state = getattr(self, "_resume_state", None)
        if state is None:
            return
        self.generator.set_state(state["generator"])
        if hasattr(self.world_model, "generator"):
            self.world_model.generator.set_state(state["world_model_generator"])
        torch.set_rng_state(state["torch"])
        np.random.set_state(state["numpy"])
        random.setstate(state["python"])
        self._resume_state = None
