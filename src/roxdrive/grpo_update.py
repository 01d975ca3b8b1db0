"""One scene-level closed-loop GRPO update up to its losses (paper Algorithm 1, lines 5-19; Sec. 4.3, Eqs. 8-13),
its scene selections (which windows it learns from) and the typed knobs of the GRPO stage, Lightning-free.

``GRPOUpdate(batch)`` reads like Algorithm 1: select windows -> rollout (the group mode) -> AVFE filter -> kept
group G* -> returns -> group advantages (Eq. 9) -> hard-scene admission -> losses (Eqs. 10-11, 13, 4). The optimiser
step, the revision loss L_hard (it reads the running DataModule) and the logging are the stage's
(``roxdrive.stages.grpo``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import torch
from torch import Tensor, nn

from roxdrive import grpo
from roxdrive.batches import ClosedLoopBatch
from roxdrive.faithfulness import FilterResult, RolloutFilter
from roxdrive.rollout import (
    GROUP_MODES,
    Group,
    GroupMode,
    GroupModeName,
    RolloutRecord,
    device_of,
    group_mode,
    observation_rows,
    rollout,
)
from roxdrive.scoring import ScorerConfig
from roxdrive.timing import Timer, section
from roxdrive.world_model import WorldModel

# --------------------------------------------------------------------------------- scene selection
# Scene selection: which of a batch's windows one GRPO update learns from (ours; docs/grpo.md "What makes GRPO
# work here"). The paper learns from every scene (``AllScenes``); the two others act at the two ends of the rollout:
#
# * ``GreedyFailureMining`` (``greedy_failures``), BEFORE the group rollout: the current policy drives every candidate
#   window greedily once, and the windows where it fails (topped up with other windows) are rolled out as groups;
# * ``DynamicSampling`` (``mixed``, DAPO's dynamic sampling), AFTER it: only the groups whose kept rollouts include a
#   failure and a safe one stay in G*; the others carry no safety signal.
#
# Both draw from the DataModule's training windows only; its ``batch_size`` is the candidate windows per update.


class SceneSelection:
    """``windows`` picks the windows to roll out as groups, ``groups`` the groups that stay in G*; the base class
    keeps everything (the paper's rule). ``scenes_per_update`` caps the selected scenes (None: all)."""

    name = "all"

    def __init__(self, scenes_per_update: int | None = None):
        self.scenes_per_update = scenes_per_update

    def windows(self, batch: ClosedLoopBatch, policy: nn.Module, world_model: WorldModel, steps: int,
                scorer_config: ScorerConfig, history_frames: int, history_stride: int,
                timer: Timer | None = None) -> tuple[ClosedLoopBatch, Tensor | None]:
        """The windows to roll out, and ``is_greedy_failure [candidates]`` when the rule measured it (else None)."""
        return batch, None

    def groups(self, outcomes: grpo.GroupOutcomes) -> Tensor:
        """``[B]`` bool, the groups that stay in G* given their kept rollouts' failure mix."""
        return torch.ones_like(outcomes.is_mixed_group)


class AllScenes(SceneSelection):
    """``all`` (the paper's): every window is rolled out and every group stays."""


class DynamicSampling(SceneSelection):
    """``mixed``: after the rollout, the first ``scenes_per_update`` groups with mixed failure outcomes stay in G*
    (``roxdrive.grpo.first_selected``)."""

    name = "mixed"

    def groups(self, outcomes: grpo.GroupOutcomes) -> Tensor:
        return grpo.first_selected(outcomes.is_mixed_group, self.scenes_per_update)


class GreedyFailureMining(SceneSelection):
    """``greedy_failures``: one greedy rollout of the current policy per candidate window (timed as ``mining``);
    at most ``mined_share * scenes_per_update`` failed windows, the update filled up to ``scenes_per_update`` with
    the first other windows (with no cap: every failure, or every window when none failed)."""

    name = "greedy_failures"

    def __init__(self, scenes_per_update: int | None = None, mined_share: float = 1.0):
        super().__init__(scenes_per_update)
        self.mined_share = mined_share

    @torch.no_grad()
    def windows(self, batch, policy, world_model, steps, scorer_config, history_frames, history_stride,
                timer=None) -> tuple[ClosedLoopBatch, Tensor]:
        with section(timer, "mining"):
            was_training = policy.training
            policy.eval()
            greedy = rollout(policy, world_model, batch.scenes, batch.start_frame.cpu(), 1, steps, scorer_config,
                             "argmax", history_frames=history_frames, history_stride=history_stride)
            policy.train(was_training)
        is_greedy_failure = greedy.is_failed[:, 0]  # (B,)
        limit = self.scenes_per_update
        mined = None if limit is None else int(round(self.mined_share * limit))
        chosen = grpo.first_selected(is_greedy_failure, mined)
        if limit is not None:  # the rest of the update: the first other windows
            chosen |= grpo.first_selected(~chosen, limit - int(chosen.sum()))
        elif not chosen.any():  # nothing failed: every window, so that the update still runs
            chosen = torch.ones_like(chosen)
        index = torch.nonzero(chosen).flatten().tolist()
        return ClosedLoopBatch(scenes=[batch.scenes[i] for i in index], start_frame=batch.start_frame[index],
                               scene_id=[batch.scene_id[i] for i in index]), is_greedy_failure


#: the scene selections by name (``GRPOModule``'s ``selection.scenes``)
SCENE_SELECTIONS: dict[str, type[SceneSelection]] = {rule.name: rule for rule in (AllScenes, DynamicSampling,
                                                                                  GreedyFailureMining)}


# ------------------------------------------------------------------------------------------- knobs
@dataclass(frozen=True)
class GroupConfig:
    """The group rollout of each scene (Sec. 4.3; ``roxdrive.rollout.GROUP_MODES``).

    Args:
        mode: ``sample`` (G independent sampled sessions, in-house), ``tree`` (enumerate and expand, nuScenes),
            ``first`` (ours: G distinct first decisions, then the greedy policy; the losses train the first
            decision only) or ``induced`` (ours: the greedy policy drives k steps, then G distinct decisions at
            that policy-induced state, then the greedy policy; the losses train that decision only).
        size: what the mode's number means: G sessions (sample), the branching factor b (tree; logical group b^L)
            or G distinct decisions (first, induced). Paper: in-house 4 (sample), nuScenes 6 (tree, 6 x 6). Needs
            >= 2 (and K >= size in tree, first and induced modes).
        steps: decision steps L of a rollout; with the world model's ``chunk_frames`` the horizon is
            ``steps * chunk_frames`` frames (nuScenes 2 x 24, in-house 10 x 8, embedded 4 x 12), at most the
            DataModule's ``rollout_frames``.
        temperature: sampling temperature of softmax(z / temperature) (paper 1.0); the losses use the same.
        branch_steps: ``induced`` only: the greedy steps k before the branch, drawn uniformly per window where the
            greedy policy does not fail (each in [0, steps); 0 is the logged start).
        failure_lead: ``induced`` only: where the greedy policy fails at step f, the window branches at
            max(f - failure_lead, 0) (0: at the failing decision; 2 by measurement: at the failing decision or the
            one before, nearly every decision still fails, docs/grpo.md). The DataModule's ``rollout_frames``
            should hold (max k + steps) chunks: a window whose scene ends sooner branches earlier.
    """

    mode: GroupModeName = "sample"
    size: int = 4
    steps: int = 4
    temperature: float = 1.0
    branch_steps: list[int] = field(default_factory=lambda: [0, 1, 2])
    failure_lead: int = 2

    def problems(self) -> list[str]:
        problems = []
        if self.mode not in GROUP_MODES:
            problems.append(f"group.mode={self.mode!r}: choose {', '.join(GROUP_MODES)}")
        if self.size < 2:
            problems.append(f"group.size={self.size}: GRPO needs G >= 2 rollouts per scene")
        if self.steps < 1:
            problems.append(f"group.steps={self.steps}: must be >= 1")
        if not self.temperature > 0:
            problems.append(f"group.temperature={self.temperature}: must be > 0")
        if self.mode == "induced" and (not self.branch_steps or any(not 0 <= k < self.steps for k in self.branch_steps)):
            problems.append(f"group.branch_steps={list(self.branch_steps)}: need values in [0, steps={self.steps})")
        if self.failure_lead < 0:
            problems.append(f"group.failure_lead={self.failure_lead}: must be >= 0")
        return problems

    def mode_strategy(self) -> GroupMode:
        """The ``roxdrive.rollout`` group mode these knobs name."""
        return group_mode(self.mode, self.size, self.branch_steps, self.failure_lead)


@dataclass(frozen=True)
class AdvantageConfig:
    """Returns and group advantages (Sec. 4.3, Eq. 9; ``roxdrive.grpo.group_advantages``).

    Args:
        gamma: discount per decision step (paper 0.99).
        a_max: advantage clipping A_max (3.0).
        eps: Eq. 9's epsilon (1e-12).
        zero_std_tol: a kept group whose return std is at or below this counts as all-equal (zero advantages,
            not round-off noise divided by eps).
        scale: the divisor of Eq. 9: ``group`` (the paper's sigma_R per scene), ``batch`` (one std of all kept
            returns, TRL's ``scale_rewards="batch"``) or ``none`` (centred only, Dr. GRPO). With ``group`` an
            all-safe group's centimetre progress differences get the same +-1 advantages as a crash-versus-safe
            group's (docs/grpo.md measures the difference).
        normaliser: the average of Eqs. 11 and 13: ``kept`` (the paper's 1/|G*| per scene, then the mean over the
            scenes) or ``budget`` (Dr. GRPO's constant: the sum over kept rollouts divided by the update's group
            budget, every present member of every rolled-out scene), so that a filter which keeps fewer
            rollouts does not also take larger steps on them.
    """

    gamma: float = 0.99
    a_max: float = 3.0
    eps: float = 1e-12
    zero_std_tol: float = 1e-6
    scale: grpo.AdvantageScale = "group"
    normaliser: Literal["kept", "budget"] = "kept"

    def problems(self) -> list[str]:
        problems = [f"advantage.{name}={value}: must be >= 0" for name, value in
                    (("eps", self.eps), ("zero_std_tol", self.zero_std_tol)) if value < 0]
        if not self.a_max > 0:
            problems.append(f"advantage.a_max={self.a_max}: must be > 0")
        if not 0 < self.gamma <= 1:
            problems.append(f"advantage.gamma={self.gamma}: must lie in (0, 1]")
        if self.scale not in grpo.ADVANTAGE_SCALES:
            problems.append(f"advantage.scale={self.scale!r}: choose one of {', '.join(grpo.ADVANTAGE_SCALES)}")
        if self.normaliser not in ("kept", "budget"):
            problems.append(f"advantage.normaliser={self.normaliser!r}: choose kept or budget")
        return problems


@dataclass(frozen=True)
class SelectionConfig:
    """Which of the batch's scenes an update learns from (ours; ``SceneSelection`` above, docs/grpo.md).

    Args:
        scenes: ``all`` (the paper's), ``mixed`` (DAPO's dynamic sampling: after the rollout, only groups whose
            kept rollouts include a failure and a safe one stay in G*) or ``greedy_failures`` (failure mining:
            before the group rollout, the current policy drives each window greedily once, and only the windows
            where it fails are rolled out as groups). Both draw from the DataModule's training windows only; make
            its ``batch_size`` the candidate windows per update.
        scenes_per_update: with ``mixed`` or ``greedy_failures``, at most this many selected scenes per update
            (the first ones in batch order; None: all). A mining batch with no greedy failure keeps its first
            ``scenes_per_update`` windows.
        mined_share: with ``greedy_failures`` and ``scenes_per_update``, the share of the update's scenes taken
            from the greedy failures (at most); the rest are the first other windows of the batch, whose groups
            keep teaching progress where the policy is already safe (1.0: failures only).
    """

    scenes: Literal["all", "mixed", "greedy_failures"] = "all"
    scenes_per_update: int | None = None
    mined_share: float = 1.0

    def problems(self) -> list[str]:
        problems = []
        if self.scenes not in SCENE_SELECTIONS:
            problems.append(f"selection.scenes={self.scenes!r}: choose {', '.join(SCENE_SELECTIONS)}")
        if not 0.0 <= self.mined_share <= 1.0:
            problems.append(f"selection.mined_share={self.mined_share}: must lie in [0, 1]")
        if self.scenes_per_update is not None and self.scenes_per_update < 1:
            problems.append(f"selection.scenes_per_update={self.scenes_per_update}: must be >= 1 (or null for all)")
        return problems

    def rule(self) -> SceneSelection:
        """The ``SceneSelection`` strategy these knobs name."""
        if self.scenes == "greedy_failures":
            return GreedyFailureMining(self.scenes_per_update, self.mined_share)
        return SCENE_SELECTIONS[self.scenes](self.scenes_per_update)


@dataclass(frozen=True)
class RegularisationConfig:
    """The regularisers of Eq. 4 / Eq. 13.

    Args:
        beta: KL weight (nuScenes 0.4, in-house 0.01).
        lam: entropy weight lambda (1e-3).
    """

    beta: float = 0.4
    lam: float = 1e-3

    def problems(self) -> list[str]:
        return [f"regularisation.{name}={value}: must be >= 0" for name, value in
                (("beta", self.beta), ("lam", self.lam)) if value < 0]


@dataclass(frozen=True)
class OptimisationConfig:
    """AdamW, its schedule and the RL gradient's clipping (App. F).

    Args:
        lr: AdamW base learning rate of the heads (1e-4).
        backbone_lr_scale: the rest learns at this fraction of ``lr`` (0.1).
        weight_decay: AdamW weight decay (0.01).
        lr_milestones: the base learning rate becomes ``lr_values[i]`` after ``lr_milestones[i]`` RL updates
            (paper 3e-5 after 50, 1e-5 after 100); the backbone keeps its ``backbone_lr_scale``.
        lr_values: see ``lr_milestones``.
        gradient_clip: gradient-norm clipping of the RL gradient (10.0; in-house 1.0); the revision gradient's
            (30.0), alpha and cadence are the ``HardSceneQueue``'s.
    """

    lr: float = 1e-4
    backbone_lr_scale: float = 0.1
    weight_decay: float = 0.01
    lr_milestones: list[int] = field(default_factory=lambda: [50, 100])
    lr_values: list[float] = field(default_factory=lambda: [3e-5, 1e-5])
    gradient_clip: float = 10.0

    def problems(self) -> list[str]:
        problems = [f"optimisation.{name}={value}: must be > 0" for name, value in
                    (("lr", self.lr), ("backbone_lr_scale", self.backbone_lr_scale),
                     ("gradient_clip", self.gradient_clip)) if not value > 0]
        if self.weight_decay < 0:
            problems.append(f"optimisation.weight_decay={self.weight_decay}: must be >= 0")
        milestones, values = list(self.lr_milestones), list(self.lr_values)
        if len(milestones) != len(values) or milestones != sorted(milestones) or any(v <= 0 for v in values):
            problems.append(f"optimisation.lr_milestones={milestones} and lr_values={values}: need equal lengths, "
                            "increasing milestones and positive values")
        return problems

    def multiplier(self, update: int) -> float:
        """Base-lr multiplier after ``update`` RL updates: ``lr_values[i] / lr`` past ``lr_milestones[i]``."""
        value = self.lr
        for milestone, lr in zip(self.lr_milestones, self.lr_values, strict=True):
            if update >= milestone:
                value = lr
        return value / self.lr


@dataclass(frozen=True)
class ValidationConfig:
    """The closed-loop validation (``roxdrive.evaluation.ClosedLoopEvaluator``).

    Args:
        episodes_per_scene: closed-loop validation episodes per validation scene, started ``episode_stride``
            frames apart from the DataModule's start frame (those whose horizon fits the scene); 1 (the default)
            is ``configs/eval.yaml``'s protocol, more gives a larger table from few scenes.
        episode_stride: see ``episodes_per_scene``.
        select: greedy ``argmax`` with one session per episode (the default, as ``configs/eval.yaml``), or
            ``sample`` at the group's temperature with ``group_size`` sessions per episode (the stochastic policy
            that RL optimises; every session counts in the table).
        group_size: sessions per episode with ``select: sample``.
    """

    episodes_per_scene: int = 1
    episode_stride: int = 48
    select: Literal["argmax", "sample"] = "argmax"
    group_size: int = 1

    def problems(self) -> list[str]:
        problems = [f"validation.{name}={value}: must be >= 1" for name, value in
                    (("episodes_per_scene", self.episodes_per_scene), ("episode_stride", self.episode_stride),
                     ("group_size", self.group_size)) if value < 1]
        if self.select not in ("argmax", "sample"):
            problems.append(f"validation.select={self.select!r}: choose argmax or sample")
        return problems


# ------------------------------------------------------------------------------------------ update
@dataclass
class UpdateResult:
    """Everything one RL update produced, for the per-update log (shapes: B scenes, G group members)."""

    batch: ClosedLoopBatch  #: the windows rolled out (after the scene selection's ``windows``)
    group: Group  #: the group's rollouts, absent members, state ids and trained steps
    keep: Tensor  #: [B, G] bool, the kept group G* (faithful, session not failed, present, selected)
    returns: Tensor  #: [B, G] float64, R_g
    advantages: grpo.GroupAdvantages  #: A_g and the group masks (Eq. 9)
    filtered: FilterResult | None  #: the AVFE filter's verdicts (None without the filter)
    is_hard: Tensor  #: [B] bool, scenes that met no safety-progress criterion
    terms: dict[str, Tensor]  #: the losses (``loss/*``) and the log-prob gap
    outcomes: grpo.GroupOutcomes  #: mixed / all-safe / all-failed kept groups, before scene selection
    is_greedy_failure: Tensor | None  #: [candidates] bool, the mined windows' greedy outcome (greedy_failures)

    @property
    def record(self) -> RolloutRecord:
        return self.group.record


def zero_through_parameters(module: nn.Module) -> Tensor:
    """An exact 0 connected to every trainable parameter (keeps DDP's gradient all-reduce in step)."""
    return sum(p.sum() for p in module.parameters() if p.requires_grad) * 0.0


class GRPOUpdate:
    """Algorithm 1, lines 5-19, for pi_theta = ``policy`` against the frozen ``reference`` (pi_ref) in
    ``world_model``: ``__call__(batch, avfe_filter, hard_queue)`` returns the ``UpdateResult`` whose
    ``terms["loss/total"]`` is the RL part of Eq. 4 (the stage adds alpha L_hard and steps the optimiser).
    ``timer`` sections: ``mining``, ``rollout`` (and the engine's), ``avfe``, ``policy``."""

    def __init__(self, policy: nn.Module, reference: nn.Module, world_model: WorldModel, scorer_config: ScorerConfig,
                 group: GroupConfig, advantage: AdvantageConfig, selection: SelectionConfig,
                 regularisation: RegularisationConfig, generator: torch.Generator, history_frames: int,
                 history_stride: int, timer: Timer | None = None):
        self.policy, self.reference, self.world_model = policy, reference, world_model
        self.scorer_config, self.group, self.advantage, self.regularisation = (scorer_config, group, advantage,
                                                                               regularisation)
        self.mode, self.selection = group.mode_strategy(), selection.rule()
        self.generator, self.timer = generator, timer
        self.history = dict(history_frames=history_frames, history_stride=history_stride)

    def __call__(self, batch: ClosedLoopBatch, avfe_filter: RolloutFilter | None = None,
                 hard_queue: grpo.HardSceneReplay | None = None) -> UpdateResult:
        g, a = self.group, self.advantage
        batch, mined = self.selection.windows(batch, self.policy, self.world_model, g.steps, self.scorer_config,
                                              timer=self.timer, **self.history)  # (ours) scene selection, before
        group = self.rollout(batch)                                            # lines 5-13: rollout, dense scoring
        record = group.record
        is_faithful, filtered = self.filter_rollouts(record, avfe_filter)     # line 14: AVFE filter (Algorithm 2)
        keep = is_faithful & ~record.is_session_failed & ~group.is_absent      # (B, G) the group G* of each scene
        outcomes = grpo.group_outcomes(record.is_failed, keep)
        keep = keep & self.selection.groups(outcomes)[:, None]                 # (ours) scene selection, after
        returns = grpo.discounted_returns(record.reward, record.is_valid, a.gamma)  # line 15: R_g (B, G)
        adv = grpo.group_advantages(returns, keep, a.a_max, a.eps, a.zero_std_tol, a.scale)  # line 15: Eq. 9
        is_hard = self.admit_hard_scenes(batch, group, hard_queue)             # lines 16-18: D_hard
        terms = self.losses(group, adv.advantage, keep)                        # line 19: Eqs. 10-11, 13
        return UpdateResult(batch, group, keep, returns, adv, filtered, is_hard, terms, outcomes, mined)

    @torch.no_grad()
    def rollout(self, batch: ClosedLoopBatch) -> Group:
        """The group of every scene of ``batch`` (the group mode), timed as ``rollout``."""
        g = self.group
        with section(self.timer, "rollout"):
            return self.mode(self.policy, self.world_model, batch.scenes, batch.start_frame.cpu(), g.steps,
                             self.scorer_config, g.temperature, self.generator, timer=self.timer, **self.history)

    def filter_rollouts(self, record: RolloutRecord,
                        avfe_filter: RolloutFilter | None) -> tuple[Tensor, FilterResult | None]:
        """``is_faithful [B, G]`` from the AVFE filter (all True without one) and its full result."""
        if avfe_filter is None:
            return torch.ones_like(record.is_session_failed), None
        with section(self.timer, "avfe"):
            result = avfe_filter.filter(record)
        return result.is_faithful, result

    def admit_hard_scenes(self, batch: ClosedLoopBatch, group: Group,
                          hard_queue: grpo.HardSceneReplay | None) -> Tensor:
        """``is_hard [B]``: no rollout that ran met the safety-progress criterion (raw outcomes: terminal events,
        progress relative to the log; ``roxdrive.grpo.is_hard_scene`` at the queue's ``min_progress_ratio``, or
        at its default without a queue), queued when the queue exists."""
        record = group.record
        ran = ~record.is_session_failed & ~group.is_absent  # (B, G)
        achieved, expert = grpo.rollout_progress(batch.scenes, record.executed, record.start_xyyaw, record.start_frame,
                                                 record.is_valid, self.scorer_config.e_max)
        if hard_queue is None:
            return grpo.is_hard_scene(record.is_failed, achieved, expert, ran)
        is_hard = grpo.is_hard_scene(record.is_failed, achieved, expert, ran, hard_queue.min_progress_ratio)
        hard_queue.admit(batch.scene_id, batch.start_frame.cpu(), is_hard)
        return is_hard

    def policy_logits(self, record: RolloutRecord, state_of: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Logits ``[N, K]`` of pi_theta (with gradients) and pi_ref at the stored observations of ``rows [N]``
        (flat B*G*L indices), each distinct state run once."""
        device = device_of(self.policy)
        ids, inverse = torch.unique(state_of.flatten()[rows], return_inverse=True)
        first = torch.zeros(len(ids), dtype=torch.long).scatter_(0, inverse, rows)  # a row per distinct state
        obs = observation_rows(record.observations(), first).to(device)
        with section(self.timer, "policy"):
            logits = self.policy(obs).logits / self.group.temperature  # (U, K)
            with torch.no_grad():
                ref_logits = self.reference(obs).logits / self.group.temperature
        inverse = inverse.to(device)
        return logits[inverse], ref_logits[inverse]

    def losses(self, group: Group, advantage: Tensor, keep: Tensor) -> dict[str, Tensor]:
        """L_cl-grpo (Eqs. 10-11), L_kl and L_ae (Eq. 13) over the kept group, and the RL total of Eq. 4.

        ``is_step_used [B, G, L]``: the trained steps (the group mode's) of kept rollouts, the only ones whose
        log-probabilities, KL and entropy reach the gradient; everything else contributes an exact zero.
        ``train/logprob_gap`` (mean) and ``train/logprob_gap_max`` compare the log-probability recorded at rollout
        time with the one recomputed here with gradients over those steps: 0 up to float noise for this on-policy
        update. A non-finite total (a NaN logit of a kept step) is an error, never a step of the optimiser.
        """
        record, device, r = group.record, device_of(self.policy), self.regularisation
        is_step_used = group.is_step_trained & keep[..., None]  # (B, G, L)
        rows = torch.nonzero(is_step_used.flatten()).flatten()
        shape = is_step_used.shape
        logp = torch.zeros(shape.numel(), device=device)
        kl, entropy = torch.zeros_like(logp), torch.zeros_like(logp)
        if len(rows):
            logits, ref_logits = self.policy_logits(record, group.state_of, rows)
            index = record.index.flatten()[rows].to(device)
            at = (rows.to(device),)
            logp = logp.index_put(at, grpo.selected_logprob(logits, index))
            kl = kl.index_put(at, grpo.categorical_kl(logits, ref_logits))
            entropy = entropy.index_put(at, grpo.categorical_entropy(logits))
        gap = (logp.detach()[rows.to(device)].cpu() - record.log_prob.flatten()[rows]).abs()  # (N,)
        is_step_used, keep, advantage = is_step_used.to(device), keep.to(device), advantage.to(device)
        slots = (~group.is_absent).sum(-1).to(device) if self.advantage.normaliser == "budget" else None  # (B,)
        l_grpo = grpo.cl_grpo_loss(advantage.float(), grpo.rollout_logprob(logp.view(shape), is_step_used), keep,
                                   slots)
        l_kl = grpo.regularization(kl.view(shape), is_step_used, keep, slots)
        l_ae = grpo.regularization(entropy.view(shape), is_step_used, keep, slots)
        total = grpo.total_loss(l_grpo, l_kl, l_ae, r.beta, r.lam)
        if not torch.isfinite(total):
            raise FloatingPointError(f"GRPO update: the RL loss is not finite (L_cl-grpo {l_grpo.item()}, L_kl "
                                     f"{l_kl.item()}, L_ae {l_ae.item()}): a kept rollout's logits are not finite; "
                                     "no optimiser step is taken")
        # + an exact zero through every parameter: DDP (find_unused_parameters=False) needs a gradient for all
        none = torch.tensor(float("nan"))
        return {"loss/cl_grpo": l_grpo, "loss/kl": l_kl, "loss/entropy": l_ae,
                "loss/total": total + zero_through_parameters(self.policy),
                "train/logprob_gap": gap.mean() if len(rows) else none,
                "train/logprob_gap_max": gap.max() if len(rows) else none}
