"""Scene-level closed-loop GRPO math (paper Sec. 4.3, Eqs. 9-11, 13, 4; groups with |G*| <= 1 skipped).

Shapes follow the project legend: B scenes, G sessions (rollouts) per scene, L decision steps, K candidates.
Masks: ``valid [B, G, L]`` marks the decision steps T_g a rollout took before its terminal event or the
horizon (the terminal step itself is valid: it earned c_fail); ``keep [B, G]`` marks the rollouts that enter
the kept group G* (the paper's calligraphic G: faithful by the AVFE, and not dropped because the world-model
session failed). Every function is pure torch and differentiable where a gradient is meant to flow
(log-probabilities, logits); returns and advantages are treated as constants.
"""

from __future__ import annotations

from typing import Any, Literal, NamedTuple, Protocol, get_args

import numpy as np
import torch
from torch import Tensor

from roxdrive.checks import check_mask, check_tensor
from roxdrive.scenes import Scene
from roxdrive.scoring import progress_score

AdvantageScale = Literal["group", "batch", "none"]
ADVANTAGE_SCALES: tuple[str, ...] = get_args(AdvantageScale)


def discounted_returns(rewards: Tensor, valid: Tensor, gamma: float = 0.99) -> Tensor:
    """Discounted return ``R_g = sum_{l in T_g} gamma^l r_{l,g}`` (Sec. 4.3).

    Args:
        rewards: ``[..., L]`` step rewards (Eq. 8; c_fail on the terminal step).
        valid: ``[..., L]`` bool, the steps T_g taken; rewards elsewhere are ignored (may be NaN).
        gamma: discount per decision step, in (0, 1] (paper 0.99).

    Returns:
        ``[...]`` returns, in reward units.
    """
    check_tensor(rewards, "rewards", min_dims=1)
    check_mask(valid, "valid", rewards.shape)
    if not 0.0 < gamma <= 1.0:
        raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
    discount = gamma ** torch.arange(rewards.shape[-1], dtype=rewards.dtype, device=rewards.device)  # (L,)
    return torch.where(valid, rewards * discount, torch.zeros_like(rewards)).sum(-1)


class GroupAdvantages(NamedTuple):
    """Output of :func:`group_advantages`."""

    advantage: Tensor  #: [B, G] A_g; 0 for dropped rollouts and for zero-std or skipped groups
    is_zero_std_group: Tensor  #: [B] bool, >= 2 kept rollouts whose returns are all equal (no signal)
    is_skipped_group: Tensor  #: [B] bool, at most one kept rollout (the scene is skipped)


def group_advantages(
    returns: Tensor, keep: Tensor, a_max: float = 3.0, eps: float = 1e-12, zero_std_tol: float = 1e-6,
    scale: AdvantageScale = "group",
) -> GroupAdvantages:
    """Scene-relative advantage ``A_g = clip((R_g - mu_R) / (sigma + eps), -A_max, A_max)`` (Eq. 9).

    ``mu_R`` runs over the kept group G* of each scene only. ``scale`` picks the divisor ``sigma``:

    * ``group`` (Eq. 9): the population std ``sigma_R`` of the scene's kept returns;
    * ``batch``: one population std of every kept return of the batch (about the batch mean), shared by all
      scenes (TRL's ``scale_rewards="batch"``), so a group whose returns differ by centimetres of progress
      gets advantages that small instead of being stretched to +-1 like a crash-versus-safe group;
    * ``none``: no division, the centred returns in reward units (Dr. GRPO; Plan-R1 divides by a constant).

    Two edge cases get zero advantages in every mode: a group whose kept returns are all equal
    (``sigma_R <= zero_std_tol``, so float round-off divided by eps cannot turn into +-A_max noise), and a group
    with ``|G*| <= 1`` (skipped: Sec. 4.3, a group of one has no baseline). Rollouts outside G* get 0 and may hold
    NaN; a non-finite return inside G* is a ``ValueError``.

    Args:
        returns: ``[B, G]`` discounted returns R_g.
        keep: ``[B, G]`` bool, membership of G*.
        a_max: clipping threshold A_max (paper 3.0), > 0, in every mode.
        eps: the epsilon of Eq. 9 (App. F: 1e-12), >= 0.
        zero_std_tol: a kept group with ``sigma_R`` at or below this (reward units) counts as all-equal.
        scale: ``group`` (the paper's), ``batch`` or ``none``.
    """
    check_tensor(returns, "returns", min_dims=2)
    if returns.dim() != 2:
        raise ValueError(f"returns must have shape [B, G], got {list(returns.shape)}")
    check_mask(keep, "keep", returns.shape)
    if not a_max > 0:
        raise ValueError(f"a_max must be > 0, got {a_max}")
    if eps < 0 or zero_std_tol < 0:
        raise ValueError(f"eps and zero_std_tol must be >= 0, got {eps}, {zero_std_tol}")
    if scale not in ADVANTAGE_SCALES:
        raise ValueError(f"scale={scale!r}: choose one of {', '.join(ADVANTAGE_SCALES)}")
    bad = keep & ~torch.isfinite(returns)  # (B, G) a kept return that is NaN or infinite
    if bad.any():
        raise ValueError(f"returns of kept rollouts must be finite; (scene, member) {torch.nonzero(bad).tolist()} are "
                         "not (a non-finite reward of a driven step): drop them from keep or fix the reward")
    count = keep.sum(-1)  # (B,)
    weight = keep.to(returns.dtype)  # (B, G)
    kept = torch.where(keep, returns, torch.zeros_like(returns))  # (B, G) dropped returns may be NaN
    mean = kept.sum(-1) / count.clamp(min=1)  # (B,)
    centred = torch.where(keep, returns - mean[:, None], torch.zeros_like(returns))  # (B, G)
    std = ((centred**2 * weight).sum(-1) / count.clamp(min=1)).sqrt()  # (B,) population std
    is_skipped_group = count <= 1
    is_zero_std_group = ~is_skipped_group & (std <= zero_std_tol)
    has_signal = keep & ~(is_skipped_group | is_zero_std_group)[:, None]  # (B, G)
    if scale == "group":
        divisor = std[:, None] + eps  # (B, 1)
    elif scale == "batch":
        batch_mean = kept.sum() / count.sum().clamp(min=1)
        batch_std = ((torch.where(keep, returns - batch_mean, 0.0) ** 2).sum() / count.sum().clamp(min=1)).sqrt()
        divisor = batch_std + eps  # ()
    else:
        divisor = torch.ones((), dtype=returns.dtype, device=returns.device)
    advantage = (centred / divisor).clamp(-a_max, a_max)
    advantage = torch.where(has_signal, advantage, torch.zeros_like(advantage))
    return GroupAdvantages(advantage, is_zero_std_group, is_skipped_group)


def selected_logprob(logits: Tensor, index: Tensor) -> Tensor:
    """``log pi(k | s) = log softmax(z)_k`` of the sampled candidate: ``[..., K], [...] long -> [...]`` (the
    log pi of Eq. 10)."""
    check_tensor(logits, "logits", min_dims=1)
    if index.dtype != torch.long or index.shape != logits.shape[:-1]:
        raise ValueError(f"index must be a long tensor of shape {list(logits.shape[:-1])}, got "
                         f"{index.dtype} {list(index.shape)}")
    if index.numel() and (index.min() < 0 or index.max() >= logits.shape[-1]):
        raise ValueError(f"index must lie in [0, K={logits.shape[-1]}), got [{index.min()}, {index.max()}]")
    return torch.log_softmax(logits, dim=-1).gather(-1, index.unsqueeze(-1)).squeeze(-1)


def masked_step_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean over the valid steps ``(1/|T_g|) sum_{l in T_g} v_l``: ``[..., L] -> [...]``; 0 where none is
    valid (the 1/|T_g| average of Eqs. 10 and 13)."""
    check_tensor(values, "values", min_dims=1)
    check_mask(valid, "valid", values.shape)
    total = torch.where(valid, values, torch.zeros_like(values)).sum(-1)
    return total / valid.sum(-1).clamp(min=1).to(values.dtype)


def rollout_logprob(logp_steps: Tensor, valid: Tensor) -> Tensor:
    """Rollout log-probability ``l_g = (1/|T_g|) sum_{l in T_g} log pi(k_{l,g} | s_{l,g})`` (Eq. 10).

    ``logp_steps [..., L]`` log-probs of the sampled candidates, ``valid [..., L]`` bool -> ``[...]``
    (0 for a rollout without a valid step; such a rollout is never kept).
    """
    return masked_step_mean(logp_steps, valid)


def group_mean(values: Tensor, keep: Tensor, slots: Tensor | None = None) -> Tensor:
    """``E_xi[(1/|G*|) sum_{g in G*} v_g]`` (the average of Eqs. 11 and 13): mean over each scene's kept
    rollouts, then over the scenes with
    ``|G*| >= 2`` (the skipped ones contribute nothing). ``values [B, G]``, ``keep [B, G]`` -> scalar; an exact
    (differentiable) zero when every scene is skipped.

    With ``slots [B]`` (each scene's group budget, e.g. its G present members) the sum over the kept rollouts of
    the non-skipped scenes is divided by the constant ``sum_b slots_b`` instead (Dr. GRPO's constant normaliser):
    a filter that keeps fewer rollouts then takes no larger steps on them.
    """
    check_tensor(values, "values", min_dims=2)
    check_mask(keep, "keep", values.shape)
    count = keep.sum(-1)  # (B,)
    is_used = count >= 2  # (B,)
    kept_sum = torch.where(keep, values, torch.zeros_like(values)).sum(-1)  # (B,)
    if slots is not None:
        if slots.shape != count.shape or bool((slots < count).any()):
            raise ValueError(f"slots {list(slots.shape)} must give each of the {len(count)} scenes at least its "
                             "kept rollouts")
        return torch.where(is_used, kept_sum, torch.zeros_like(kept_sum)).sum() / slots.sum().clamp(min=1)
    per_scene = kept_sum / count.clamp(min=1)  # (B,)
    if not is_used.any():
        return per_scene.sum() * 0.0
    return per_scene[is_used].mean()


def cl_grpo_loss(advantage: Tensor, mean_logp: Tensor, keep: Tensor, slots: Tensor | None = None) -> Tensor:
    """Closed-loop GRPO loss ``L = -(1/|G*|) sum_{g in G*} A_g l_g(theta)`` per scene (Eq. 11),
    averaged over the scenes that are not skipped (``|G*| >= 2``); with ``slots`` the constant normaliser of
    ``group_mean``.

    Args:
        advantage: ``[B, G]`` A_g (constants; detached here).
        mean_logp: ``[B, G]`` l_g(theta) from :func:`rollout_logprob`, carrying the policy's gradient.
        keep: ``[B, G]`` bool membership of G*.
        slots: ``[B]`` each scene's group budget (None: Eq. 11's 1/|G*|).
    """
    check_tensor(advantage, "advantage", min_dims=2)
    if advantage.shape != mean_logp.shape:
        raise ValueError(f"advantage {list(advantage.shape)} and mean_logp {list(mean_logp.shape)} must match")
    return -group_mean(advantage.detach() * mean_logp, keep, slots)


def categorical_kl(logits_p: Tensor, logits_q: Tensor) -> Tensor:
    """Exact ``KL(p || q) = sum_k p_k (log p_k - log q_k)`` of two categoricals given by logits (Eq. 13, p =
    pi_theta, q = pi_ref): ``[..., K] x 2 -> [...]`` nats, >= 0.
    """
    check_tensor(logits_p, "logits_p", min_dims=1)
    if logits_p.shape != logits_q.shape:
        raise ValueError(f"logits_p {list(logits_p.shape)} and logits_q {list(logits_q.shape)} must match")
    log_p, log_q = torch.log_softmax(logits_p, -1), torch.log_softmax(logits_q, -1)
    return (log_p.exp() * (log_p - log_q)).sum(-1)


def categorical_entropy(logits: Tensor) -> Tensor:
    """Exact entropy ``Ent(p) = -sum_k p_k log p_k`` of a categorical given by logits (Eq. 13):
    ``[..., K] -> [...]`` nats, in [0, log K].
    """
    check_tensor(logits, "logits", min_dims=1)
    log_p = torch.log_softmax(logits, -1)
    return -(log_p.exp() * log_p).sum(-1)


def regularization(per_step: Tensor, valid: Tensor, keep: Tensor, slots: Tensor | None = None) -> Tensor:
    """Step-then-rollout average of Eq. 13: ``(1/|G*|) sum_{g in G*} (1/|T_g|) sum_{l in T_g} v``
    per scene, then the mean over non-skipped scenes (with ``slots``: ``group_mean``'s constant normaliser).
    ``per_step [B, G, L]`` (KL or entropy of each state), ``valid [B, G, L]``, ``keep [B, G]`` -> scalar. L_kl's
    ``E_{l,g}`` uses the same average as L_ae.
    """
    return group_mean(masked_step_mean(per_step, valid), keep, slots)


def total_loss(cl_grpo: Tensor, kl: Tensor, entropy: Tensor, beta: float = 0.4, lam: float = 1e-3) -> Tensor:
    """RL part of the objective ``L_cl-grpo + beta L_kl - lambda L_ae`` (Eq. 4; paper beta 0.4 on
    nuScenes, 0.01 in-house, lambda 1e-3). The ``alpha L_hard`` term joins in the optimizer step with its own
    gradient clipping (30 vs 10, App. F; ``GRPOModule.update``).
    """
    if beta < 0 or lam < 0:
        raise ValueError(f"beta and lam must be >= 0, got {beta}, {lam}")
    return cl_grpo + beta * kl - lam * entropy


# ------------------------------------------------------------------------------- hard-scene revision
def rollout_progress(scenes: list[Scene], executed: Tensor, start_xyyaw: Tensor, start_frame: Tensor, valid: Tensor,
                     e_max: float = 10.0) -> tuple[Tensor, Tensor]:
    """Raw progress of every rollout and of the logged expert over the same frames (safety-progress criterion).

    Per valid step, the rollout's raw ``q_prog`` is ``scoring.progress_score`` of its executed chunk (the
    ungated Sec. 4.3 term: projected displacement toward the logged ego position at the chunk's end, over
    ``e_max``), and the expert's is the same score of the log's own motion from the step's scene frame.

    Args:
        scenes: the B logged scenes.
        executed: ``[B, G, L, chunk, 3]`` global executed poses (``RolloutRecord.executed``).
        start_xyyaw: ``[B, G, L, 3]`` global pose each step started from; start_frame ``[B, G, L]`` its frame.
        valid: ``[B, G, L]`` bool, the steps driven.
        e_max: metres of progress that score 1 (the scorer's ``e_max``, paper 10 m).

    Returns:
        ``(achieved, expert)``, each ``[B, G]`` float64: the sums over the valid steps.
    """
    B, G, L, chunk = executed.shape[:4]
    if len(scenes) != B or start_xyyaw.shape != (B, G, L, 3) or start_frame.shape != (B, G, L) \
            or valid.shape != (B, G, L):
        raise ValueError(f"rollout_progress: {len(scenes)} scenes, executed {list(executed.shape)}, start_xyyaw "
                         f"{list(start_xyyaw.shape)}, start_frame {list(start_frame.shape)}, valid "
                         f"{list(valid.shape)} do not describe the same [B, G, L] rollouts")
    achieved = torch.zeros(B, G, dtype=torch.float64)
    expert = torch.zeros(B, G, dtype=torch.float64)
    for b, scene in enumerate(scenes):
        log_xy = scene.ego_xyyaw()[:, :2]
        last = scene.num_frames - 1
        frame = start_frame[b].clamp(0, last).numpy()  # (G, L)
        end_xy = log_xy[np.minimum(frame + chunk, last)]  # (G, L, 2) the scorer's expert endpoint
        final = torch.nan_to_num(executed[b, :, :, -1, :2].double()).numpy()  # (G, L, 2)
        start = torch.nan_to_num(start_xyyaw[b, ..., :2].double()).numpy()
        mask = valid[b].numpy()
        achieved[b] = torch.from_numpy(np.where(mask, progress_score(final, start, end_xy, e_max), 0.0).sum(-1))
        expert[b] = torch.from_numpy(np.where(mask, progress_score(end_xy, log_xy[frame], end_xy, e_max), 0.0).sum(-1))
    return achieved, expert


def is_hard_scene(is_terminal: Tensor, achieved: Tensor, expert: Tensor, ran: Tensor,
                  min_progress_ratio: float = 0.5) -> Tensor:
    """Admission rule: no rollout that ran meets the safety-progress criterion (Algorithm 1 lines 16-18; the
    criterion's decisions are documented in ``roxdrive.callbacks.hard_scene_queue``).

    Args:
        is_terminal: ``[B, G]`` bool, the rollout hit a terminal event (raw collision or boundary contact).
        achieved: ``[B, G]`` the rollout's raw progress, expert: ``[B, G]`` the log's over the same frames
            (``rollout_progress``).
        ran: ``[B, G]`` bool, the rollouts that ran (world-model session not failed, not a duplicate leaf).
        min_progress_ratio: the share of the expert's progress a successful rollout needs.

    Returns:
        ``[B]`` bool, the scenes to queue.
    """
    if not (is_terminal.shape == achieved.shape == expert.shape == ran.shape) or is_terminal.dim() != 2:
        raise ValueError(f"is_terminal, achieved, expert and ran must share a [B, G] shape, got "
                         f"{list(is_terminal.shape)}, {list(achieved.shape)}, {list(expert.shape)}, {list(ran.shape)}")
    is_success = ran & ~is_terminal & (achieved >= min_progress_ratio * expert)  # (B, G)
    return ran.any(-1) & ~is_success.any(-1)


def rank_entries(queues: list[list], rank: int, world_size: int) -> list:
    """The saved queue entries rank ``rank`` of ``world_size`` resumes with: ``queues[rank]`` when the run had as
    many ranks, else every saved entry (rank-major order) dealt out round-robin."""
    if len(queues) == world_size:
        return list(queues[rank])
    return [entry for queue in queues for entry in queue][rank::world_size]


def revision_frames(start_frame: int, num_frames: int, decision_frames: int, before: int, future_frames: int,
                    max_steps: int) -> list[int]:
    """Logged decision frames revised for one hard scene (Eq. 12): ``start + l * decision_frames`` for
    ``l < max_steps`` with ``before`` history frames and ``future_frames`` expert frames inside the scene."""
    frames = [start_frame + step * decision_frames for step in range(max_steps)]
    return [t for t in frames if t - before >= 0 and t + future_frames <= num_frames - 1]


class RevisionData(Protocol):
    """What hard-scene revision (Eq. 12) asks of the DataModule (``roxdrive.datamodules.DrivingDataModule`` implements it):
    the stored training scenes by id and the imitation samples of their logged states."""

    history_frames: int  #: frames the planner observes ...
    history_stride: int  #: ... this many frames apart
    future_frames: int  #: expert frames an imitation sample holds

    def stored_scene_frames(self, scene_id: str) -> int | None:
        """The number of frames of the stored training scene ``scene_id`` (None: no such scene)."""
        ...

    def revision_samples(self, states: list[tuple[str, int]]) -> Any:
        """One ``ImitationBatch`` of the logged states ``(scene_id, frame)`` of stored training scenes (None for
        no state)."""
        ...


class HardSceneReplay(Protocol):
    """What the GRPO stage asks of its hard-scene queue D_hard (Algorithm 1 lines 16-19;
    ``roxdrive.callbacks.HardSceneQueue``)."""

    alpha: float  #: weight of L_hard (Eq. 4)
    gradient_clip: float  #: gradient-norm clipping of the revision gradient
    min_progress_ratio: float  #: the safety-progress criterion's share of the expert's progress

    def __len__(self) -> int: ...

    def admit(self, scene_id: list[str], start_frame: Tensor, is_hard: Tensor) -> int:
        """Queue the scenes flagged ``is_hard [B]``; how many entered."""
        ...

    def is_due(self, update: int) -> bool:
        """Whether update ``update`` (1-based) revises."""
        ...

    def pop_batch(self, datamodule: RevisionData, decision_frames: int) -> Any:
        """Empty the queue into one ``ImitationBatch`` of logged states (None when there is nothing)."""
        ...


class GroupOutcomes(NamedTuple):
    """Output of :func:`group_outcomes`: which kept groups can teach safety (Sec. 4.3 diagnostics)."""

    is_mixed_group: Tensor  #: [B] bool, the kept group has a failed and a safe rollout
    is_all_safe_group: Tensor  #: [B] bool, >= 1 kept rollout and none failed
    is_all_failed_group: Tensor  #: [B] bool, >= 1 kept rollout and all failed


def group_outcomes(is_failed: Tensor, keep: Tensor) -> GroupOutcomes:
    """Failure mix of each scene's kept group G*: ``is_failed [B, G]`` (a terminal event), ``keep [B, G]``.

    Only a mixed group carries a safety signal in Eq. 9: in an all-safe group the advantages rank progress and
    comfort, in an all-failed one how late the failure came. A group with no kept rollout is none of the three.
    """
    check_mask(is_failed, "is_failed", is_failed.shape)
    check_mask(keep, "keep", is_failed.shape)
    failed, safe = (is_failed & keep).any(-1), (~is_failed & keep).any(-1)  # (B,)
    return GroupOutcomes(failed & safe, safe & ~failed, failed & ~safe)


def advantage_share(advantage: Tensor, is_group: Tensor) -> Tensor:
    """Share of the batch's total ``|A|`` (``advantage [B, G]``) carried by the groups ``is_group [B]``; 0 for a
    batch whose advantages are all zero."""
    check_tensor(advantage, "advantage", min_dims=2)
    check_mask(is_group, "is_group", advantage.shape[:1])
    magnitude = advantage.abs().sum(-1)  # (B,)
    total = magnitude.sum()
    return torch.where(total > 0, (magnitude * is_group).sum() / total.clamp(min=torch.finfo(total.dtype).tiny),
                       torch.zeros_like(total))


def first_selected(is_selected: Tensor, limit: int | None) -> Tensor:
    """The first ``limit`` True entries of ``is_selected [B]`` in order (all of them when ``limit`` is None):
    the cap of ``scenes_per_update`` on the scenes a selection keeps. Returns ``[B]`` bool."""
    check_mask(is_selected, "is_selected", is_selected.shape[:1])
    if limit is None:
        return is_selected.clone()
    return is_selected & (torch.cumsum(is_selected.long(), 0) <= limit)
