"""Open-loop metrics: hand-placed boxes for the collision test, hand-worked numbers for L2 / ADE / FDE."""

import math

import numpy as np
import pytest
import torch

from roxdrive.metrics.open_loop import (
    OpenLoopMetrics,
    at_horizons,
    box_collisions,
    motion_heading,
    seconds_to_index,
)


def agent(x, y, yaw, length, width):
    """One agent box at a single point: agents [1, 1, 1, 5], valid [1, 1, 1]."""
    return torch.tensor([[[[x, y, yaw, length, width]]]], dtype=torch.float64), torch.ones(1, 1, 1, dtype=torch.bool)


STILL = torch.zeros(1, 1, 3, dtype=torch.float64)  # ego at the origin, yaw 0 (no motion: the yaw channel is used)


def test_seconds_to_index_at_12hz():
    assert [seconds_to_index(t, 12.0) for t in (1.0, 2.0, 3.0)] == [11, 23, 35]
    with pytest.raises(ValueError, match="shorter than one frame"):
        seconds_to_index(0.01, 12.0)


def test_touching_counts_as_collision():
    # ego 4 x 2 box centred 0.5 m ahead of the origin: front edge at x = 2.5 exactly (binary-exact numbers)
    size = dict(ego_length=4.0, ego_width=2.0, ego_shift=0.5)
    touching = agent(3.5, 0.0, 0.0, 2.0, 2.0)  # rear edge at x = 2.5
    apart = agent(3.5 + 1e-6, 0.0, 0.0, 2.0, 2.0)
    assert box_collisions(STILL, *touching, **size).item()
    assert not box_collisions(STILL, *apart, **size).item()
    # the 0.5 m shift matters: without it the front edge is at 2.0 and the touching box clears
    assert not box_collisions(STILL, *touching, ego_length=4.0, ego_width=2.0, ego_shift=0.0).item()


def test_rotated_box_clears_axis_aligned_one():
    # default ego box spans x in [-1.542, 2.542], y in [-0.925, 0.925]; its front-left corner is (2.542, 0.925)
    cx, cy = 2.542 + 1.0, 0.925 + 1.0
    # a 3 x 0.5 box whose long axis is perpendicular to the corner diagonal: its axis-aligned bounding box
    # (half-extent (1.5 + 0.25) / sqrt 2 = 1.24 m) overlaps the ego box, the oriented box stays 1.16 m clear
    clear = agent(cx, cy, -math.pi / 4, 3.0, 0.5)
    assert not box_collisions(STILL, *clear).item()
    # the same box turned 90 degrees points its end at the corner and reaches 0.09 m past it
    into = agent(cx, cy, math.pi / 4, 3.0, 0.5)
    assert box_collisions(STILL, *into).item()


def test_heading_comes_from_motion_with_low_speed_fallback():
    # moving 1 m along +y while the yaw channel (wrongly) says 0: the box is turned to +y
    sideways = torch.tensor([[[0.0, 1.0, 0.0]]], dtype=torch.float64)
    assert torch.allclose(motion_heading(sideways), torch.tensor([[math.pi / 2]], dtype=torch.float64))
    ahead = agent(0.0, 3.2, 0.0, 0.5, 0.5)  # inside the +y box (y up to 1 + 0.5 + 2.042), far from a +x box
    assert box_collisions(sideways, *ahead).item()
    # a 0.1 m step is below min_displacement: the yaw channel (0) orients the box, which misses the agent
    creeping = torch.tensor([[[0.0, 0.1, 0.0]]], dtype=torch.float64)
    assert motion_heading(creeping).item() == 0.0
    assert not box_collisions(creeping, *agent(0.0, 2.3, 0.0, 0.5, 0.5)).item()
    assert box_collisions(creeping, *agent(0.0, 2.3, 0.0, 0.5, 0.5), min_displacement=0.05).item()


def test_heading_uses_previous_point_and_padded_agents_are_ignored():
    traj = torch.tensor([[[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.05, 1.0, 0.7]]], dtype=torch.float64)
    expected = torch.tensor([[0.0, math.pi / 2, 0.7]], dtype=torch.float64)  # last step 0.05 m: yaw channel
    assert torch.allclose(motion_heading(traj), expected)
    agents, valid = agent(0.0, 0.0, 0.0, 2.0, 2.0)
    assert box_collisions(STILL, agents, valid).item()
    assert not box_collisions(STILL, agents, torch.zeros_like(valid)).item()


def _hand_batch():
    """Frame rate 1 Hz: points at 1, 2, 3 s are indices 0, 1, 2. Errors are along y only."""
    expert = torch.zeros(3, 3, 3, dtype=torch.float64)
    expert[:, :, 0] = torch.tensor([10.0, 20.0, 30.0])  # straight ahead at 10 m/s
    plan = expert.clone()
    plan[0, :, 1] = torch.tensor([1.0, 2.0, 6.0])
    plan[2, :, 1] = torch.tensor([3.0, 4.0, 5.0])
    return plan, expert


def test_per_step_and_averaged_l2_on_hand_numbers():
    plan, expert = _hand_batch()
    no_agents = torch.zeros(3, 1, 3, 5, dtype=torch.float64), torch.zeros(3, 1, 3, dtype=torch.bool)
    per_step = OpenLoopMetrics(frame_rate=1.0, collision_horizons_s=(1.0,))
    per_step.update(plan, expert, *no_agents)
    out = per_step.compute()
    # per-step: mean over samples of the error at that point: (1+0+3)/3, (2+0+4)/3, (6+0+5)/3
    assert out["l2_1s"].item() == pytest.approx(4 / 3)
    assert out["l2_2s"].item() == pytest.approx(2.0)
    assert out["l2_3s"].item() == pytest.approx(11 / 3)
    averaged = OpenLoopMetrics(frame_rate=1.0, collision_horizons_s=(1.0,), mode="average")
    averaged.update(plan, expert, *no_agents)
    avg = averaged.compute()
    # averaged up to t: sample 0 gives 1, 1.5, 3; sample 2 gives 3, 3.5, 4
    assert avg["l2_1s"].item() == pytest.approx(4 / 3)
    assert avg["l2_2s"].item() == pytest.approx(5 / 3)
    assert avg["l2_3s"].item() == pytest.approx(7 / 3)
    # ADE per sample 3, 0, 4 -> mean 7/3, median 3; FDE 6, 0, 5 -> mean 11/3, median 5
    for result in (out, avg):
        assert result["ade"].item() == pytest.approx(7 / 3)
        assert result["ade_median"].item() == pytest.approx(3.0)
        assert result["fde"].item() == pytest.approx(11 / 3)
        assert result["fde_median"].item() == pytest.approx(5.0)


def test_at_horizons_matches_a_loop():
    values = torch.rand(4, 7, dtype=torch.float64)
    got = at_horizons(values, [0, 3, 6], "average")
    want = torch.tensor([[values[b, : i + 1].mean().item() for i in (0, 3, 6)] for b in range(4)],
                        dtype=torch.float64)
    assert torch.allclose(got, want)
    with pytest.raises(ValueError, match="beyond"):
        at_horizons(values, [7], "per_step")


def test_collision_rate_masks_expert_collisions_and_accumulates_over_batches():
    # 1 Hz, 2 points, 4 samples, all driving +x at 10 m/s; agents hand-placed per sample and point
    expert = torch.zeros(4, 2, 3, dtype=torch.float64)
    expert[:, :, 0] = torch.tensor([10.0, 20.0])
    plan = expert.clone()
    plan[:, :, 1] = 5.0  # the plan drifts 5 m left of the expert
    agents = torch.zeros(4, 1, 2, 5, dtype=torch.float64)
    agents[..., 3:] = 1.0  # 1 x 1 m boxes
    valid = torch.ones(4, 1, 2, dtype=torch.bool)
    agents[:, 0, :, 0] = plan[:, :, 0]
    agents[:, 0, :, 1] = 50.0  # far away by default
    agents[0, 0, 0, 1] = 5.0  # sample 0: hits the plan at point 0 (1 s)
    agents[1, 0, 1, 1] = 5.0  # sample 1: hits the plan at point 1 (2 s)
    agents[2, 0, 1, 1] = 2.5  # sample 2: big box touching both plan and expert at point 1: masked
    agents[2, 0, 1, 3:] = torch.tensor([2.0, 6.0])
    metric = OpenLoopMetrics(frame_rate=1.0, l2_horizons_s=(1.0, 2.0), collision_horizons_s=(1.0, 2.0))
    metric.update(plan[:2], expert[:2], agents[:2], valid[:2])
    metric.update(plan[2:], expert[2:], agents[2:], valid[2:])
    out = metric.compute()
    assert out["collision_rate_1s"].item() == pytest.approx(1 / 4)
    assert out["collision_rate_2s"].item() == pytest.approx(1 / 4)
    averaged = OpenLoopMetrics(frame_rate=1.0, l2_horizons_s=(1.0, 2.0), collision_horizons_s=(1.0, 2.0),
                               mode="average")
    averaged.update(plan, expert, agents, valid)
    res = averaged.compute()
    # per-point rates: point 0 -> 1/4, point 1 -> 1/4 (sample 2 masked); averaged at 2 s -> (1/4 + 1/4) / 2
    assert res["collision_rate_1s"].item() == pytest.approx(1 / 4)
    assert res["collision_rate_2s"].item() == pytest.approx(1 / 4)
    metric.reset()
    metric.update(plan[1:2], expert[1:2], agents[1:2], valid[1:2])
    assert metric.compute()["collision_rate_2s"].item() == pytest.approx(1.0)


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="mode"):
        OpenLoopMetrics(mode="mean")
    metric = OpenLoopMetrics()
    short = torch.zeros(2, 12, 3)
    with pytest.raises(ValueError, match="beyond"):
        metric.update(short, short, torch.zeros(2, 1, 12, 5), torch.zeros(2, 1, 12, dtype=torch.bool))
    with pytest.raises(ValueError, match="agents must have shape"):
        box_collisions(torch.zeros(2, 3, 3), torch.zeros(2, 1, 4, 5), torch.zeros(2, 1, 4, dtype=torch.bool))


def test_collisions_agree_with_a_brute_force_polygon_loop():
    import shapely

    rng = np.random.default_rng(0)
    traj = torch.from_numpy(rng.uniform(-3, 3, (3, 4, 3)))
    agents = torch.from_numpy(np.concatenate([rng.uniform(-4, 4, (3, 5, 4, 3)), rng.uniform(0.5, 3, (3, 5, 4, 2))], -1))
    valid = torch.from_numpy(rng.random((3, 5, 4)) > 0.3)
    got = box_collisions(traj, agents, valid)
    heading = motion_heading(traj)

    def polygon(x, y, yaw, length, width, shift=0.0):
        c, s = math.cos(yaw), math.sin(yaw)
        pts = [(shift + dx * length / 2, dy * width / 2) for dx, dy in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        return shapely.Polygon([(x + c * px - s * py, y + s * px + c * py) for px, py in pts])

    for b in range(3):
        for t in range(4):
            ego = polygon(traj[b, t, 0].item(), traj[b, t, 1].item(), heading[b, t].item(), 4.084, 1.85, 0.5)
            want = any(ego.intersects(polygon(*agents[b, a, t].tolist())) for a in range(5) if valid[b, a, t])
            assert bool(got[b, t]) == want
