"""Tests of roxdrive.geometry against hand-worked numbers, plain-Python loops and finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from roxdrive import geometry as g

F64 = torch.float64


def random_rotations(n: int, generator: torch.Generator) -> torch.Tensor:
    """Uniform random rotations via QR of Gaussian matrices, det +1: [n, 3, 3] float64."""
    q, r = torch.linalg.qr(torch.randn(n, 3, 3, generator=generator, dtype=F64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    return torch.where(torch.linalg.det(q)[:, None, None] < 0, -q, q)


def axis_angle(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, written out independently of the module: [n, 3], [n] -> [n, 3, 3]."""
    k = axis / axis.norm(dim=-1, keepdim=True)
    kx = torch.zeros(k.shape[0], 3, 3, dtype=k.dtype)
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 0] = -k[:, 2], k[:, 1], k[:, 2]
    kx[:, 1, 2], kx[:, 2, 0], kx[:, 2, 1] = -k[:, 0], -k[:, 1], k[:, 0]
    a = angle[:, None, None]
    return torch.eye(3, dtype=k.dtype) + torch.sin(a) * kx + (1 - torch.cos(a)) * kx @ kx


def random_poses(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    n = math.prod(shape)
    pose = torch.eye(4, dtype=F64).repeat(n, 1, 1)
    pose[:, :3, :3] = random_rotations(n, generator)
    pose[:, :3, 3] = 10 * torch.randn(n, 3, generator=generator, dtype=F64)
    return pose.reshape(*shape, 4, 4)


def se2_loop(planar: list[tuple[float, float, float]]) -> list[tuple[float, float, float]]:
    """Eq. 14 with math.cos/sin: p_h = sum R(psi_{l-1}) d_l, psi_h = sum theta_l."""
    x = y = psi = 0.0
    out = []
    for dx, dy, theta in planar:
        x += math.cos(psi) * dx - math.sin(psi) * dy
        y += math.sin(psi) * dx + math.cos(psi) * dy
        psi += theta
        out.append((x, y, psi))
    return out


def test_wrap_angle_range_and_boundaries() -> None:
    for dtype in (torch.float32, F64):
        a = torch.tensor(
            [math.pi, -math.pi, 3 * math.pi, -3 * math.pi, 0.5, 2 * math.pi + 0.5, -7.0], dtype=dtype
        )
        w = g.wrap_angle(a)
        assert (w >= -math.pi).all() and (w < math.pi).all()
        torch.testing.assert_close(w[:4], torch.full((4,), -math.pi, dtype=dtype))
        torch.testing.assert_close(w[4:], torch.tensor([0.5, 0.5, 2 * math.pi - 7.0], dtype=dtype))
    tiny = torch.tensor([-1e-20], dtype=F64)
    assert g.wrap_angle(tiny).item() < math.pi


def test_yaw_matrix_and_planar_pose_hand_values() -> None:
    rot = g.yaw_to_matrix(torch.tensor(math.pi / 2, dtype=F64))
    torch.testing.assert_close(rot, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=F64))
    pose = g.xyyaw_to_se3(torch.tensor([2.0, 3.0, math.pi / 2], dtype=F64))
    # the ego's forward unit point (1, 0, 0) lies 1 m along global +y from (2, 3)
    pts = g.transform_points(pose, torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]], dtype=F64))
    torch.testing.assert_close(pts, torch.tensor([[2.0, 4.0, 0.0], [1.0, 3.0, 0.5]], dtype=F64))
    torch.testing.assert_close(g.se3_to_xyyaw(pose), torch.tensor([2.0, 3.0, math.pi / 2], dtype=F64))
    yaw = torch.linspace(-3.1, 3.1, 13, dtype=F64)
    torch.testing.assert_close(g.matrix_to_yaw(g.yaw_to_matrix(yaw)), yaw)


def test_se3_inverse_and_transform_points() -> None:
    gen = torch.Generator().manual_seed(0)
    pose = random_poses((5, 2), gen)
    eye = torch.eye(4, dtype=F64).expand(5, 2, 4, 4)
    torch.testing.assert_close(pose @ g.se3_inverse(pose), eye)
    torch.testing.assert_close(torch.linalg.inv(pose), g.se3_inverse(pose))
    pts = torch.randn(5, 2, 7, 3, generator=gen, dtype=F64)
    homo = torch.cat([pts, torch.ones(5, 2, 7, 1, dtype=F64)], dim=-1)
    torch.testing.assert_close(g.transform_points(pose, pts), (homo @ pose.transpose(-1, -2))[..., :3])


def test_global_ego_round_trip_and_hand_case() -> None:
    ego = torch.tensor([10.0, 5.0, math.pi / 2], dtype=F64)
    traj = torch.tensor([[10.0, 7.0, math.pi / 2], [9.0, 5.0, math.pi]], dtype=F64)
    local = g.global_to_ego_xyyaw(traj, ego)
    # 2 m ahead of a north-facing ego; 1 m west of it is 1 m to its left, facing left (yaw +pi/2)
    torch.testing.assert_close(local, torch.tensor([[2.0, 0.0, 0.0], [0.0, 1.0, math.pi / 2]], dtype=F64))
    gen = torch.Generator().manual_seed(1)
    traj = torch.randn(4, 3, 6, 3, generator=gen, dtype=F64)
    traj[..., 2] = g.wrap_angle(traj[..., 2] * 3)
    egos = torch.randn(4, 3, 3, generator=gen, dtype=F64)
    back = g.ego_to_global_xyyaw(g.global_to_ego_xyyaw(traj, egos), egos)
    torch.testing.assert_close(back, traj)
    # agrees with the SE(3) route: inverse(ego) @ pose
    via_se3 = g.se3_to_xyyaw(g.se3_inverse(g.xyyaw_to_se3(egos)).unsqueeze(-3) @ g.xyyaw_to_se3(traj))
    torch.testing.assert_close(g.global_to_ego_xyyaw(traj, egos), via_se3)


def test_rot6d_column_convention_and_round_trip() -> None:
    gen = torch.Generator().manual_seed(2)
    rot = random_rotations(200, gen)
    d6 = g.matrix_to_rot6d(rot)
    torch.testing.assert_close(d6[:, :3], rot[:, :, 0])
    torch.testing.assert_close(d6[:, 3:], rot[:, :, 1])
    torch.testing.assert_close(g.rot6d_to_matrix(d6), rot, rtol=0, atol=1e-12)
    # rotations by pi - 1e-9 and exactly pi about random axes
    axes = torch.randn(50, 3, generator=gen, dtype=F64)
    angles = torch.cat([torch.full((25,), math.pi), torch.full((25,), math.pi - 1e-9)]).to(F64)
    near_pi = axis_angle(axes, angles)
    torch.testing.assert_close(g.rot6d_to_matrix(g.matrix_to_rot6d(near_pi)), near_pi, rtol=0, atol=1e-12)


def test_rot6d_gram_schmidt_of_unnormalised_input() -> None:
    # columns (2, 0, 0) and (1, 3, 0): b1 = x, b2 = y, b3 = z
    rot = g.rot6d_to_matrix(torch.tensor([2.0, 0, 0, 1, 3, 0], dtype=F64))
    torch.testing.assert_close(rot, torch.eye(3, dtype=F64))
    gen = torch.Generator().manual_seed(3)
    rot = g.rot6d_to_matrix(torch.randn(100, 6, generator=gen, dtype=F64))
    torch.testing.assert_close(rot.transpose(-1, -2) @ rot, torch.eye(3, dtype=F64).expand(100, 3, 3))
    torch.testing.assert_close(torch.linalg.det(rot), torch.ones(100, dtype=F64))


def test_poses_tokens_round_trip_float64() -> None:
    gen = torch.Generator().manual_seed(4)
    poses = random_poses((3, 2, 9), gen)
    tokens = g.poses_to_tokens(poses)
    assert tokens.shape == (3, 2, 8, 9)
    rebuilt = g.tokens_to_poses(tokens, initial=poses[..., 0, :, :])
    assert rebuilt.shape == poses.shape
    assert (rebuilt - poses).abs().max().item() < 1e-10
    # definition check, pose pair by pose pair: inverse(T_{k-1}) T_k
    rel = torch.linalg.inv(poses[..., :-1, :, :]) @ poses[..., 1:, :, :]
    torch.testing.assert_close(tokens[..., :3], rel[..., :3, 3])
    torch.testing.assert_close(tokens[..., 3:6], rel[..., :3, 0])


def test_tokens_to_poses_identity_initial_and_broadcast() -> None:
    gen = torch.Generator().manual_seed(5)
    poses = random_poses((4, 6), gen)
    relative = torch.linalg.inv(poses[:, :1]) @ poses  # first frame at identity
    out = g.tokens_to_poses(g.poses_to_tokens(poses))
    torch.testing.assert_close(out, relative, rtol=0, atol=1e-10)
    single_initial = random_poses((1,), gen)[0]
    out = g.tokens_to_poses(g.poses_to_tokens(relative), initial=single_initial)
    torch.testing.assert_close(out, single_initial @ relative, rtol=0, atol=1e-10)


def test_compose_hand_example_both_modes() -> None:
    # 1 m forward, turn 90 deg left in place, 1 m forward -> (1, 1) heading pi/2 after the third token
    traj = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 0, math.pi / 2], [1, 1, math.pi / 2]], dtype=F64)
    tokens = g.xyyaw_to_tokens(traj)
    expected_pos = torch.tensor([[1.0, 0], [1, 0], [1, 1]], dtype=F64)
    expected_psi = torch.tensor([0.0, math.pi / 2, math.pi / 2], dtype=F64)
    for se2 in (False, True):
        pos, psi = g.compose_tokens(tokens, se2=se2)
        torch.testing.assert_close(pos, expected_pos)
        torch.testing.assert_close(psi, expected_psi)
    # the third token is "1 m forward" in the turned frame
    torch.testing.assert_close(tokens[2, :3], torch.tensor([1.0, 0, 0], dtype=F64))


def test_se2_composition_matches_python_loop() -> None:
    gen = torch.Generator().manual_seed(6)
    planar = torch.randn(3, 20, 3, generator=gen, dtype=F64) * torch.tensor([2.0, 0.5, 0.4], dtype=F64)
    tokens = torch.zeros(3, 20, 9, dtype=F64)
    tokens[..., :2] = planar[..., :2]
    tokens[..., 2] = torch.randn(3, 20, generator=gen, dtype=F64)  # z is ignored by the SE(2) projection
    tokens[..., 3:9] = g.matrix_to_rot6d(g.yaw_to_matrix(planar[..., 2]))
    pos, psi = g.compose_tokens(tokens, se2=True)
    for b in range(3):
        ref = se2_loop([tuple(r) for r in planar[b].tolist()])
        for h, (x, y, heading) in enumerate(ref):
            assert abs(pos[b, h, 0].item() - x) < 1e-12 and abs(pos[b, h, 1].item() - y) < 1e-12
            assert abs(math.remainder(psi[b, h].item() - heading, 2 * math.pi)) < 1e-12


def test_se2_and_se3_agree_on_planar_data_and_frames() -> None:
    gen = torch.Generator().manual_seed(7)
    steps = torch.randn(2, 5, 30, 3, generator=gen, dtype=F64) * torch.tensor([1.0, 1.0, 0.3], dtype=F64)
    traj = torch.cumsum(steps, dim=-2)  # global planar trajectory
    traj[..., 2] = g.wrap_angle(traj[..., 2])
    tokens = g.xyyaw_to_tokens(traj)
    pos3, psi3 = g.compose_tokens(tokens, se2=False)
    pos2, psi2 = g.compose_tokens(tokens, se2=True)
    torch.testing.assert_close(pos3, pos2)
    torch.testing.assert_close(g.wrap_angle(psi3 - psi2), torch.zeros_like(psi2), rtol=0, atol=1e-12)
    # both equal the trajectory expressed in its first pose's frame
    local = g.global_to_ego_xyyaw(traj[..., 1:, :], traj[..., 0, :])
    torch.testing.assert_close(pos3, local[..., :2])
    torch.testing.assert_close(g.wrap_angle(psi3 - local[..., 2]), torch.zeros_like(psi3), rtol=0, atol=1e-12)
    torch.testing.assert_close(g.se2_tokens_from_xyyaw(traj), g.project_tokens_se2(tokens))


def test_se2_projection_differs_from_se3_when_pitched() -> None:
    # with pitch the SE(3) composition moves x less than the SE(2) projection, which ignores pitch
    pitch = torch.tensor([0.3], dtype=F64)
    rot = axis_angle(torch.tensor([[0.0, 1.0, 0.0]], dtype=F64), pitch)
    token = torch.cat([torch.tensor([[1.0, 0, 0]], dtype=F64), g.matrix_to_rot6d(rot)], dim=-1)
    tokens = token.expand(2, 9)
    pos3, _ = g.compose_tokens(tokens, se2=False)
    pos2, _ = g.compose_tokens(tokens, se2=True)
    torch.testing.assert_close(pos2[-1], torch.tensor([2.0, 0.0], dtype=F64))
    torch.testing.assert_close(pos3[-1], torch.tensor([1.0 + math.cos(0.3), 0.0], dtype=F64))


def test_gradcheck_compose_and_rot6d() -> None:
    gen = torch.Generator().manual_seed(8)
    tokens = torch.randn(2, 5, 9, generator=gen, dtype=F64)
    tokens[..., 3:] += torch.tensor([1.0, 0, 0, 0, 1, 0], dtype=F64)  # keep away from degenerate 6D
    tokens.requires_grad_(True)
    for se2 in (False, True):
        assert torch.autograd.gradcheck(lambda t, s=se2: g.compose_tokens(t, se2=s), (tokens,))
    d6 = torch.randn(4, 6, generator=gen, dtype=F64, requires_grad=True)
    assert torch.autograd.gradcheck(g.rot6d_to_matrix, (d6,))


def test_float32_and_broadcasting_over_batch_dims() -> None:
    gen = torch.Generator().manual_seed(9)
    traj = torch.cumsum(torch.randn(2, 3, 4, 7, 3, generator=gen), dim=-2)
    tokens = g.xyyaw_to_tokens(traj)
    assert tokens.dtype == torch.float32 and tokens.shape == (2, 3, 4, 6, 9)
    pos, psi = g.compose_tokens(tokens)
    assert pos.shape == (2, 3, 4, 6, 2) and psi.shape == (2, 3, 4, 6)
    flat_pos, flat_psi = g.compose_tokens(tokens.reshape(-1, 6, 9), se2=True)
    torch.testing.assert_close(flat_pos.reshape(pos.shape), pos, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(
        g.wrap_angle(flat_psi.reshape(psi.shape) - psi), torch.zeros_like(psi), atol=1e-5, rtol=0
    )


def test_bad_shapes_raise_value_error() -> None:
    with pytest.raises(ValueError, match="tokens"):
        g.compose_tokens(torch.zeros(4, 8))
    with pytest.raises(ValueError, match="poses"):
        g.poses_to_tokens(torch.eye(4).expand(1, 4, 4))
    with pytest.raises(ValueError, match="rot6d"):
        g.rot6d_to_matrix(torch.zeros(3, 5))
    with pytest.raises(ValueError, match="xyyaw"):
        g.xyyaw_to_se3(torch.zeros(3, dtype=torch.int64))
    with pytest.raises(ValueError, match="traj"):
        g.se2_tokens_from_xyyaw(torch.zeros(1, 3))


def test_wrap_angle_of_numpy_arrays_by_hand() -> None:
    """The scene tools' NumPy path: float64 out, the same [-pi, pi) range and boundary as the tensor path."""
    a = np.array([0.0, math.pi, -math.pi, 3 * math.pi / 2, -7.0, 2 * math.pi])
    w = g.wrap_angle(a)
    expected = [0.0, -math.pi, -math.pi, -math.pi / 2, -7.0 + 2 * math.pi, 0.0]
    np.testing.assert_allclose(w, expected, atol=1e-12)
    np.testing.assert_allclose(w, g.wrap_angle(torch.from_numpy(a)).numpy(), atol=1e-12)
    single = g.wrap_angle(np.float32(4.0))
    assert isinstance(single, np.ndarray) and single.dtype == np.float64
    assert float(single) == pytest.approx(4.0 - 2 * math.pi)


def test_ego_speed_accel_against_constant_acceleration_by_hand():
    """x(t) = v0 t + a t^2 / 2 along a heading of 0.7 rad, plus a sideways drift that a longitudinal speed ignores.
    Backward differences of a quadratic: speed at frame k = v0 + a (t_k - dt / 2), acceleration = a exactly; the
    first frames clamp to the first difference (acceleration 0 at frame 1)."""
    from roxdrive.geometry import ego_speed_accel

    rate, v0, a, yaw = 12.0, 3.0, 1.5, 0.7
    t = np.arange(10) / rate
    s = v0 * t + 0.5 * a * t**2  # (10,) metres along the heading
    lateral = 0.2 * t  # metres to the left, never along the heading
    heading, left = np.array([np.cos(yaw), np.sin(yaw)]), np.array([-np.sin(yaw), np.cos(yaw)])
    xy = s[:, None] * heading + lateral[:, None] * left
    xyyaw = np.concatenate([xy, np.full((10, 1), yaw)], axis=1)
    for k in (2, 5, 9):
        speed, accel = ego_speed_accel(xyyaw, k, rate)
        assert speed == pytest.approx(v0 + a * (t[k] - 0.5 / rate), abs=1e-9)
        assert accel == pytest.approx(a, abs=1e-9)
    assert ego_speed_accel(xyyaw, 1, rate) == pytest.approx((v0 + a * 0.5 / rate, 0.0), abs=1e-9)
