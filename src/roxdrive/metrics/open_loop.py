"""Open-loop planning metrics: L2 at 1 / 2 / 3 s, ADE / FDE (mean and median), collision rate at 1 / 2 s
(paper Table "nuScenes open-loop (2 s, collision)" and App. Table "open-loop ADE / FDE").

Every trajectory is ``(x, y, yaw)`` in the ego frame of the current frame (x forward, y left; m, rad) at the
data rate: point i is at ``(i + 1) / frame_rate`` s, so the point at t seconds is index
``round(t * frame_rate) - 1`` (11, 23, 35 at 12 Hz).

Variants (public code disagrees; both are offered, ``mode`` picks one):

* ``per_step`` (default): L2 at t is the (x, y) distance at the point at t, and the collision rate at t is the
  fraction of samples whose ego box overlaps an agent at that point (UniAD's planning metric).
* ``average``: both are averaged over every point up to and including t (the ST-P3 / VAD convention; they
  average 2 Hz points, here every point at the data rate is averaged).

Collision geometry: the ego is an oriented 4.084 m x 1.85 m box whose centre is 0.5 m ahead of the trajectory
point along its heading (the oriented variant; some public code uses axis-aligned boxes). The heading at
point i is the direction of motion from point i-1 (the origin for i = 0) when that step moves at least
``min_displacement`` m (0.2 m); a slower step uses the trajectory's own yaw channel at point i. Agents are their
logged oriented boxes ``(x, y, yaw, length, width)``; a box touching another counts as a collision (shapely
``intersects``, boundaries included). Points where the expert trajectory's own box (same rule) touches an agent
are masked: they never count as a collision of the plan, and the sample stays in the denominator.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import numpy as np
import shapely
import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import dim_zero_cat

from roxdrive.scoring import box_polygons

#: the ego box of the open-loop collision metric (m): nuScenes ego length, width, and centre ahead of the point.
EGO_LENGTH, EGO_WIDTH, EGO_SHIFT = 4.084, 1.85, 0.5


def seconds_to_index(seconds: float, frame_rate: float) -> int:
    """Index of the point at ``seconds`` in a trajectory whose point i is at ``(i + 1) / frame_rate`` s."""
    index = math.floor(seconds * frame_rate + 0.5) - 1
    if index < 0:
        raise ValueError(f"horizon {seconds} s is shorter than one frame at {frame_rate} Hz")
    return index


def displacement(plan: Tensor, expert: Tensor) -> Tensor:
    """(x, y) distance (m) per point: ``[..., n, 3] x [..., n, 3] -> [..., n]``, ego frame."""
    if plan.shape != expert.shape or plan.dim() < 2 or plan.shape[-1] != 3:
        raise ValueError(f"plan {tuple(plan.shape)} and expert {tuple(expert.shape)} must both be [..., n, 3]")
    return torch.linalg.vector_norm(plan[..., :2] - expert[..., :2], dim=-1)


def at_horizons(per_point: Tensor, indices: Sequence[int], mode: Literal["per_step", "average"]) -> Tensor:
    """Values ``[..., n]`` read at point ``indices`` (per_step) or averaged over points 0..index (average).

    Returns ``[..., len(indices)]``.
    """
    if mode not in ("per_step", "average"):
        raise ValueError(f"mode={mode!r}: choose 'per_step' or 'average'")
    if max(indices) >= per_point.shape[-1]:
        raise ValueError(f"horizon index {max(indices)} is beyond the trajectory's {per_point.shape[-1]} points")
    per_point = per_point.to(torch.float64)
    if mode == "per_step":
        return per_point[..., list(indices)]
    running = per_point.cumsum(-1) / torch.arange(1, per_point.shape[-1] + 1, dtype=per_point.dtype,
                                                  device=per_point.device)
    return running[..., list(indices)]


def motion_heading(trajectory: Tensor, min_displacement: float = 0.2) -> Tensor:
    """Heading (rad) per point: direction of the step from the previous point (the origin before point 0),
    or the trajectory's yaw channel where that step is shorter than ``min_displacement`` m.

    ``[..., n, 3] -> [..., n]``, ego frame.
    """
    xy = trajectory[..., :2]
    previous = torch.cat([torch.zeros_like(xy[..., :1, :]), xy[..., :-1, :]], dim=-2)  # (..., n, 2)
    step = xy - previous
    moving = torch.linalg.vector_norm(step, dim=-1) >= min_displacement
    return torch.where(moving, torch.atan2(step[..., 1], step[..., 0]), trajectory[..., 2])


def box_collisions(trajectory: Tensor, agents: Tensor, agents_valid: Tensor, ego_length: float = EGO_LENGTH,
                   ego_width: float = EGO_WIDTH, ego_shift: float = EGO_SHIFT,
                   min_displacement: float = 0.2) -> Tensor:
    """Whether the oriented ego box at each point touches a valid agent box (touching counts).

    Args:
        trajectory: ``[B, n, 3]`` ego plan (x, y, yaw), ego frame; headings by ``motion_heading``.
        agents: ``[B, A, n, 5]`` agent boxes (x, y, yaw, length, width) at the same points, same frame.
        agents_valid: ``[B, A, n]`` bool; invalid (padded) agents are ignored.
        ego_length, ego_width: ego box size (m); ego_shift: box centre ahead of the point (m).

    Returns:
        ``[B, n]`` bool on ``trajectory``'s device.
    """
    b, n = trajectory.shape[:2]
    if agents.dim() != 4 or agents.shape[0] != b or agents.shape[2] != n or agents.shape[3] != 5:
        raise ValueError(f"agents must have shape [B={b}, A, n={n}, 5], got {tuple(agents.shape)}")
    if tuple(agents_valid.shape) != tuple(agents.shape[:3]):
        raise ValueError(f"agents_valid must have shape {list(agents.shape[:3])}, got {tuple(agents_valid.shape)}")
    pose = torch.stack([trajectory[..., 0], trajectory[..., 1], motion_heading(trajectory, min_displacement)], -1)
    ego = box_polygons(pose.detach().cpu().double().numpy(), ego_length, ego_width, shift=ego_shift)  # (B, n)
    b_idx, a_idx, t_idx = np.nonzero(agents_valid.detach().cpu().numpy())
    hit = np.zeros((b, n), dtype=bool)
    if len(b_idx):
        box = agents.detach().cpu().double().numpy()[b_idx, a_idx, t_idx]  # (P, 5)
        others = box_polygons(box[:, :3], box[:, 3], box[:, 4])
        touching = shapely.intersects(ego[b_idx, t_idx], others)  # (P,)
        hit[b_idx[touching], t_idx[touching]] = True
    return torch.from_numpy(hit).to(trajectory.device)


class OpenLoopMetrics(Metric):
    """L2 at horizons, ADE / FDE mean and median, and the masked open-loop collision rate (module docstring).

    ``update(plan [B, n, 3], expert [B, n, 3], agents [B, A, n, 5], agents_valid [B, A, n])``; ``compute()``
    returns ``l2_{t}s`` per L2 horizon, ``ade``, ``fde``, ``ade_median``, ``fde_median`` (midpoint-interpolated
    median over samples) and ``collision_rate_{t}s`` per collision horizon (a fraction in [0, 1]).

    Args:
        frame_rate: Hz of the trajectory points (12 in the paper).
        l2_horizons_s: L2 horizons (s); collision_horizons_s: collision horizons (s).
        mode: ``per_step`` (value at the horizon's point) or ``average`` (mean over points up to it).
        ego_length, ego_width, ego_shift: the ego box (m), centred ``ego_shift`` ahead along the heading.
        min_displacement: steps shorter than this (m) take the heading from the yaw channel.
    """

    full_state_update = False

    def __init__(self, frame_rate: float = 12.0, l2_horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
                 collision_horizons_s: Sequence[float] = (1.0, 2.0), mode: Literal["per_step", "average"] = "per_step",
                 ego_length: float = EGO_LENGTH, ego_width: float = EGO_WIDTH, ego_shift: float = EGO_SHIFT,
                 min_displacement: float = 0.2, **kwargs):
        super().__init__(**kwargs)
        if mode not in ("per_step", "average"):
            raise ValueError(f"mode={mode!r}: choose 'per_step' or 'average'")
        if not frame_rate > 0 or not l2_horizons_s or not collision_horizons_s:
            raise ValueError("frame_rate must be > 0 and l2_horizons_s / collision_horizons_s non-empty")
        self.mode, self.frame_rate = mode, frame_rate
        self.l2_horizons_s, self.collision_horizons_s = tuple(l2_horizons_s), tuple(collision_horizons_s)
        self.l2_index = [seconds_to_index(t, frame_rate) for t in self.l2_horizons_s]
        self.collision_index = [seconds_to_index(t, frame_rate) for t in self.collision_horizons_s]
        self.ego_length, self.ego_width, self.ego_shift = ego_length, ego_width, ego_shift
        self.min_displacement = min_displacement
        self.add_state("l2_sum", torch.zeros(len(self.l2_index), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("collision_sum", torch.zeros(len(self.collision_index), dtype=torch.float64),
                       dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("ade_values", [], dist_reduce_fx="cat")
        self.add_state("fde_values", [], dist_reduce_fx="cat")

    def update(self, plan: Tensor, expert: Tensor, agents: Tensor, agents_valid: Tensor) -> None:
        dist = displacement(plan, expert)  # (B, n)
        self.l2_sum += at_horizons(dist, self.l2_index, self.mode).sum(0)
        self.ade_values.append(dist.mean(-1).double())
        self.fde_values.append(dist[:, -1].double())
        last = max(self.collision_index) + 1
        if last > plan.shape[1]:
            raise ValueError(f"collision horizon {max(self.collision_horizons_s)} s needs {last} points, "
                             f"the plan has {plan.shape[1]}")
        box = dict(ego_length=self.ego_length, ego_width=self.ego_width, ego_shift=self.ego_shift,
                   min_displacement=self.min_displacement)
        window = (slice(None), slice(None), slice(0, last))
        plan_hits = box_collisions(plan[:, :last], agents[window], agents_valid[window], **box)  # (B, last)
        expert_hits = box_collisions(expert[:, :last], agents[window], agents_valid[window], **box)
        is_counted = plan_hits & ~expert_hits  # masked where the expert itself collides
        self.collision_sum += at_horizons(is_counted.double(), self.collision_index, self.mode).sum(0)
        self.count += plan.shape[0]

    def compute(self) -> dict[str, Tensor]:
        count = self.count.clamp(min=1)
        ade, fde = dim_zero_cat(self.ade_values), dim_zero_cat(self.fde_values)  # (N,), (N,)
        out = {f"l2_{t:g}s": v / count for t, v in zip(self.l2_horizons_s, self.l2_sum, strict=True)}
        out.update(ade=ade.mean(), fde=fde.mean(), ade_median=ade.quantile(0.5), fde_median=fde.quantile(0.5))
        out.update({f"collision_rate_{t:g}s": v / count
                    for t, v in zip(self.collision_horizons_s, self.collision_sum, strict=True)})
        return {k: v.float() for k, v in out.items()}
