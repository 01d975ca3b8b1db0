"""Tests of roxdrive.flow: hand numbers, the Eq. 6 identity, gradients, the schedule law."""

from __future__ import annotations

import math

import pytest
import torch

from roxdrive import flow
from roxdrive.geometry import matrix_to_rot6d, xyyaw_to_tokens, yaw_to_matrix

F64 = torch.float64


def test_rf_interpolate_target_and_loss_hand_numbers() -> None:
    a = torch.tensor([[[1.0, 2.0]], [[0.0, -1.0]]])  # (B=2, L=1, D=2)
    eps = torch.tensor([[[3.0, 0.0]], [[2.0, 1.0]]])
    sigma = torch.tensor([0.25, 0.5])
    expected = torch.tensor([[[1.5, 1.5]], [[1.0, 0.0]]])
    torch.testing.assert_close(flow.rf_interpolate(a, eps, sigma), expected)
    torch.testing.assert_close(flow.rf_interpolate(a, eps, sigma.view(2, 1, 1)), expected)
    target = flow.rf_target(a, eps)
    torch.testing.assert_close(target, torch.tensor([[[2.0, -2.0]], [[2.0, 2.0]]]))
    v_pred = target + torch.tensor([[[1.0, 0.0]], [[0.0, 3.0]]])
    # squared errors 1, 0, 0, 9 -> mean 2.5
    assert flow.rf_loss(v_pred, target).item() == pytest.approx(2.5)
    # masking the second sequence's only token leaves errors 1, 0 -> mean 0.5
    assert flow.rf_loss(v_pred, target, mask=torch.tensor([[True], [False]])).item() == pytest.approx(0.5)
    with pytest.raises(ValueError, match="mask"):
        flow.rf_loss(v_pred, target, mask=torch.zeros(2, 1, dtype=torch.bool))
    with pytest.raises(ValueError, match="sigma"):
        flow.rf_interpolate(a, eps, torch.tensor([0.1, 0.2, 0.3]))


def test_clean_estimate_error_identity() -> None:
    gen = torch.Generator().manual_seed(0)
    a, eps, v_pred = (torch.randn(6, 8, 9, generator=gen, dtype=F64) for _ in range(3))
    sigma = torch.rand(6, generator=gen, dtype=F64)
    a_sigma = flow.rf_interpolate(a, eps, sigma)
    delta_a = flow.clean_estimate(a_sigma, sigma, v_pred) - a
    torch.testing.assert_close(delta_a, -sigma[:, None, None] * (v_pred - flow.rf_target(a, eps)))
    # with the true velocity the clean estimate is the data
    torch.testing.assert_close(flow.clean_estimate(a_sigma, sigma, flow.rf_target(a, eps)), a)


def test_geo_loss_gradient_through_clean_estimate_gradcheck() -> None:
    gen = torch.Generator().manual_seed(1)
    traj = torch.cumsum(torch.randn(2, 7, 3, generator=gen, dtype=F64) * 0.5, dim=-2)
    a = xyyaw_to_tokens(traj)  # (2, 6, 9)
    eps = torch.randn(a.shape, generator=gen, dtype=F64)
    sigma = torch.tensor([0.3, 0.6], dtype=F64)
    a_sigma = flow.rf_interpolate(a, eps, sigma)
    v_pred = (flow.rf_target(a, eps) + 0.2 * torch.randn(a.shape, generator=gen, dtype=F64)).requires_grad_(
        True
    )
    for se2 in (False, True):

        def loss(v: torch.Tensor, s: bool = se2) -> torch.Tensor:
            return flow.geo_loss(flow.clean_estimate(a_sigma, sigma, v), a, [1, 3, 6], se2=s)

        assert torch.autograd.gradcheck(loss, (v_pred,))


def test_geo_gradient_wrt_velocity_is_minus_sigma_times_action_gradient() -> None:
    # Eq. 21: d loss / d v = -sigma d loss / d a_hat, per sequence
    gen = torch.Generator().manual_seed(5)
    a = xyyaw_to_tokens(torch.cumsum(torch.randn(3, 9, 3, generator=gen, dtype=F64), dim=-2))
    a_sigma = a + torch.randn(a.shape, generator=gen, dtype=F64)
    sigma = torch.tensor([0.2, 0.5, 0.7], dtype=F64)
    v_pred = torch.randn(a.shape, generator=gen, dtype=F64, requires_grad=True)
    (grad_v,) = torch.autograd.grad(
        flow.geo_loss(flow.clean_estimate(a_sigma, sigma, v_pred), a, [2, 8]).sum(), v_pred
    )
    a_hat = flow.clean_estimate(a_sigma, sigma, v_pred).detach().requires_grad_(True)
    (grad_a,) = torch.autograd.grad(flow.geo_loss(a_hat, a, [2, 8]).sum(), a_hat)
    torch.testing.assert_close(grad_v, -sigma[:, None, None] * grad_a)


def test_geo_gate_inclusive_bounds() -> None:
    for dtype in (torch.float32, F64):
        sigma = torch.tensor([0.0, 0.1999, 0.2, 0.45, 0.7, 0.7001, 1.0], dtype=dtype)
        gate = flow.geo_gate(sigma)
        assert gate.dtype == dtype
        assert gate.tolist() == [0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0]


def normal_cdf(z: torch.Tensor) -> torch.Tensor:
    return 0.5 * (1 + torch.erf(z / math.sqrt(2)))


@pytest.mark.parametrize("shift", [1.0, 10.0])
def test_sample_sigma_matches_shifted_logit_normal_cdf(shift: float) -> None:
    gen = torch.Generator().manual_seed(2)
    n = 20_000
    sigma = flow.sample_sigma(n, shift=shift, generator=gen, dtype=F64)
    assert sigma.shape == (n,) and ((sigma > 0) & (sigma < 1)).all()
    x, _ = torch.sort(sigma)
    s = x / (shift - (shift - 1) * x)  # sigma <= x  iff  sigmoid(u) <= s
    analytic = normal_cdf(torch.log(s / (1 - s)))
    rank = torch.arange(1, n + 1, dtype=F64)
    ks = torch.maximum((rank / n - analytic).abs(), ((rank - 1) / n - analytic).abs()).max().item()
    assert ks < 1.63 / math.sqrt(n)  # 1% critical value of the KS statistic
    if shift == 10.0:
        assert sigma.median().item() == pytest.approx(10 / 11, abs=0.01)


def test_sample_sigma_is_reproducible_and_validates() -> None:
    a = flow.sample_sigma(5, generator=torch.Generator().manual_seed(3))
    b = flow.sample_sigma(5, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    with pytest.raises(ValueError, match="shift"):
        flow.sample_sigma(5, shift=0.0)
    with pytest.raises(ValueError, match="batch"):
        flow.sample_sigma(0)


def test_euler_sample_recovers_target_with_straight_line_velocity() -> None:
    gen = torch.Generator().manual_seed(4)
    target = torch.randn(3, 5, 9, generator=gen, dtype=F64)
    seen = []

    def velocity(a_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        seen.append(sigma.clone())
        return (a_sigma - target) / sigma[:, None, None]

    sample = flow.euler_sample(velocity, (3, 5, 9), steps=10, generator=gen, dtype=F64)
    assert (sample - target).abs().max().item() < 1e-5
    torch.testing.assert_close(torch.stack(seen)[:, 0], torch.linspace(1.0, 0.1, 10, dtype=F64))
    # one step from noise eps: the velocity is queried at (eps, sigma = 1) and the step lands on target
    eps = torch.randn(3, 5, 9, generator=gen, dtype=F64)
    calls = []

    def recording(a_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        calls.append((a_sigma.clone(), sigma.clone()))
        return eps - target

    torch.testing.assert_close(flow.euler_sample(recording, (3, 5, 9), steps=1, noise=eps), target)
    torch.testing.assert_close(calls[0][0], eps)
    torch.testing.assert_close(calls[0][1], torch.ones(3, dtype=F64))


def test_euler_sample_integrates_a_linear_field_like_the_loop() -> None:
    # da/dsigma = a  ->  one Euler step per grid point multiplies by (1 - dt)
    noise = torch.ones(2, 1)
    out = flow.euler_sample(lambda a, s: a, (2, 1), steps=4, noise=noise)
    torch.testing.assert_close(out, torch.full((2, 1), 0.75**4))


def planar_tokens(planar: list[tuple[float, float, float]]) -> torch.Tensor:
    rows = []
    for dx, dy, theta in planar:
        rot = matrix_to_rot6d(yaw_to_matrix(torch.tensor(theta, dtype=F64)))
        rows.append(torch.cat([torch.tensor([dx, dy, 0.0], dtype=F64), rot]))
    return torch.stack(rows)


def test_geo_loss_hand_case() -> None:
    true = planar_tokens([(1.0, 0.0, 0.0), (1.0, 0.0, 0.0)])
    # prediction: first step 0.5 m long (error -0.5 in x), second step turned by 0.2 rad and 2 m long
    pred = planar_tokens([(0.5, 0.0, 0.0), (2.0, 0.0, 0.2)])
    # horizon 1: position error (-0.5, 0) -> smoothL1_1 = 0.5 * 0.25 = 0.125; heading 0
    # horizon 2: position (2.5, 0) vs (2, 0): error 0.5 -> 0.125; heading error 0.2 > 0.1 -> 0.2 - 0.05 = 0.15
    for se2 in (False, True):
        loss = flow.geo_loss(pred, true, [1, 2], se2=se2)
        assert loss.shape == ()
        assert loss.item() == pytest.approx(0.125 + 0.125 + 5.0 * 0.15)
        assert flow.geo_loss(pred, true, [2], se2=se2).item() == pytest.approx(0.125 + 0.75)
    # batched: a second identical sequence with a zero error gives a zero entry
    batch = flow.geo_loss(torch.stack([pred, true]), torch.stack([true, true]), [1, 2])
    assert batch.shape == (2,) and batch[1].item() == 0.0
    with pytest.raises(ValueError, match="horizons"):
        flow.geo_loss(pred, true, [3])
    with pytest.raises(ValueError, match="horizons"):
        flow.geo_loss(pred, true, [0])


def test_geo_loss_heading_error_wraps() -> None:
    true = planar_tokens([(0.0, 0.0, math.pi - 0.01)])
    pred = planar_tokens([(0.0, 0.0, -math.pi + 0.01)])
    # wrapped heading error 0.02 rad < beta_psi: 0.5 * 0.02^2 / 0.1 = 0.002, times lambda_psi 5
    assert flow.geo_loss(pred, true, [1]).item() == pytest.approx(5 * 0.002)


def test_horizon_frames_paper_values() -> None:
    kept, dropped = flow.horizon_frames([0.5, 1.0, 2.0, 4.0, 6.0], 12.0, 72)
    assert kept == [6, 12, 24, 48, 72] and dropped == []
    kept, dropped = flow.horizon_frames([0.5, 1.0, 2.0, 4.0, 6.0], 12.0, 48)
    assert kept == [6, 12, 24, 48] and dropped == [6.0]
    with pytest.raises(ValueError, match="horizons_s"):
        flow.horizon_frames([0.01], 12.0, 48)
    with pytest.raises(ValueError, match="repeated"):
        flow.horizon_frames([0.5, 0.52], 12.0, 48)
