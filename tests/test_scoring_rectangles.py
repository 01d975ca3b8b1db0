"""The scorer's rectangle path (separating-axis contacts, exact rectangle distances, grid candidates) against
the per-pair shapely loop of test_scoring: dense scenes, exact contacts, near misses, at-fault verdicts."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from shapely.geometry import LineString, Point
from test_scoring import (
    CFG,
    RATE,
    brute_force,
    make_scene,
    random_scene,
    random_trajectories,
    ref_box,
    static_agent,
)

from roxdrive.scenes import Polylines
from roxdrive.scoring import (
    SceneScorer,
    ScorerConfig,
    box_box_clearance,
    box_segment_clearance,
    comfort_score,
    contacted_agents,
    is_at_fault_collision,
    phi,
    progress_score,
)


def with_hand_cases(scene, agents, boundary):
    """``scene`` with the static ``agents`` (dicts as in make_scene) and ``boundary`` polylines added."""
    extra = make_scene(scene.num_frames, agents=agents, boundary=boundary)
    joined = {name: np.concatenate([getattr(scene, name), getattr(extra, name)])
              for name in ("agent_category", "agent_size", "agent_pose", "agent_valid", "agent_keyframe")}
    agent_id = np.array([f"a{i}" for i in range(scene.num_agents + extra.num_agents)])
    lines = scene.map["boundary"].lines() + extra.map["boundary"].lines()
    return replace(scene, agent_id=agent_id, **joined, map={**scene.map, "boundary": Polylines.from_list(lines)})


# hand cases at x >= 100, away from the random clutter; ego box 4 x 2 (half 2 x 1) at yaw 0, cars 4 x 2.
# name: (first point, step along +x per frame, terminal index, at fault)
HAND = {
    "front, moving": ((101.0, 0.0), 1.0, 3, True),  # the front edge 103 + i meets the car's rear edge at 106
    "rear-end": ((111.0, 20.0), 1.0, 0, False),  # the rear edge 109 + i meets a car's front edge at 109
    "corner, moving": ((121.0, 40.0), 1.0, 2, True),  # front-left corner (123 + i, 41) meets (125, 41)
    "stopped": ((131.0, 60.0), 0.0, 0, False),  # edge to edge, standing still
    "2^-20 m apart": ((141.0, 80.0), 0.0, -1, None),
    "boundary along the left edge": ((151.0, 100.0), 1.0, 0, None),
    "beyond delta_plus": ((161.0, 120.0), 0.0, -1, None),
}
HAND_AGENTS = [(108.0, 0.0), (107.0, 20.0), (127.0, 42.0), (135.0, 60.0), (145.0 + 2.0 ** -20, 80.0),
               (168.5, 120.0)]  # centres; the last is 3.5 m ahead of its ego box
HAND_BOUNDARY = np.array([[140.0, 101.0], [170.0, 101.0]])


def test_rectangle_path_matches_per_pair_shapely_on_a_dense_scene():
    """SceneScorer equals the per-pair shapely loop on a dense random scene (40 agents) plus hand-placed boxes
    that touch exactly (edge to edge, corner to corner, a boundary along an edge), miss by 2^-20 m or lie
    beyond delta_plus; every reward term follows, and the at-fault verdicts of the terminal contacts
    (contacted_agents, is_at_fault_collision) equal those of the shapely contacts. Tolerance: contact flags
    and terminal indices exact, distances 1e-9 m, reward terms 1e-12."""
    rng = np.random.default_rng(14)
    n, T, R = 6, 20, 16  # points, frames, random trajectories
    scene = with_hand_cases(random_scene(rng, T=T, A=40), [static_agent(T, x, y) for x, y in HAND_AGENTS],
                            [HAND_BOUNDARY])
    traj, start_frame, start, speed = random_trajectories(rng, R, n, T)
    first = np.array([p for p, _, _, _ in HAND.values()])  # (H, 2)
    step = np.array([s for _, s, _, _ in HAND.values()])  # (H,)
    hand = np.zeros((len(HAND), n, 3))
    hand[..., 0], hand[..., 1] = first[:, :1] + step[:, None] * np.arange(n), first[:, 1:]
    traj = np.concatenate([traj, hand])
    start_frame = np.concatenate([start_frame, np.zeros(len(HAND), dtype=np.int64)])
    start = np.concatenate([start, hand[:, 0] - step[:, None] * [1.0, 0.0, 0.0]])
    speed = np.concatenate([speed, step * RATE])
    cfg = ScorerConfig(**CFG)
    got = SceneScorer(scene, cfg).score(traj, start_frame, start, speed)

    obj_hit, lane_hit, d_obj, d_lane = brute_force(scene, traj, start_frame, 4.0, 2.0, 0.0)  # (M, n) each
    hit = obj_hit | lane_hit
    np.testing.assert_array_equal(got.is_collision, obj_hit.any(1))
    np.testing.assert_array_equal(got.is_lane_violation, lane_hit.any(1))
    np.testing.assert_array_equal(got.terminal_index, np.where(hit.any(1), hit.argmax(1), -1))
    np.testing.assert_array_equal(got.terminal_index[R:], [index for _, _, index, _ in HAND.values()])
    assert 0 < got.is_collision[:R].sum() < R, "the random part must mix outcomes"
    for fast, slow in ((got.d_obj, d_obj.min(1)), (got.d_lane, d_lane.min(1))):
        np.testing.assert_allclose(fast, np.minimum(slow, cfg.delta_plus), rtol=0, atol=1e-9)
    names = list(HAND)
    assert got.d_obj[R + names.index("2^-20 m apart")] == pytest.approx(2.0 ** -20, abs=1e-12)
    assert got.d_obj[R + names.index("beyond delta_plus")] == cfg.delta_plus
    q_obj = phi(np.minimum(d_obj.min(1), cfg.delta_plus), cfg.delta_minus, cfg.delta_plus)
    q_lane = phi(np.minimum(d_lane.min(1), cfg.delta_plus), cfg.delta_minus, cfg.delta_plus)
    expert_xy = scene.ego_xyyaw()[np.minimum(start_frame + n, T - 1), :2]
    q_prog = progress_score(traj[:, -1, :2], start[:, :2], expert_xy, cfg.e_max)
    q_comf = comfort_score(traj[..., :2], start[:, :2], speed, RATE, cfg.dv_max)
    reward = np.where(hit.any(1), cfg.c_fail, (5 * q_prog + 3 * q_comf + (q_obj + q_lane)) / 10)
    for name, expected in (("q_obj", q_obj), ("q_lane", q_lane), ("q_prog", q_prog), ("q_comf", q_comf),
                           ("reward", reward)):
        np.testing.assert_allclose(getattr(got, name), expected, rtol=0, atol=1e-12, err_msg=name)

    # at fault (evaluation.at_fault_collisions): the agents touching the terminal point, against shapely's
    checked_category = np.isin(scene.agent_category, ["car", "truck"])
    verdicts = {}
    for m in np.nonzero(got.is_collision)[0]:
        point = got.terminal_index[m]
        frame = min(start_frame[m] + 1 + point, T - 1)
        contacted = contacted_agents(scene, traj[m, point], frame, 4.0, 2.0)
        ego = ref_box(*traj[m, point], 4.0, 2.0)
        checked = np.nonzero(scene.agent_valid[:, frame] & (checked_category | scene.agent_keyframe[:, frame]))[0]
        expected = [a for a in checked
                    if ego.intersects(ref_box(*scene.agent_pose[a, frame, [0, 1, 3]], *scene.agent_size[a, :2]))]
        np.testing.assert_array_equal(contacted, expected)
        previous = traj[m, point - 1] if point > 0 else start[m]
        moved = np.linalg.norm(traj[m, point, :2] - previous[:2]) * RATE
        verdicts[m] = bool(is_at_fault_collision(np.broadcast_to(traj[m, point], (len(contacted), 3)),
                                                 np.full(len(contacted), moved),
                                                 scene.agent_pose[contacted, frame, :2]).any())
    for h, (name, (_, _, _, at_fault)) in enumerate(HAND.items()):
        assert verdicts.get(R + h) == at_fault, name


def test_box_clearances_match_shapely_per_pair():
    """box_box_clearance and box_segment_clearance against shapely on random pairs of boxes and of boxes and
    segments (zero-length ones included), with exact edge-to-edge, corner-to-corner and edge-on-segment
    contacts and a 2^-20 m miss."""
    rng = np.random.default_rng(3)
    N, shift = 400, 0.5
    pose = np.concatenate([rng.uniform(-4, 4, (N, 2)), rng.uniform(-np.pi, np.pi, (N, 1))], axis=1)
    size = rng.uniform(0.3, 5.0, (N, 2))
    pose[:4], size[:4] = [-shift, 0.0, 0.0], [4.0, 2.0]  # the first 4: a 4 x 2 box centred at the origin
    polys = [ref_box(*p, *s, shift) for p, s in zip(pose, size, strict=True)]

    other = np.concatenate([rng.uniform(-4, 4, (N, 2)), rng.uniform(-np.pi, np.pi, (N, 1))], axis=1)
    other_size = rng.uniform(0.3, 5.0, (N, 2))
    other[:4], other_size[:4] = [[4.0, 0.0, 0.0], [4.0, 2.0, 0.0], [0.0, 2.0, 0.0], [4.0 + 2.0 ** -20, 0.0, 0.0]], [4.0, 2.0]
    hit, dist = box_box_clearance(pose, size[:, 0], size[:, 1], shift, other, other_size[:, 0], other_size[:, 1])
    others = [ref_box(*p, *s) for p, s in zip(other, other_size, strict=True)]
    np.testing.assert_array_equal(hit, [a.intersects(b) for a, b in zip(polys, others, strict=True)])
    np.testing.assert_allclose(dist, [a.distance(b) for a, b in zip(polys, others, strict=True)], rtol=0, atol=1e-9)
    assert hit[:3].all() and not hit[3] and dist[3] == pytest.approx(2.0 ** -20, abs=1e-12)
    assert 0.2 < hit.mean() < 0.8

    start, end = rng.uniform(-6, 6, (N, 2)), rng.uniform(-6, 6, (N, 2))
    end[-5:] = start[-5:]  # points
    start[:3] = [[-5.0, 1.0], [2.0, -3.0], [2.0 + 2.0 ** -20, -3.0]]
    end[:3] = [[5.0, 1.0], [2.0, 3.0], [2.0 + 2.0 ** -20, 3.0]]
    hit, dist = box_segment_clearance(pose, size[:, 0], size[:, 1], shift, start, end)
    lines = [LineString([a, b]) if (a != b).any() else Point(a) for a, b in zip(start, end, strict=True)]
    np.testing.assert_array_equal(hit, [a.intersects(b) for a, b in zip(polys, lines, strict=True)])
    np.testing.assert_allclose(dist, [a.distance(b) for a, b in zip(polys, lines, strict=True)], rtol=0, atol=1e-9)
    assert hit[:2].all() and not hit[2] and dist[2] == pytest.approx(2.0 ** -20, abs=1e-12)
    assert 0.2 < hit.mean() < 0.8
