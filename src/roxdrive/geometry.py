"""Rigid-body geometry for ego trajectories and AVFE action tokens (pure, batched, differentiable torch).

Conventions used by every function here:

* Poses are 4x4 homogeneous SE(3) matrices ``T = [[R, t], [0, 1]]`` mapping points of the child frame
  into the parent frame (``x_parent = R x_child + t``); points are column vectors.
* Planar poses are ``(x, y, yaw)`` in metres and radians; yaw is counter-clockwise from +x about +z and
  every returned yaw is wrapped to [-pi, pi).
* 6D rotations (Zhou et al., CVPR 2019) use the COLUMN convention: the 6D vector is the first two
  columns of ``R`` stacked, ``[r11, r21, r31, r12, r22, r32]``; decoding is Gram-Schmidt on them.
* Action tokens (paper Sec. 4.2) are 9 numbers per adjacent frame
  pair ``(k-1, k)``: ``[t_rel (3), rot6d(R_rel) (6)]`` with ``t_rel = R_{k-1}^T (p_k - p_{k-1})`` and
  ``R_rel = R_{k-1}^T R_k``, i.e. ``T_{k-1}^{-1} T_k`` expressed in the previous ego frame.

All functions accept any leading batch dims ``...`` and work in float32 and float64.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from roxdrive.checks import check_tensor

#: Gram-Schmidt normalisation floor (paper App. F: epsilon = 1e-12).
ROT6D_EPS = 1e-12


def wrap_angle(angle: Tensor | np.ndarray | float) -> Tensor | np.ndarray:
    """Wrap angles (rad) to [-pi, pi); shape preserved, gradient 1 almost everywhere. A tensor stays a tensor
    (its
    dtype and device); anything else is wrapped as a float64 NumPy array (the scene tools' convention)."""
    if isinstance(angle, Tensor):
        wrapped = torch.remainder(angle + math.pi, 2.0 * math.pi) - math.pi
        return torch.where(wrapped >= math.pi, wrapped - 2.0 * math.pi, wrapped)
    wrapped = np.remainder(np.asarray(angle, dtype=np.float64) + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped >= np.pi, wrapped - 2.0 * np.pi, wrapped)


def yaw_to_matrix(yaw: Tensor) -> Tensor:
    """Rotation about +z by ``yaw`` (rad, counter-clockwise): ``[...] -> [..., 3, 3]``."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    rows = (c, -s, zero, s, c, zero, zero, zero, one)
    return torch.stack(rows, dim=-1).reshape(*yaw.shape, 3, 3)


def matrix_to_yaw(rotation: Tensor) -> Tensor:
    """Yaw (rad, [-pi, pi)) of a rotation ``[..., 3, 3]`` (or ``[..., 2, 2]``): ``atan2(R_21, R_11)``.

    For a non-planar rotation this is the heading of the rotated x axis projected on the x-y plane
    (the z-y-x Euler yaw).
    """
    if rotation.dim() < 2 or rotation.shape[-1] != rotation.shape[-2] or rotation.shape[-1] not in (2, 3):
        raise ValueError(f"rotation must have shape [..., 3, 3] or [..., 2, 2], got {tuple(rotation.shape)}")
    return wrap_angle(torch.atan2(rotation[..., 1, 0], rotation[..., 0, 0]))


def _assemble(rotation: Tensor, translation: Tensor) -> Tensor:
    """Homogeneous ``[..., 4, 4]`` from ``rotation [..., 3, 3]`` and ``translation [..., 3]``."""
    top = torch.cat([rotation, translation.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def se2_to_se3(x: Tensor, y: Tensor, yaw: Tensor) -> Tensor:
    """Planar pose (x, y in m; yaw in rad) to an SE(3) matrix with z = 0, roll = pitch = 0.

    ``x, y, yaw`` broadcast together to ``[...]``; returns ``[..., 4, 4]``.
    """
    x, y, yaw = torch.broadcast_tensors(x, y, yaw)
    return _assemble(yaw_to_matrix(yaw), torch.stack([x, y, torch.zeros_like(x)], dim=-1))


def xyyaw_to_se3(xyyaw: Tensor) -> Tensor:
    """``[..., 3]`` planar poses (x, y, yaw) to ``[..., 4, 4]`` SE(3) matrices (z = 0, flat)."""
    check_tensor(xyyaw, "xyyaw", (3,))
    return se2_to_se3(xyyaw[..., 0], xyyaw[..., 1], xyyaw[..., 2])


def se3_to_xyyaw(pose: Tensor) -> Tensor:
    """``[..., 4, 4]`` SE(3) matrices to ``[..., 3]`` planar (x, y, yaw); z, roll and pitch are dropped."""
    check_tensor(pose, "pose", (4, 4))
    return torch.stack([pose[..., 0, 3], pose[..., 1, 3], matrix_to_yaw(pose[..., :3, :3])], dim=-1)


def se3_inverse(pose: Tensor) -> Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]``: ``[[R^T, -R^T t], [0, 1]]``."""
    check_tensor(pose, "pose", (4, 4))
    rot_t = pose[..., :3, :3].transpose(-1, -2)
    return _assemble(rot_t, -(rot_t @ pose[..., :3, 3:4]).squeeze(-1))


def transform_points(pose: Tensor, points: Tensor) -> Tensor:
    """Apply ``pose [..., 4, 4]`` to ``points [..., P, 3]``: ``R p + t``, batch dims broadcast."""
    check_tensor(pose, "pose", (4, 4))
    check_tensor(points, "points", (3,), min_dims=2)
    return points @ pose[..., :3, :3].transpose(-1, -2) + pose[..., None, :3, 3]


def global_to_ego_xyyaw(traj: Tensor, ego: Tensor) -> Tensor:
    """Express planar global poses in the frame of an ego pose.

    Args:
        traj: ``[..., n, 3]`` global (x, y, yaw), metres / rad.
        ego: ``[..., 3]`` global ego pose (x, y, yaw) defining the target ego frame.

    Returns:
        ``[..., n, 3]`` the same poses in the ego frame (x forward, y left), yaw wrapped.
    """
    check_tensor(traj, "traj", (3,), min_dims=2)
    check_tensor(ego, "ego", (3,))
    ego = ego.unsqueeze(-2)  # (..., 1, 3)
    c, s = torch.cos(ego[..., 2]), torch.sin(ego[..., 2])
    dx, dy = traj[..., 0] - ego[..., 0], traj[..., 1] - ego[..., 1]
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(traj[..., 2] - ego[..., 2])], dim=-1)


def ego_to_global_xyyaw(traj: Tensor, ego: Tensor) -> Tensor:
    """Inverse of :func:`global_to_ego_xyyaw`: ego-frame ``[..., n, 3]`` poses to the global frame."""
    check_tensor(traj, "traj", (3,), min_dims=2)
    check_tensor(ego, "ego", (3,))
    ego = ego.unsqueeze(-2)  # (..., 1, 3)
    c, s = torch.cos(ego[..., 2]), torch.sin(ego[..., 2])
    x, y = traj[..., 0], traj[..., 1]
    return torch.stack(
        [ego[..., 0] + c * x - s * y, ego[..., 1] + s * x + c * y, wrap_angle(traj[..., 2] + ego[..., 2])],
        dim=-1,
    )


def rot6d_to_matrix(rot6d: Tensor, eps: float = ROT6D_EPS) -> Tensor:
    """6D rotation ``[..., 6]`` (column convention, see module doc) to ``[..., 3, 3]`` via Gram-Schmidt.

    ``b1 = a1/|a1|``, ``b2 = normalise(a2 - (b1.a2) b1)``, ``b3 = b1 x b2``; ``R = [b1 b2 b3]`` (columns).
    Norms are floored at ``eps`` (a zero column gives a zero, not a NaN).
    """
    check_tensor(rot6d, "rot6d", (6,))
    a1, a2 = rot6d[..., :3], rot6d[..., 3:]
    b1 = F.normalize(a1, dim=-1, eps=eps)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1, eps=eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(rotation: Tensor) -> Tensor:
    """Rotation ``[..., 3, 3]`` to its 6D vector ``[..., 6] = [r11, r21, r31, r12, r22, r32]``."""
    check_tensor(rotation, "rotation", (3, 3))
    return torch.cat([rotation[..., :, 0], rotation[..., :, 1]], dim=-1)


def poses_to_tokens(poses: Tensor) -> Tensor:
    """Relative-motion action tokens between adjacent poses (paper Sec. 4.2, "3D translation + 6D rotation").

    Args:
        poses: ``[..., T, 4, 4]`` ego-to-global SE(3) poses, ``T >= 2``.

    Returns:
        ``[..., T-1, 9]`` tokens ``[R_{k-1}^T (p_k - p_{k-1}), rot6d(R_{k-1}^T R_k)]`` (previous ego frame, m).
    """
    check_tensor(poses, "poses", (4, 4), min_dims=3)
    if poses.shape[-3] < 2:
        raise ValueError(f"poses must hold at least 2 poses along dim -3, got shape {tuple(poses.shape)}")
    rot_prev_t = poses[..., :-1, :3, :3].transpose(-1, -2)  # (..., T-1, 3, 3)
    step = (poses[..., 1:, :3, 3] - poses[..., :-1, :3, 3]).unsqueeze(-1)  # (..., T-1, 3, 1)
    t_rel = (rot_prev_t @ step).squeeze(-1)
    r_rel = rot_prev_t @ poses[..., 1:, :3, :3]
    return torch.cat([t_rel, matrix_to_rot6d(r_rel)], dim=-1)


def tokens_to_poses(tokens: Tensor, initial: Tensor | None = None) -> Tensor:
    """Compose action tokens into absolute poses: ``T_k = T_{k-1} [[R_rel, t_rel], [0, 1]]`` (Phi_h of Sec.
    4.2, composed inside Eq. 7).

    Args:
        tokens: ``[..., L, 9]`` action tokens (see :func:`poses_to_tokens`), ``L >= 1``.
        initial: ``[..., 4, 4]`` pose of the first frame (broadcast with the token batch dims);
            identity when ``None`` (poses are then relative to the first frame).

    Returns:
        ``[..., L+1, 4, 4]`` poses, the first one being ``initial``.
    """
    check_tensor(tokens, "tokens", (9,), min_dims=2, min_len=1)
    relative = _assemble(rot6d_to_matrix(tokens[..., 3:]), tokens[..., :3])  # (..., L, 4, 4)
    if initial is None:
        initial = torch.eye(4, dtype=tokens.dtype, device=tokens.device)
    check_tensor(initial, "initial", (4, 4))
    batch = torch.broadcast_shapes(initial.shape[:-2], tokens.shape[:-2])
    relative = relative.expand(*batch, *relative.shape[-3:])
    current = initial.expand(*batch, 4, 4)
    poses = [current]
    for step in range(relative.shape[-3]):
        current = current @ relative[..., step, :, :]
        poses.append(current)
    return torch.stack(poses, dim=-3)


def project_tokens_se2(tokens: Tensor) -> Tensor:
    """Project action tokens to strict SE(2): ``[..., L, 9] -> [..., L, 3]`` = (dx, dy, dtheta).

    ``(dx, dy)`` is the planar part of ``t_rel`` (m, previous ego frame) and ``dtheta`` the yaw of
    ``R_rel`` (rad, wrapped), i.e. the paper's ``(d_l, theta_l)`` of Eq. 14.
    """
    check_tensor(tokens, "tokens", (9,), min_dims=2, min_len=1)
    return torch.cat([tokens[..., :2], matrix_to_yaw(rot6d_to_matrix(tokens[..., 3:])).unsqueeze(-1)], dim=-1)


def compose_tokens(tokens: Tensor, se2: bool = False) -> tuple[Tensor, Tensor]:
    """Phi_h of paper Sec. 4.2: positions and headings after each token, in the first frame.

    Args:
        tokens: ``[..., L, 9]`` action tokens, ``L >= 1``.
        se2: ``False`` composes full SE(3) (:func:`tokens_to_poses`) and reads x, y and yaw of each
            composed pose; ``True`` projects each token to SE(2) first (:func:`project_tokens_se2`) and
            applies Eq. 14: ``p_h = sum_l R(psi_{l-1}) d_l``, ``psi_h = sum_l theta_l``.

    Returns:
        ``positions [..., L, 2]`` (m) and ``headings [..., L]`` (rad, wrapped to [-pi, pi)); entry
        ``h-1`` is the state after ``h`` tokens relative to the pose before the first token.
    """
    if not se2:
        xyyaw = se3_to_xyyaw(tokens_to_poses(tokens)[..., 1:, :, :])  # (..., L, 3)
        return xyyaw[..., :2], xyyaw[..., 2]
    planar = project_tokens_se2(tokens)  # (..., L, 3)
    psi = torch.cumsum(planar[..., 2], dim=-1)  # (..., L)
    psi_prev = torch.cat([torch.zeros_like(psi[..., :1]), psi[..., :-1]], dim=-1)
    c, s = torch.cos(psi_prev), torch.sin(psi_prev)
    dx, dy = planar[..., 0], planar[..., 1]
    steps = torch.stack([c * dx - s * dy, s * dx + c * dy], dim=-1)  # (..., L, 2)
    return torch.cumsum(steps, dim=-2), wrap_angle(psi)


def se2_tokens_from_xyyaw(traj: Tensor) -> Tensor:
    """Planar relative motions of a trajectory: ``[..., T, 3] -> [..., T-1, 3]`` = (dx, dy, dtheta) (the
    relative motions of Eq. 14).

    ``(dx, dy) = R(yaw_{k-1})^T (p_k - p_{k-1})`` in the previous pose's frame (m) and
    ``dtheta = wrap(yaw_k - yaw_{k-1})``; equals ``project_tokens_se2(xyyaw_to_tokens(traj))``.
    """
    check_tensor(traj, "traj", (3,), min_dims=2, min_len=2)
    prev = traj[..., :-1, :]
    c, s = torch.cos(prev[..., 2]), torch.sin(prev[..., 2])
    dx, dy = traj[..., 1:, 0] - prev[..., 0], traj[..., 1:, 1] - prev[..., 1]
    return torch.stack(
        [c * dx + s * dy, -s * dx + c * dy, wrap_angle(traj[..., 1:, 2] - prev[..., 2])], dim=-1
    )


def xyyaw_to_tokens(traj: Tensor) -> Tensor:
    """9-number action tokens of a planar trajectory ``[..., T, 3]`` (z = 0, roll = pitch = 0): ``[..., T-1,
    9]`` (the action tokens of Eq. 5)."""
    check_tensor(traj, "traj", (3,), min_dims=2, min_len=2)
    return poses_to_tokens(xyyaw_to_se3(traj))


def ego_speed_accel(xyyaw: np.ndarray, t: int, rate: float) -> tuple[float, float]:
    """Longitudinal speed (m/s) and acceleration (m/s^2) at frame t by backward differences of the log."""

    def speed(k: int) -> float:
        k = max(k, 1)
        d = xyyaw[k, :2] - xyyaw[k - 1, :2]
        return float(d[0] * np.cos(xyyaw[k, 2]) + d[1] * np.sin(xyyaw[k, 2])) * rate

    return speed(t), (speed(t) - speed(t - 1)) * rate


def box_corners(xyyaw: np.ndarray, length, width, shift: float = 0.0) -> np.ndarray:
    """Corners ``[..., 4, 2]`` (front-left, rear-left, rear-right, front-right) of oriented boxes.

    ``xyyaw [..., 3]`` x, y (m) and yaw (rad) in any common frame; ``length`` / ``width`` (m) broadcast to
    ``[...]``; the box centre sits ``shift`` metres ahead of (x, y) along the heading.
    """
    xyyaw = np.asarray(xyyaw, dtype=np.float64)
    if xyyaw.shape[-1:] != (3,):
        raise ValueError(f"xyyaw must have shape [..., 3], got {list(xyyaw.shape)}")
    length = np.broadcast_to(np.asarray(length, dtype=np.float64), xyyaw.shape[:-1])
    width = np.broadcast_to(np.asarray(width, dtype=np.float64), xyyaw.shape[:-1])
    if not (np.all(length > 0) and np.all(width > 0)):
        raise ValueError("length and width must be positive")
    half = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) front-left first, CCW
    local = half * np.stack([length, width], axis=-1)[..., None, :] / 2  # (..., 4, 2)
    local[..., 0] += shift
    cos, sin = np.cos(xyyaw[..., 2:3]), np.sin(xyyaw[..., 2:3])  # (..., 1)
    x = xyyaw[..., None, 0] + cos * local[..., 0] - sin * local[..., 1]
    y = xyyaw[..., None, 1] + sin * local[..., 0] + cos * local[..., 1]
    return np.stack([x, y], axis=-1)
