"""Action-vision faithfulness score of a world-model rollout (paper Eq. 22, App. D, and App. F).

The AVFE's estimated ego trajectory is compared with the commanded (conditioning) trajectory at T
matched timestamps (default T = 48, 4 s at 12 Hz). Both are planar ``(x, y, yaw)`` poses in the same frame
(metres, rad), usually the ego frame at the rollout start, and hold the T FUTURE poses; the pose the
trajectories start from is ``origin`` (default zeros = the ego-frame start). Travel distance is measured
on the commanded trajectory from ``origin``:

    L_t = sum_{i=1..t} |c_i - c_{i-1}|  (c_0 = origin),   L_bar = (1/T) sum_{t=1..T} L_t.

Algorithm 2 (the AVFE filter) is ``faithful_mask`` on videos and ``judge_record`` on a rollout record.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, Protocol

import torch
from torch import Tensor

from roxdrive.checks import check_tensor
from roxdrive.geometry import wrap_angle

if TYPE_CHECKING:
    from roxdrive.rollout import RolloutRecord


class FaithfulnessTerms(NamedTuple):
    """Terms of Eq. 22, each ``[...]``: raw errors, the travel lengths and the score."""

    ade: Tensor  #: mean displacement error (m)
    fde: Tensor  #: final displacement error (m)
    yaw_error: Tensor  #: mean |wrap(yaw_est - yaw_cmd)| (rad)
    mean_length: Tensor  #: L_bar of the commanded trajectory (m)
    final_length: Tensor  #: L_T of the commanded trajectory (m)
    score: Tensor  #: S = max of the three normalised errors (dimensionless)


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
    """All terms of the normalised discrepancy score S (Eq. 22).

    ``S = max(ADE / (ade_coef max(L_bar, min_length)), FDE / (fde_coef max(L_T, min_length)),
    e_yaw / yaw_scale_deg)``; defaults are the paper's (0.10, 0.15, 10 deg, 1 m).

    Args:
        estimated: ``[..., T, 3]`` AVFE-estimated future poses (x, y, yaw).
        commanded: ``[..., T, 3]`` commanded future poses, same frame and timestamps.
        origin: ``[..., 3]`` start pose of the commanded trajectory (c_0); zeros when None.

    Raises:
        ValueError: mismatched shapes, or NaN / infinite inputs.
    """
    check_tensor(estimated, "estimated", (3,), min_dims=2, min_len=1, finite=True)
    check_tensor(commanded, "commanded", (3,), min_dims=2, min_len=1, finite=True)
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
    """Normalised discrepancy score S_g of Eq. 22, ``[..., T, 3] x 2 -> [...]``; see
    :func:`faithfulness_terms`."""
    return faithfulness_terms(estimated, commanded, origin).score


def is_faithful(score: Tensor, eta: float = 0.75) -> Tensor:
    """Rollout retention mask ``S_g <= eta`` (paper: eta = 0.75), bool ``[...]`` (Eq. 22 threshold, Algorithm
    2)."""
    return score <= eta


def low_speed_mask(
    traj: Tensor, frame_rate: float = 12.0, min_speed: float = 0.6, origin: Tensor | None = None
) -> Tensor:
    """Steps whose speed ``|p_t - p_{t-1}| * frame_rate <= min_speed`` (m/s), bool ``[..., T]``; ``p_0 =
    origin`` (App. F low-speed suppression)."""
    check_tensor(traj, "traj", (3,), min_dims=2, min_len=1, finite=True)
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be > 0, got {frame_rate}")
    step, _ = _steps(traj, origin)
    return torch.linalg.vector_norm(step, dim=-1) * frame_rate <= min_speed


def suppress_low_speed(
    traj: Tensor, frame_rate: float = 12.0, min_speed: float = 0.6, origin: Tensor | None = None
) -> Tensor:
    """Zero the motion of low-speed steps (App. F: speeds at or below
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


# ------------------------------------------------------------------------------- the rollout filter
#: estimate_trajectory(clips, steps=..., generator=...) -> [N, T_max, 3] (``AVFE.estimate_trajectory``): N clips
#: [1 + T_n, 3, H, W] of different lengths, the ego poses of frames 1..T_n in each clip's first frame's frame,
#: padding past T_n
Estimator = Callable[..., Tensor]


class FilterResult(NamedTuple):
    """Per-rollout verdicts, each ``[B, G]``."""

    is_faithful: Tensor  #: bool: kept by the filter (ineligible, or eligible with S_g <= eta)
    is_eligible: Tensor  #: bool: AVFE-eligible (``avfe_eligible``)
    score: Tensor  #: float: S_g of Eq. 22; NaN where not eligible


def avfe_eligible(consumed_generated: Tensor, commanded: Tensor, frames_executed: Tensor, frame_rate: float = 12.0,
                  min_speed: float = 0.6) -> Tensor:
    """AVFE eligibility of S rollouts (App. F).

    Args:
        consumed_generated: ``[S]`` bool, the policy consumed a generated frame.
        commanded: ``[S, T, 3]`` commanded poses (x, y m; yaw rad) of the executed frames, in the ego frame of
            the rollout start (the start pose is the origin); rows past ``frames_executed`` are ignored.
        frames_executed: ``[S]`` long, frames each rollout executed (<= T).
        frame_rate: Hz of the poses; min_speed: m/s the speed must stay above (paper 0.6).

    Returns:
        ``[S]`` bool; a rollout that executed no frame is not eligible.
    """
    if commanded.dim() != 3 or commanded.shape[-1] != 3:
        raise ValueError(f"commanded must have shape [S, T, 3], got {list(commanded.shape)}")
    S, T = commanded.shape[:2]
    if consumed_generated.shape != (S,) or frames_executed.shape != (S,):
        raise ValueError(f"consumed_generated and frames_executed must have shape [{S}], got "
                         f"{list(consumed_generated.shape)}, {list(frames_executed.shape)}")
    if T == 0:
        return torch.zeros(S, dtype=torch.bool)
    is_executed = torch.arange(T) < frames_executed[:, None]  # (S, T)
    safe = torch.where(is_executed[..., None], commanded, torch.zeros_like(commanded))  # NaN rows -> 0
    is_slow = low_speed_mask(safe.double(), frame_rate, min_speed) & is_executed  # (S, T)
    return consumed_generated & (frames_executed > 0) & ~is_slow.any(-1)


def judged_frames(frames_executed: Tensor, is_terminal: Tensor, terminal_index: Tensor, chunk_frames: int) -> Tensor:
    """Generated frames ``[B, G]`` the AVFE judges: all executed ones, or for a terminal rollout those up to and
    including its first terminal point (Sec. 4.3 (dense safety-aware scoring): a terminal rollout "is stopped
    immediately").

    Args:
        frames_executed: ``[B, G]`` long, generated frames after the start frame.
        is_terminal: ``[B, G, L]`` bool, the valid terminal steps; terminal_index ``[B, G, L]`` long, the first
            terminal point (0-based) of each step's chunk.
        chunk_frames: frames per decision step.
    """
    has_terminal = is_terminal.any(-1)  # (B, G)
    step = is_terminal.int().argmax(-1)  # (B, G) the first terminal step
    point = terminal_index.gather(-1, step.unsqueeze(-1)).squeeze(-1)  # (B, G)
    through_terminal = step * chunk_frames + point + 1
    return torch.where(has_terminal, torch.minimum(frames_executed, through_terminal), frames_executed)


@torch.no_grad()
def faithful_mask(estimator: Estimator, video: Tensor, commanded: Tensor, frames_executed: Tensor,
                  consumed_generated: Tensor, is_session_failed: Tensor, eta: float = 0.75, min_speed: float = 0.6,
                  frame_rate: float = 12.0, sampler_steps: int = 10, generator: torch.Generator | None = None,
                  device: torch.device | str = "cpu") -> FilterResult:
    """Faithful mask of B x G rollouts (Algorithm 2): eligible rollouts are kept iff S_g <= ``eta`` (Eq. 22),
    ineligible ones (``avfe_eligible``) are kept, failed sessions are neither judged nor eligible.

    Args:
        estimator: ``AVFE.estimate_trajectory`` (or a stand-in), run on ``device`` with ``sampler_steps`` Euler
            steps and ``generator``.
        video: ``[B, G, 1 + T, 3, H, W]`` front frames: the start frame, then every generated frame.
        commanded: ``[B, G, T, 3]`` commanded poses in the ego frame of the rollout start (NaN after a stop).
        frames_executed: ``[B, G]`` long, frames each rollout executed (``judged_frames``).
        consumed_generated: ``[B, G]`` bool, the policy consumed a generated frame.
        is_session_failed: ``[B, G]`` bool, the world model failed (not sent to the AVFE, not eligible).

    Every eligible rollout goes to the estimator in ONE call, as the clip of its first ``1 + frames_executed``
    frames; its estimate is compared with the commanded poses (``faithfulness_score``) over its own length.
    """
    B, G = frames_executed.shape
    flat = lambda x: x.reshape(B * G, *x.shape[2:]).cpu()  # noqa: E731  (B, G, ...) -> (S, ...)
    commanded, executed = flat(commanded), flat(frames_executed)
    is_eligible = avfe_eligible(flat(consumed_generated), commanded, executed, frame_rate, min_speed)
    is_eligible &= ~flat(is_session_failed)
    score = torch.full((B * G,), float("nan"), dtype=torch.float64)
    index = torch.nonzero(is_eligible).flatten()  # (N,) the eligible rollouts
    if len(index):
        lengths = executed[index]  # (N,)
        videos = video.reshape(B * G, *video.shape[2:])  # (S, 1 + T, 3, H, W)
        clips = [videos[s, : t + 1].to(device) for s, t in zip(index.tolist(), lengths.tolist(), strict=True)]
        estimated = estimator(clips, steps=sampler_steps, generator=generator).double().cpu()  # (N, T_max, 3)
        for t in torch.unique(lengths).tolist():  # S_g over each rollout's own frames
            rows = torch.nonzero(lengths == t).flatten()
            score[index[rows]] = faithfulness_score(estimated[rows, :t], commanded[index[rows], :t].double())
    is_faithful = ~is_eligible | (score <= eta)
    view = lambda x: x.view(B, G)  # noqa: E731  (S,) -> (B, G)
    return FilterResult(view(is_faithful), view(is_eligible), view(score))


class RolloutFilter(Protocol):
    """What the GRPO stage asks of its rollout filter (Algorithm 1 line 14; ``roxdrive.callbacks.AVFEFilter``)."""

    def filter(self, record: RolloutRecord) -> FilterResult:
        """Faithful mask ``[B, G]`` of a rollout record."""
        ...


def judge_record(estimator: Estimator, record: RolloutRecord, eta: float = 0.75, min_speed: float = 0.6,
                 frame_rate: float = 12.0, sampler_steps: int = 10, generator: torch.Generator | None = None,
                 device: torch.device | str = "cpu") -> FilterResult:
    """Algorithm 2 on a rollout record: the faithful mask ``[B, G]``, each rollout judged on its front video up to
    its first terminal point (``faithfulness.judged_frames``: the rest of a terminal chunk shows the ego driving
    through what it hit, which no world model renders faithfully)."""
    if record.video.shape[2] != record.video_valid.shape[2]:
        raise ValueError(f"the rollout's front video has {record.video.shape[2]} frames, its rollout "
                         f"{record.video_valid.shape[2]}: the world model kept no front video (observed_history), "
                         "and the AVFE filter reads it")
    frames = judged_frames(record.video_valid.sum(-1) - 1, record.is_terminal & record.is_valid,
                           record.terminal_index, record.chunk_frames)
    return faithful_mask(estimator, record.video, record.commanded_from_start(), frames, record.consumed_generated,
                         record.is_session_failed, eta, min_speed, frame_rate, sampler_steps, generator, device)
