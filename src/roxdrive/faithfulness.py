"""Action-vision faithfulness score of a world-model rollout (paper Eq. sr, appendix "Analysis of
Geometry-Aware Auxiliary Supervision", and appendix "More Implementation Details").

The AVFE's estimated ego trajectory is compared with the commanded (conditioning) trajectory at T
matched timestamps (default T = 48, 4 s at 12 Hz). Both are planar ``(x, y, yaw)`` poses in the same frame
(metres, rad), usually the ego frame at the rollout start, and hold the T FUTURE poses; the pose the
trajectories start from is ``origin`` (default zeros = the ego-frame start). Travel distance is measured
on the commanded trajectory from ``origin``:

    L_t = sum_{i=1..t} |c_i - c_{i-1}|  (c_0 = origin),   L_bar = (1/T) sum_{t=1..T} L_t.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor

from roxdrive.geometry import wrap_angle


class FaithfulnessTerms(NamedTuple):
    """Terms of Eq. sr, each ``[...]``: raw errors, the travel lengths and the score."""

    ade: Tensor  #: mean displacement error (m)
    fde: Tensor  #: final displacement error (m)
    yaw_error: Tensor  #: mean |wrap(yaw_est - yaw_cmd)| (rad)
    mean_length: Tensor  #: L_bar of the commanded trajectory (m)
    final_length: Tensor  #: L_T of the commanded trajectory (m)
    score: Tensor  #: S = max of the three normalised errors (dimensionless)


def _check_traj(traj: Tensor, name: str) -> None:
    if not isinstance(traj, Tensor) or not traj.is_floating_point():
        raise ValueError(f"{name} must be a floating-point torch.Tensor")
    if traj.dim() < 2 or traj.shape[-1] != 3 or traj.shape[-2] < 1:
        raise ValueError(f"{name} must have shape [..., T, 3] with T >= 1, got {tuple(traj.shape)}")
    if not torch.isfinite(traj).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def _origin(origin: Tensor | None, traj: Tensor) -> Tensor:
    """``origin [..., 3]`` as ``[..., 1, 3]`` (zeros when None), validated."""
    if origin is None:
        return torch.zeros_like(traj[..., :1, :])
    if not isinstance(origin, Tensor) or origin.shape[-1:] != (3,):
        raise ValueError(f"origin must be a tensor of shape [..., 3], got {getattr(origin, 'shape', origin)}")
    if not torch.isfinite(origin).all():
        raise ValueError("origin contains NaN or infinite values")
    return origin.to(traj.dtype).unsqueeze(-2)


def _steps(traj: Tensor, origin: Tensor | None) -> tuple[Tensor, Tensor]:
    """Per-step planar displacement ``[..., T, 2]`` and wrapped yaw change ``[..., T]``, starting at origin."""
    prev = torch.cat([_origin(origin, traj).expand(*traj.shape[:-2], 1, 3), traj[..., :-1, :]], dim=-2)
    return traj[..., :2] - prev[..., :2], wrap_angle(traj[..., 2] - prev[..., 2])


def faithfulness_terms(
    estimated: Tensor,
    commanded: Tensor,
    origin: Tensor | None = None,
    ade_coef: float = 0.10,
    fde_coef: float = 0.15,
    yaw_scale_deg: float = 10.0,
    min_length: float = 1.0,
) -> FaithfulnessTerms:
    """All terms of the normalised discrepancy score S (Eq. sr).

    ``S = max(ADE / (ade_coef max(L_bar, min_length)), FDE / (fde_coef max(L_T, min_length)),
    e_yaw / yaw_scale_deg)``; defaults are the paper's (0.10, 0.15, 10 deg, 1 m).

    Args:
        estimated: ``[..., T, 3]`` AVFE-estimated future poses (x, y, yaw).
        commanded: ``[..., T, 3]`` commanded future poses, same frame and timestamps.
        origin: ``[..., 3]`` start pose of the commanded trajectory (c_0); zeros when None.

    Raises:
        ValueError: mismatched shapes, or NaN / infinite inputs.
    """
    _check_traj(estimated, "estimated")
    _check_traj(commanded, "commanded")
    if estimated.shape != commanded.shape:
        raise ValueError(
            f"estimated {tuple(estimated.shape)} and commanded {tuple(commanded.shape)} must match"
        )
    displacement = torch.linalg.vector_norm(estimated[..., :2] - commanded[..., :2], dim=-1)  # (..., T)
    ade, fde = displacement.mean(-1), displacement[..., -1]
    yaw_error = wrap_angle(estimated[..., 2] - commanded[..., 2]).abs().mean(-1)
    step, _ = _steps(commanded, origin)
    length = torch.cumsum(torch.linalg.vector_norm(step, dim=-1), dim=-1)  # (..., T) L_t
    mean_length, final_length = length.mean(-1), length[..., -1]
    score = torch.maximum(
        torch.maximum(
            ade / (ade_coef * mean_length.clamp(min=min_length)),
            fde / (fde_coef * final_length.clamp(min=min_length)),
        ),
        yaw_error / math.radians(yaw_scale_deg),
    )
    return FaithfulnessTerms(ade, fde, yaw_error, mean_length, final_length, score)


def faithfulness_score(estimated: Tensor, commanded: Tensor, origin: Tensor | None = None) -> Tensor:
    """Normalised discrepancy score S_g of Eq. sr, ``[..., T, 3] x 2 -> [...]``; see :func:`faithfulness_terms`."""
    return faithfulness_terms(estimated, commanded, origin).score


def is_faithful(score: Tensor, eta: float = 0.75) -> Tensor:
    """Rollout retention mask ``S_g <= eta`` (paper: eta = 0.75), bool ``[...]``."""
    return score <= eta


def low_speed_mask(
    traj: Tensor, frame_rate: float = 12.0, min_speed: float = 0.6, origin: Tensor | None = None
) -> Tensor:
    """Steps whose speed ``|p_t - p_{t-1}| * frame_rate <= min_speed`` (m/s), bool ``[..., T]``; ``p_0 = origin``."""
    _check_traj(traj, "traj")
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be > 0, got {frame_rate}")
    step, _ = _steps(traj, origin)
    return torch.linalg.vector_norm(step, dim=-1) * frame_rate <= min_speed


def suppress_low_speed(
    traj: Tensor, frame_rate: float = 12.0, min_speed: float = 0.6, origin: Tensor | None = None
) -> Tensor:
    """Zero the motion of low-speed steps (appendix "More Implementation Details": speeds at or below
    0.6 m/s are set to zero to suppress low-speed jitter).

    At every step flagged by :func:`low_speed_mask` the step's displacement and yaw change are set to zero,
    so the pose holds the previous output pose; the remaining steps keep their own displacement and yaw
    change, re-accumulated from ``origin`` (later poses therefore shift by the removed jitter).

    Args:
        traj: ``[..., T, 3]`` future poses (x, y, yaw), m / rad, at ``frame_rate`` Hz.
        origin: ``[..., 3]`` pose before the first step; zeros (ego-frame start) when None.

    Returns:
        ``[..., T, 3]`` suppressed trajectory, yaw wrapped to [-pi, pi).
    """
    moving = ~low_speed_mask(traj, frame_rate, min_speed, origin)  # (..., T)
    step, dyaw = _steps(traj, origin)
    start = _origin(origin, traj).expand(*traj.shape[:-2], 1, 3)
    xy = start[..., :2] + torch.cumsum(step * moving.unsqueeze(-1), dim=-2)
    yaw = wrap_angle(start[..., 2] + torch.cumsum(dyaw * moving, dim=-1))
    return torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)
