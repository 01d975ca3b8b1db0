"""Imitation losses over a trajectory vocabulary (paper Eq. 12, L_hard; the same form
is the open-loop pre-training loss, App. F).

All trajectories are ``(x, y, yaw)`` in the ego frame (x forward, y left; metres, radians).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from roxdrive.checks import check_tensor
from roxdrive.geometry import wrap_angle


def average_displacement(candidates: Tensor, expert: Tensor) -> Tensor:
    """Mean over the n points of the (x, y) Euclidean distance (m) between each candidate and the expert (the
    anchor matching of Eq. 12).

    ``candidates [..., K, n, 3]`` and ``expert [..., n, 3]`` (leading dims broadcast, e.g. anchors
    ``[K, n, 3]`` against experts ``[B, n, 3]``); returns ``[..., K]``. Yaw is ignored.
    """
    check_tensor(candidates, "candidates", (3,), min_dims=3)
    check_tensor(expert, "expert", (3,), min_dims=2)
    if candidates.shape[-2] != expert.shape[-2]:
        raise ValueError(f"candidates have {candidates.shape[-2]} points but expert has {expert.shape[-2]}")
    diff = candidates[..., :2] - expert[..., None, :, :2]  # (..., K, n, 2)
    return torch.linalg.vector_norm(diff, dim=-1).mean(-1)


def expert_matched_index(candidates: Tensor, expert: Tensor) -> Tensor:
    """Index k^GT of the candidate nearest to the expert by average displacement (paper Eq. 12).

    ``candidates [..., K, n, 3]`` (vocabulary anchors ``[K, n, 3]`` or per-sample ``[B, K, n, 3]``),
    ``expert [..., n, 3]``; returns ``[...]`` long (the broadcast leading dims). Ties go to the lowest index.
    """
    return average_displacement(candidates, expert).argmin(dim=-1)


def trajectory_l1(trajectory: Tensor, expert: Tensor) -> Tensor:
    """``||a - a_GT||_1`` summed over the n points and the 3 coordinates: ``[..., n, 3] -> [...]`` (the L1
    term of Eq. 12).

    The yaw difference is wrapped to [-pi, pi) first, so headings either side of +-pi are close.
    """
    check_tensor(trajectory, "trajectory", (3,), min_dims=2)
    check_tensor(expert, "expert", (3,), min_dims=2)
    diff = trajectory - expert  # (..., n, 3)
    diff = torch.cat([diff[..., :2], wrap_angle(diff[..., 2:])], dim=-1)
    return diff.abs().sum(dim=(-2, -1))


def imitation_loss(logits: Tensor, trajectories: Tensor, expert: Tensor, anchors: Tensor | None = None,
                   classification_weight: float = 1.0,
                   regression_weight: float = 1.0) -> tuple[Tensor, dict[str, Tensor]]:
    """Cross-entropy to the expert-matched candidate plus L1 of its refined trajectory (Eq. 12).

    ``L = mean_b [ -z_b^{k*} + logsumexp_k z_b^k + ||a_b^{k*} - a_b^GT||_1 ]`` with ``k*`` from
    ``expert_matched_index``. The match uses the fixed vocabulary ``anchors`` when given (the target class
    of a sample never moves while the offset head learns, so cross-entropy chases a stable label; it is
    also the anchor the paper's "expert-matched trajectory index" names), else the detached refined
    ``trajectories`` (for planners without a fixed vocabulary).

    Args:
        logits: ``[B, K]`` anchor-selection scores z.
        trajectories: ``[B, K, n, 3]`` refined candidates a^k (anchor + offset), ego frame.
        expert: ``[B, n, 3]`` expert future a^GT, ego frame.
        anchors: ``[K, n, 3]`` or ``[B, K, n, 3]`` vocabulary used for the match, or None.
        classification_weight: weight of the cross-entropy term (1 in the paper).
        regression_weight: weight of the L1 term (1 in the paper).

    Returns:
        ``(loss, parts)``: the scalar loss and detached ``parts`` ``classification``, ``regression`` (both
        batch means before weighting) and ``matched_index [B]``. The L1 is summed over the n points and
        the 3 coordinates (the paper's ``||.||_1``) and averaged over the batch, like the cross-entropy.
    """
    check_tensor(trajectories, "trajectories", (3,), min_dims=4)
    check_tensor(expert, "expert", (3,), min_dims=3)
    b, k = trajectories.shape[:2]
    if logits.shape != (b, k):
        raise ValueError(f"logits must have shape [B, K] = [{b}, {k}] to match trajectories, got {tuple(logits.shape)}")
    if expert.shape[0] != b:
        raise ValueError(f"expert has {expert.shape[0]} rows but trajectories have B = {b}")
    if anchors is not None and anchors.shape[-3] != k:
        raise ValueError(f"anchors have K = {anchors.shape[-3]} but trajectories have K = {k}")
    reference = trajectories.detach() if anchors is None else anchors
    matched = expert_matched_index(reference, expert)  # (B,)
    classification = F.cross_entropy(logits, matched)
    chosen = trajectories[torch.arange(b, device=trajectories.device), matched]  # (B, n, 3)
    regression = trajectory_l1(chosen, expert).mean()
    loss = classification_weight * classification + regression_weight * regression
    parts = {"classification": classification.detach(), "regression": regression.detach(), "matched_index": matched}
    return loss, parts
