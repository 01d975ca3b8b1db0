"""The GRPO stage's per-update diagnostics (docs/grpo.md "What the log shows"): returns, advantages, masks,
losses, KL, entropy, the rollout-vs-recomputed log-prob gap, the group statistics, the AVFE filter's verdicts and
the timings, as one dict of scalars per update. Lightning-free: the stage hands the dict to ``log_dict``."""

from __future__ import annotations

import torch
from torch import Tensor

from roxdrive import grpo
from roxdrive.grpo_update import UpdateResult
from roxdrive.rollout import RolloutRecord
from roxdrive.scoring import REWARD_TERMS
from roxdrive.timing import Timer


def fraction(flag: Tensor, mask: Tensor) -> Tensor:
    """Share of ``flag`` among the entries in ``mask`` (NaN when the mask is empty)."""
    count = mask.sum()
    return (flag & mask).sum() / count if count > 0 else torch.tensor(float("nan"))


#: every revision key at every update (NaN, 0 samples between revisions): a logger would otherwise repeat the last
#: revision's values until the next one
NO_REVISION = {"revision/loss": float("nan"), "revision/classification": float("nan"),
               "revision/regression": float("nan"), "revision/grad_norm": float("nan"), "revision/samples": 0.0}


def update_statistics(result: UpdateResult, a_max: float, quality_term: str, queue_size: int,
                      updates: int) -> dict[str, Tensor]:
    """``train/*`` of one update: ``a_max`` (the advantage clipping, for ``train/advantage_clipped``), the
    scorer's ``quality_term`` (which registered reward terms are logged: ``scoring.REWARD_TERMS``), the queue's
    size and the update count."""
    record, returns, adv, keep, filtered = (result.record, result.returns, result.advantages, result.keep,
                                            result.filtered)
    present = ~result.group.is_absent  # (B, G) distinct group members
    judged = present & ~record.is_session_failed  # (B, G) sessions the filter saw
    driven = record.is_terminal & record.is_valid  # (B, G, L) the terminal step of each failed session
    kept_adv = adv.advantage[keep]
    none = torch.tensor(float("nan"))
    stats = {
        "train/return_mean": returns[present].mean(), "train/return_std": returns[present].std(correction=0),
        "train/return_kept_mean": returns[keep].mean() if keep.any() else none,
        "train/advantage_mean": kept_adv.mean() if len(kept_adv) else none,
        "train/advantage_std": kept_adv.std(correction=0) if len(kept_adv) else none,
        "train/advantage_abs": kept_adv.abs().mean() if len(kept_adv) else none,
        "train/advantage_clipped": (kept_adv.abs() >= a_max).float().mean() if len(kept_adv) else none,
        "train/kept_fraction": fraction(keep, present),
        "train/session_failed_fraction": fraction(record.is_session_failed, present),
        "train/terminal_rate": fraction(record.is_failed, present),
        "train/collision_rate": fraction((record.is_collision & driven).any(-1), present),
        "train/lane_violation_rate": fraction((record.is_lane_violation & driven).any(-1), present),
        "train/zero_std_group_fraction": adv.is_zero_std_group.float().mean(),
        "train/skipped_group_fraction": adv.is_skipped_group.float().mean(),
        "train/group_members": present.sum(-1).float().mean(),
        "train/hard_scene_fraction": result.is_hard.float().mean(),
        "train/queue_size": torch.tensor(float(queue_size)),
        "train/updates": torch.tensor(float(updates)),
        "train/reward_step_mean": record.reward[record.is_valid].mean(),
        **reward_term_statistics(record, quality_term),
        **{k: torch.tensor(v) for k, v in NO_REVISION.items()},
        **result.terms,
    }
    outcomes = result.outcomes  # group statistics before scene selection: how much of a batch can teach safety
    stats |= {"train/mixed_group_fraction": outcomes.is_mixed_group.float().mean(),
              "train/all_safe_group_fraction": outcomes.is_all_safe_group.float().mean(),
              "train/all_failed_group_fraction": outcomes.is_all_failed_group.float().mean(),
              "train/all_safe_advantage_share": grpo.advantage_share(adv.advantage, outcomes.is_all_safe_group),
              "train/mixed_advantage_share": grpo.advantage_share(adv.advantage, outcomes.is_mixed_group)}
    if result.is_greedy_failure is not None:
        stats["train/greedy_failure_fraction"] = result.is_greedy_failure.float().mean()
    if result.group.branch_step is not None:  # induced mode: how far the policy drove before the group branched
        stats["train/branch_step_mean"] = result.group.branch_step.float().mean()
        stats["train/induced_fraction"] = (result.group.branch_step > 0).float().mean()
    if filtered is not None:
        eligible = judged & filtered.is_eligible
        truth = record.is_faithful  # the world model's own error draw (all True when it reports none)
        stats |= {"train/faithful_fraction": fraction(filtered.is_faithful, judged),
                  "train/avfe_eligible_fraction": fraction(filtered.is_eligible, judged),
                  "train/avfe_rejected_fraction": fraction(~filtered.is_faithful, eligible),
                  "train/avfe_caught_unfaithful": fraction(~filtered.is_faithful, eligible & ~truth),
                  "train/avfe_rejected_faithful": fraction(~filtered.is_faithful, eligible & truth)}
    else:
        stats["train/faithful_fraction"] = torch.tensor(1.0)
    return stats


def reward_term_statistics(record: RolloutRecord, quality_term: str) -> dict[str, Tensor]:
    """``train/<name>``: each logged reward term of the registry (``scoring.REWARD_TERMS``) over the driven
    steps, reduced as the registry says (``mean``, or ``nanmean`` for a term that is NaN off its domain)."""
    stats = {}
    for name, term in REWARD_TERMS.items():
        if term.logged is not None and term.logged_with in (None, quality_term):
            values = record.terms[name][record.is_valid]
            stats[f"train/{name}"] = values.mean() if term.logged == "mean" else values.nanmean()
    return stats


def timing_statistics(timer: Timer, result: UpdateResult) -> dict[str, Tensor]:
    """``time/*`` of one update, popped from ``timer`` (rollout = world_model + rollout_policy + the rest, scoring
    and glue), and the run's ``rollouts`` and ``session_chunks`` counters."""
    t = timer.seconds
    t["rollout_scoring_and_glue"] = t["rollout"] - t["world_model"] - t["rollout_policy"]
    seconds = timer.pop()
    sessions = int((~result.group.is_absent).sum())
    timer.count("rollouts", sessions)
    timer.count("session_chunks", int(result.record.is_valid.sum()))  # valid steps: the chunks driven
    stats = {f"time/{k}": torch.tensor(v) for k, v in seconds.items()}
    stats["time/rollouts_per_s"] = torch.tensor(sessions / max(seconds.get("update", 0.0), 1e-9))
    return stats
