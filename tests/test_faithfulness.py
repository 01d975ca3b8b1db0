"""Tests of roxdrive.faithfulness (Eq. 22) on hand-made trajectories and against a plain-Python loop."""

from __future__ import annotations

import math

import pytest
import torch

from roxdrive import faithfulness as fa

F64 = torch.float64
RATE = 12.0
T = 48


def straight(speed: float, steps: int = T, rate: float = RATE) -> torch.Tensor:
    t = torch.arange(1, steps + 1, dtype=F64) / rate
    return torch.stack([speed * t, torch.zeros_like(t), torch.zeros_like(t)], dim=-1)


def arc(radius: float, speed: float) -> torch.Tensor:
    """Left turn on a circle centred at (0, radius), starting at the origin facing +x."""
    angle = speed * torch.arange(1, T + 1, dtype=F64) / RATE / radius
    return torch.stack([radius * torch.sin(angle), radius * (1 - torch.cos(angle)), angle], dim=-1)


def score_loop(est: list[list[float]], cmd: list[list[float]]) -> float:
    """Eq. 22 written out with math: L_t from c_0 = (0, 0)."""
    n = len(cmd)
    errors = [math.hypot(e[0] - c[0], e[1] - c[1]) for e, c in zip(est, cmd, strict=True)]
    lengths, total, prev = [], 0.0, (0.0, 0.0)
    for c in cmd:
        total += math.hypot(c[0] - prev[0], c[1] - prev[1])
        prev = (c[0], c[1])
        lengths.append(total)
    yaw = sum(abs(math.remainder(e[2] - c[2], 2 * math.pi)) for e, c in zip(est, cmd, strict=True)) / n
    return max(
        sum(errors) / n / (0.10 * max(sum(lengths) / n, 1.0)),
        errors[-1] / (0.15 * max(lengths[-1], 1.0)),
        yaw / math.radians(10.0),
    )


def test_identical_trajectories_score_zero() -> None:
    cmd = arc(20.0, 8.0)
    assert fa.faithfulness_score(cmd, cmd.clone()).item() == 0.0


def test_straight_scaled_estimate_hand_numbers() -> None:
    cmd = straight(10.0)  # 10 m/s for 4 s: c_t = (10 t / 12, 0)
    est = cmd.clone()
    est[:, :2] *= 0.9
    terms = fa.faithfulness_terms(est, cmd)
    # error_t = t / 12 m -> ADE = 24.5 / 12, FDE = 4; L_t = 10 t / 12 -> L_bar = 245 / 12, L_T = 40
    assert terms.ade.item() == pytest.approx(24.5 / 12)
    assert terms.fde.item() == pytest.approx(4.0)
    assert terms.mean_length.item() == pytest.approx(245 / 12)
    assert terms.final_length.item() == pytest.approx(40.0)
    # ADE term (24.5/12) / (0.1 * 245/12) = 1.0 beats FDE term 4 / 6
    assert terms.score.item() == pytest.approx(1.0)
    assert not fa.is_faithful(terms.score).item()


def test_turning_with_constant_yaw_offset() -> None:
    cmd = arc(15.0, 6.0)
    est = cmd.clone()
    est[:, 2] += math.radians(5.0)
    assert fa.faithfulness_score(est, cmd).item() == pytest.approx(0.5)
    assert fa.is_faithful(fa.faithfulness_score(est, cmd)).item()


def test_stopped_command_uses_one_metre_floor() -> None:
    cmd = torch.zeros(T, 3, dtype=F64)
    est = cmd.clone()
    est[:, 1] = 0.05  # constant 5 cm lateral offset
    # ADE 0.05 / (0.1 * 1 m) = 0.5, FDE 0.05 / (0.15 * 1 m) = 1/3
    assert fa.faithfulness_score(est, cmd).item() == pytest.approx(0.5)


def test_yaw_error_wraps_across_pi() -> None:
    cmd = torch.zeros(T, 3, dtype=F64)
    cmd[:, 2] = math.radians(-179.0)
    est = torch.zeros(T, 3, dtype=F64)
    est[:, 2] = math.radians(179.0)
    terms = fa.faithfulness_terms(est, cmd)
    assert math.degrees(terms.yaw_error.item()) == pytest.approx(2.0)
    assert terms.score.item() == pytest.approx(0.2)


def test_origin_sets_the_start_of_travel_distance() -> None:
    cmd = torch.tensor([[1.0, 0, 0], [2.0, 0, 0]], dtype=F64)
    assert fa.faithfulness_terms(cmd, cmd).final_length.item() == pytest.approx(2.0)
    origin = torch.tensor([-1.0, 0.0, 0.0], dtype=F64)
    terms = fa.faithfulness_terms(cmd, cmd, origin=origin)
    assert terms.final_length.item() == pytest.approx(3.0) and terms.mean_length.item() == pytest.approx(2.5)


def test_batched_score_matches_python_loop() -> None:
    gen = torch.Generator().manual_seed(0)
    cmd = torch.cumsum(torch.randn(3, 4, 12, 3, generator=gen, dtype=F64) * 0.4, dim=-2)
    est = cmd + 0.2 * torch.randn(cmd.shape, generator=gen, dtype=F64)
    score = fa.faithfulness_score(est, cmd)
    assert score.shape == (3, 4)
    for i in range(3):
        for j in range(4):
            assert score[i, j].item() == pytest.approx(
                score_loop(est[i, j].tolist(), cmd[i, j].tolist()), rel=1e-12
            )


def test_is_faithful_threshold_inclusive() -> None:
    assert fa.is_faithful(torch.tensor([0.74, 0.75, 0.76])).tolist() == [True, True, False]


def test_bad_inputs_raise() -> None:
    cmd = straight(5.0)
    est = cmd.clone()
    est[3, 0] = float("nan")
    with pytest.raises(ValueError, match="estimated"):
        fa.faithfulness_score(est, cmd)
    with pytest.raises(ValueError, match="must match"):
        fa.faithfulness_score(cmd[:-1], cmd)
    with pytest.raises(ValueError, match="commanded"):
        fa.faithfulness_score(cmd, cmd[:, :2])
    with pytest.raises(ValueError, match="traj"):
        fa.suppress_low_speed(est)


def test_suppress_low_speed_hand_case() -> None:
    # 4 Hz, threshold 1 m/s: steps 0.5 m (2 m/s), 0.25 m (1 m/s: at threshold), 0.125 m, 1.0 m
    traj = torch.tensor([[0.5, 0, 0.1], [0.75, 0, 0.3], [0.875, 0, 0.4], [1.875, 0, 0.5]], dtype=F64)
    assert fa.low_speed_mask(traj, frame_rate=4.0, min_speed=1.0).tolist() == [False, True, True, False]
    out = fa.suppress_low_speed(traj, frame_rate=4.0, min_speed=1.0)
    expected = torch.tensor([[0.5, 0, 0.1], [0.5, 0, 0.1], [0.5, 0, 0.1], [1.5, 0, 0.2]], dtype=F64)
    torch.testing.assert_close(out, expected)
    # from a non-zero origin: the first step is measured from it
    origin = torch.tensor([0.375, 0.0, 0.0], dtype=F64)
    assert fa.low_speed_mask(traj, 4.0, 1.0, origin=origin).tolist() == [True, True, True, False]


def test_suppress_low_speed_paper_defaults_hold_jitter() -> None:
    gen = torch.Generator().manual_seed(1)
    jitter = 0.003 * torch.randn(2, T, 3, generator=gen, dtype=F64)  # ~1 cm steps: ~0.1 m/s at 12 Hz
    assert fa.low_speed_mask(jitter).all()
    out = fa.suppress_low_speed(jitter)
    torch.testing.assert_close(out, torch.zeros_like(out))
    moving = straight(10.0).expand(2, T, 3)
    torch.testing.assert_close(fa.suppress_low_speed(moving), moving)
