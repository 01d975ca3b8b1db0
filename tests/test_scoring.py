"""Tests of the dense safety-aware scorer against a per-pair shapely loop and numbers worked by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
from shapely import affinity
from shapely.geometry import LineString, Point, box

from roxdrive.scenes import Polylines, Scene, SceneError
from roxdrive.scoring import (
    REWARD_TERMS,
    RewardTerms,
    SceneScorer,
    ScorerConfig,
    box_corners,
    box_polygons,
    centering_score,
    clearance,
    comfort_score,
    dense_reward,
    driving_score,
    phi,
    progress_score,
)

RATE = 12.0


def make_scene(T: int, ego_xyyaw=None, agents=(), boundary=(), lanes=(), ego_size=(4.0, 2.0, 1.5)) -> Scene:
    """A tiny Scene; ``agents``: dicts of category, size (l, w), pose [T, 4], optional valid, keyframe [T]."""
    ego_xyyaw = np.zeros((T, 3)) if ego_xyyaw is None else np.asarray(ego_xyyaw, dtype=np.float64)
    pose = np.tile(np.eye(4), (T, 1, 1))
    c, s = np.cos(ego_xyyaw[:, 2]), np.sin(ego_xyyaw[:, 2])
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = c, -s, s, c
    pose[:, 0, 3], pose[:, 1, 3] = ego_xyyaw[:, 0], ego_xyyaw[:, 1]
    A = len(agents)
    return Scene(
        scene_id="test", split="val", source="synthetic", frame_rate=RATE, timestamps=np.arange(T) / RATE,
        ego_pose=pose, ego_size=np.asarray(ego_size, dtype=np.float32), command=np.ones(T, dtype=np.int8),
        agent_id=np.array([f"a{i}" for i in range(A)], dtype=str).reshape(A),
        agent_category=np.array([a["category"] for a in agents], dtype=str).reshape(A),
        agent_size=np.array([[*a["size"], 1.5] for a in agents], dtype=np.float32).reshape(A, 3),
        agent_pose=np.array([a["pose"] for a in agents], dtype=np.float64).reshape(A, T, 4),
        agent_valid=np.array([a.get("valid", np.ones(T, bool)) for a in agents], dtype=bool).reshape(A, T),
        agent_keyframe=np.array([a.get("keyframe", np.zeros(T, bool)) for a in agents],
                                dtype=bool).reshape(A, T),
        map={"boundary": Polylines.from_list(boundary),
             "lane_centerline": Polylines.from_list([lane[0] for lane in lanes]),
             "lane_left": Polylines.from_list([lane[1] for lane in lanes]),
             "lane_right": Polylines.from_list([lane[2] for lane in lanes])},
    )


def static_agent(T, x, y, yaw=0.0, category="car", size=(4.0, 2.0), **kw) -> dict:
    return dict(category=category, size=size, pose=np.tile([x, y, 0.0, yaw], (T, 1)), **kw)


def straight(n, step, y=0.0, x0=0.0) -> np.ndarray:
    """One trajectory [1, n, 3] along +x: point i at x0 + (i + 1) * step."""
    return np.stack([x0 + step * np.arange(1, n + 1), np.full(n, y), np.zeros(n)], axis=-1)[None]


def score(scorer, traj, start_frame=0, start_xyyaw=None, start_speed=None) -> RewardTerms:
    M = len(traj)
    start_xyyaw = np.zeros((M, 3)) if start_xyyaw is None else start_xyyaw
    start_speed = np.zeros(M) if start_speed is None else start_speed
    return scorer.score(traj, start_frame, start_xyyaw, start_speed)


CFG = dict(ego_length=4.0, ego_width=2.0, ego_shift=0.0)


# ---------------------------------------------------------- brute force (independent of the vectorised code)

def ref_box(x, y, yaw, length, width, shift=0.0):
    """Oriented box built with shapely.affinity, independently of box_corners."""
    b = affinity.translate(box(-length / 2, -width / 2, length / 2, width / 2), shift, 0.0)
    return affinity.translate(affinity.rotate(b, yaw, origin=(0, 0), use_radians=True), x, y)


def brute_force(scene, traj, start_frame, length, width, shift):
    """Per point, per agent / boundary loop: contact flags and exact (uncapped) minimum distances [M, n]."""
    M, n, _ = traj.shape
    T = scene.num_frames
    obj_hit, lane_hit = np.zeros((M, n), bool), np.zeros((M, n), bool)
    d_obj, d_lane = np.full((M, n), np.inf), np.full((M, n), np.inf)
    boundaries = [LineString(line) for line in scene.map["boundary"].lines()]
    for m in range(M):
        for i in range(n):
            f = min(start_frame[m] + 1 + i, T - 1)
            ego = ref_box(*traj[m, i], length, width, shift)
            for a in range(scene.num_agents):
                cat = scene.agent_category[a]
                if not scene.agent_valid[a, f] or not (cat in ("car", "truck") or scene.agent_keyframe[a, f]):
                    continue
                x, y, _, yaw = scene.agent_pose[a, f]
                other = ref_box(x, y, yaw, *scene.agent_size[a, :2])
                obj_hit[m, i] |= ego.intersects(other)
                d_obj[m, i] = min(d_obj[m, i], ego.distance(other))
            for line in boundaries:
                lane_hit[m, i] |= ego.intersects(line)
                d_lane[m, i] = min(d_lane[m, i], ego.distance(line))
    return obj_hit, lane_hit, d_obj, d_lane


def brute_centering(scene, centre, radius):
    """Per point, loop over lanes: nearest centerline, then left / right distances; mean over valid points."""
    cl = [LineString(line) for line in scene.map["lane_centerline"].lines()]
    left = [LineString(line) for line in scene.map["lane_left"].lines()]
    right = [LineString(line) for line in scene.map["lane_right"].lines()]
    out = np.full(len(centre), np.nan)
    for m in range(len(centre)):
        vals = []
        for x, y in centre[m]:
            p = Point(x, y)
            j = int(np.argmin([line.distance(p) for line in cl]))
            dl, dr = left[j].distance(p), right[j].distance(p)
            if dl <= radius and dr <= radius:
                vals.append(1 - abs(dl - dr) / (dl + dr + 1e-12))
        if vals:
            out[m] = sum(vals) / len(vals)
    return out


def random_scene(rng, T=30, A=20):
    cats = rng.choice(["car", "truck", "pedestrian", "cyclist", "barrier", "cone"], size=A)
    agents = []
    for a in range(A):
        start, vel = rng.uniform(-25, 25, 2), rng.normal(0, 0.15, 2)
        xy = start + vel * np.arange(T)[:, None]
        yaw = rng.uniform(-np.pi, np.pi) + 0.02 * np.arange(T)
        pose = np.concatenate([xy, np.zeros((T, 1)), yaw[:, None]], axis=1)
        valid = rng.random(T) > 0.15
        keyframe = (np.arange(T) % 6) == rng.integers(6)
        size = (4.5, 1.9) if cats[a] in ("car", "truck") else (rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.0))
        agents.append(dict(category=cats[a], size=size, pose=pose, valid=valid, keyframe=keyframe))
    boundary = [np.cumsum(rng.normal(0, 4, (8, 2)), axis=0) + rng.uniform(-25, 25, 2) for _ in range(5)]
    lanes = []
    for _ in range(4):
        theta, off = rng.uniform(-np.pi, np.pi), rng.uniform(-12, 12, 2)
        u, nrm = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
        centre = off + np.linspace(-30, 30, 7)[:, None] * u
        lanes.append((centre, centre + rng.uniform(1, 3) * nrm, centre - rng.uniform(1, 3) * nrm))
    ego = np.concatenate([np.cumsum(np.full((T, 2), 0.8), axis=0) - 12, np.full((T, 1), np.pi / 4)], axis=1)
    return make_scene(T, ego, agents, boundary, lanes)


def random_trajectories(rng, M, n, T):
    start = np.concatenate([rng.uniform(-25, 25, (M, 2)), rng.uniform(-np.pi, np.pi, (M, 1))], axis=1)
    speed, curv = rng.uniform(0, 1.2, M), rng.normal(0, 0.05, M)
    yaw = start[:, 2:3] + curv[:, None] * np.arange(1, n + 1)
    step = speed[:, None, None] * np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    xy = start[:, None, :2] + np.cumsum(step, axis=1)
    traj = np.concatenate([xy, yaw[..., None]], axis=-1)
    start_frame = rng.integers(0, T, M)  # includes frames near the end: clamping
    return traj, start_frame, start, speed * RATE


@pytest.mark.parametrize("seed", range(5))
def test_matches_brute_force_on_random_scenes(seed):
    rng = np.random.default_rng(seed)
    scene = random_scene(rng)
    traj, start_frame, start, speed = random_trajectories(rng, 16, 12, scene.num_frames)
    cfg = ScorerConfig.inhouse()
    scorer = SceneScorer(scene, cfg)
    got = scorer.score(traj, start_frame, start, speed)
    L, W = scene.ego_size[:2]
    obj_hit, lane_hit, d_obj, d_lane = brute_force(scene, traj, start_frame, L, W, 0.0)
    assert 0 < obj_hit.any(1).sum() < 16 and 0 < lane_hit.any(1).sum() < 16, "random case must mix outcomes"
    np.testing.assert_array_equal(got.is_collision, obj_hit.any(1))
    np.testing.assert_array_equal(got.is_lane_violation, lane_hit.any(1))
    hit = obj_hit | lane_hit
    np.testing.assert_array_equal(got.terminal_index, np.where(hit.any(1), hit.argmax(1), -1))
    for fast, slow in ((got.d_obj, d_obj.min(1)), (got.d_lane, d_lane.min(1))):
        near = slow < cfg.delta_plus
        assert near.any() and (~near).any()
        np.testing.assert_allclose(fast[near], slow[near], atol=1e-6)
        np.testing.assert_array_equal(fast[~near], cfg.delta_plus)
    expected_ctr = brute_centering(scene, traj[..., :2], cfg.centering_radius)
    assert np.isfinite(expected_ctr).any()
    np.testing.assert_allclose(got.q_ctr, expected_ctr, atol=1e-9)


def test_nuscenes_box_matches_brute_force_with_shift():
    rng = np.random.default_rng(7)
    scene = random_scene(rng)
    traj, start_frame, start, speed = random_trajectories(rng, 8, 6, scene.num_frames)
    got = SceneScorer(scene, ScorerConfig.nuscenes()).score(traj, start_frame, start, speed)
    obj_hit, lane_hit, d_obj, d_lane = brute_force(scene, traj, start_frame, 4.084, 1.85, 0.5)
    np.testing.assert_array_equal(got.is_collision, obj_hit.any(1))
    np.testing.assert_array_equal(got.is_lane_violation, lane_hit.any(1))
    np.testing.assert_allclose(got.d_obj, np.minimum(d_obj.min(1), 3.0), atol=1e-6)
    np.testing.assert_allclose(got.d_lane, np.minimum(d_lane.min(1), 3.0), atol=1e-6)
    assert np.isnan(got.q_ctr).all()  # centering is not the nuScenes quality term


# ---------------------------------------------------------------- geometry by hand

def test_box_polygons_corners_and_shift():
    pose = np.array([[1.0, 2.0, np.pi / 2]])
    # heading +y: the centre moves to (1, 2.5), "left" is -x; front-left, rear-left, rear-right, front-right
    expected = [[0, 4.5], [0, 0.5], [2, 0.5], [2, 4.5]]
    np.testing.assert_allclose(box_corners(pose, 4.0, 2.0, shift=0.5)[0], expected, atol=1e-12)
    poly = box_polygons(pose, 4.0, 2.0, shift=0.5)[0]
    assert poly.is_valid and abs(poly.area - 8.0) < 1e-12
    np.testing.assert_allclose(poly.bounds, [0.0, 0.5, 2.0, 4.5], atol=1e-12)
    assert box_polygons(np.zeros((2, 3, 3)), 4.0, 2.0).shape == (2, 3)
    with pytest.raises(ValueError, match="xyyaw"):
        box_polygons(np.zeros((2, 2)), 4.0, 2.0)
    with pytest.raises(ValueError, match="positive"):
        box_polygons(np.zeros((2, 3)), 4.0, 0.0)


def test_clearance_caps_and_flags_contact():
    queries = np.array([box(-1, -1, 1, 1), box(9, -1, 11, 1), box(-1, 3.5, 1, 5.5)])
    lines = np.array([LineString([(-5, 1), (5, 1)]), LineString([(-5, 6), (5, 6)])])
    is_contact, dist = clearance(queries, shapely.STRtree(lines), 3.0)
    np.testing.assert_array_equal(is_contact, [True, False, False])  # the first touches y = 1
    np.testing.assert_array_equal(dist, [0.0, 3.0, 0.5])  # the far one saturates at max_distance
    is_contact, dist = clearance(queries, None, 3.0)
    assert not is_contact.any() and (dist == 3.0).all()


def test_touching_boxes_collide_and_first_index():
    T = 6
    scene = make_scene(T, agents=[static_agent(T, 6.0, 0.0)])  # rear edge at x = 4
    got = score(SceneScorer(scene, ScorerConfig(**CFG)), straight(3, 1.0))  # fronts at 3, 4, 5
    assert got.is_collision[0] and got.is_terminal[0] and got.terminal_index[0] == 1
    assert got.reward[0] == -5.0 and got.d_obj[0] == 0.0 and got.q_obj[0] == 0.0
    got = score(SceneScorer(scene, ScorerConfig(**CFG)), straight(1, 2.0))  # front edge touches the rear edge
    assert got.is_collision[0] and got.terminal_index[0] == 0
    got = score(SceneScorer(scene, ScorerConfig(**CFG)), straight(1, 1.0))
    assert not got.is_collision[0] and got.terminal_index[0] == -1
    np.testing.assert_allclose(got.d_obj, [1.0])


def test_boundary_clearance_thresholds():
    T = 4
    traj = straight(2, 1.0)
    expected = {1.49: 0.0, 2.25: 0.5, 3.01: 1.0}
    for gap, q in expected.items():
        line = np.array([[-20.0, 1.0 + gap], [20.0, 1.0 + gap]])  # ego half width 1
        got = score(SceneScorer(make_scene(T, boundary=[line]), ScorerConfig(**CFG)), traj)
        assert not got.is_lane_violation[0]
        np.testing.assert_allclose(got.q_lane, [q])
        np.testing.assert_allclose(got.d_lane, [min(gap, 3.0)])
    line = np.array([[1.5, -5.0], [1.5, 5.0]])  # crosses the box
    got = score(SceneScorer(make_scene(T, boundary=[line]), ScorerConfig(**CFG)), traj)
    assert got.is_lane_violation[0] and got.is_terminal[0] and got.reward[0] == -5.0 and got.q_lane[0] == 0.0


def test_pedestrian_checked_only_at_keyframes():
    T = 5
    only_frame_2 = np.arange(T) == 2
    traj = np.zeros((1, 3, 3))  # stationary at the origin over frames 1, 2, 3
    for keyframe, category, collides in ((False, "pedestrian", False), (True, "pedestrian", True),
                                         (False, "car", True)):
        ped = static_agent(T, 0.5, 0.0, category=category, size=(0.6, 0.6), valid=only_frame_2,
                           keyframe=only_frame_2 & keyframe)
        got = score(SceneScorer(make_scene(T, agents=[ped]), ScorerConfig(**CFG)), traj)
        assert got.is_collision[0] == collides
        assert got.terminal_index[0] == (1 if collides else -1)
        assert got.d_obj[0] == (0.0 if collides else 3.0)  # an unchecked agent has no clearance either


def test_rotated_box_clears_although_bounding_boxes_overlap():
    T = 3
    scene = make_scene(T, agents=[static_agent(T, 0.0, 0.0, size=(4.0, 2.0))])  # [-2, 2] x [-1, 1]
    traj = np.array([[[3.5, 2.5, np.pi / 4]]])
    ego = box_polygons(traj[0], 4.0, 1.0)[0]
    minx, miny, _, _ = ego.bounds
    assert minx < 2.0 and miny < 1.0  # the axis-aligned bounding boxes overlap
    got = score(SceneScorer(scene, ScorerConfig(ego_length=4.0, ego_width=1.0, ego_shift=0.0)), traj)
    assert not got.is_collision[0]
    # nearest pair: the agent's corner (2, 1) and the middle of the ego's rear edge
    np.testing.assert_allclose(got.d_obj, [1.5 * math.sqrt(2) - 2.0], atol=1e-9)


def test_frames_past_the_scene_end_clamp_to_the_last_frame():
    T = 4
    last_only = np.arange(T) == T - 1
    scene = make_scene(T, agents=[static_agent(T, 0.0, 0.0, valid=last_only)])
    got = score(SceneScorer(scene, ScorerConfig(**CFG)), np.zeros((1, 3, 3)), start_frame=T - 2)
    assert got.is_collision[0] and got.terminal_index[0] == 0  # frames T-1, T, T+1 all read frame T-1


# ---------------------------------------------------------------- terms by hand

def test_phi():
    np.testing.assert_allclose(phi([0.0, 1.49, 1.5, 2.25, 3.0, 3.01], 1.5, 3.0), [0, 0, 0, 0.5, 1, 1])
    with pytest.raises(ValueError, match="delta_plus"):
        phi(1.0, 3.0, 3.0)


def test_progress_score():
    start = np.zeros((6, 2))
    expert = np.array([[10, 0], [10, 0], [10, 0], [3, 4], [0, 0], [0, 0]], dtype=float)
    final = np.array([[6, 3], [-2, 0], [15, 0], [5, 0], [0, 0], [2, 0]], dtype=float)
    # projections 6, -2, 15, 5*0.6 = 3; stationary expert: 1 - |moved| / e_max
    np.testing.assert_allclose(progress_score(final, start, expert, 10.0), [0.6, 0.0, 1.0, 0.3, 1.0, 0.8])


def test_comfort_score():
    xy = np.array([[[1.0, 0], [2.0, 0], [3.5, 0]]])  # speeds at 10 Hz: 10, 10, 15 m/s
    # |10 - 10| + |10 - 10| + |15 - 10| = 5  ->  1 - 5 / (3 * 2.5)
    np.testing.assert_allclose(comfort_score(xy, np.zeros((1, 2)), np.array([10.0]), 10.0, 2.5), [1 / 3])
    np.testing.assert_allclose(comfort_score(xy, np.zeros((1, 2)), np.array([0.0]), 10.0, 2.5), [0.0])


def test_centering_score():
    d_l, d_r = np.array([[1.0, 2.0, 3.0]]), np.array([[1.0, 2.0, 1.0]])
    np.testing.assert_allclose(centering_score(d_l, d_r, np.array([[True, True, True]])), [(1 + 1 + 0.5) / 3])
    np.testing.assert_allclose(centering_score(d_l, d_r, np.array([[True, True, False]])), [1.0])
    assert np.isnan(centering_score(d_l, d_r, np.zeros((1, 3), bool))).all()


def test_dense_reward_renormalises():
    q = np.array([[0.5, 1.0, np.nan], [0.5, 1.0, 0.25], [np.nan, np.nan, np.nan], [0.5, 1.0, 0.25]])
    got = dense_reward(q, np.array([5.0, 3.0, 2.0]), np.array([False, False, False, True]), -5.0)
    np.testing.assert_allclose(got, [5.5 / 8, 6.0 / 10, 0.0, -5.0])


def test_driving_score():
    got = driving_score(np.array([0.6, 0.6]), 1.0, 1.0, 0.5, np.array([True, False]))
    np.testing.assert_allclose(got, [(3 + 3 + 1 + 0.5) / 10, 0.0])


# ---------------------------------------------------------------- step reward by hand

def reward_scene(gap=2.25, ego_half_width=0.925, lanes=(), agents=()):
    """Expert drives +x at 1.5 m/frame; a boundary runs along +x ``gap`` metres beside the ego box."""
    T = 10
    ego = np.stack([1.5 * np.arange(T), np.zeros(T), np.zeros(T)], axis=-1)
    line = np.array([[-50.0, ego_half_width + gap], [50.0, ego_half_width + gap]])
    return make_scene(T, ego, boundary=[line], lanes=lanes, agents=agents)


def test_nuscenes_reward_equals_driving_score_when_safe():
    scorer = SceneScorer(reward_scene(), ScorerConfig.nuscenes())
    # 6 points at 1 m/frame (12 m/s, as the start speed): q_comf = 1; expert endpoint (9, 0): e_prog = 6
    got = score(scorer, straight(6, 1.0), start_speed=np.array([RATE]))
    got_q = [got.q_prog[0], got.q_comf[0], got.q_obj[0], got.q_lane[0]]
    np.testing.assert_allclose(got_q, [0.6, 1.0, 1.0, 0.5])
    np.testing.assert_allclose(got.reward, [(5 * 0.6 + 3 * 1.0 + 2 * 0.75) / 10])
    np.testing.assert_allclose(got.reward, driving_score(got.q_prog, got.q_comf, got.q_obj, got.q_lane, True))


def test_inhouse_gates_progress_and_drops_missing_centering():
    scorer = SceneScorer(reward_scene(ego_half_width=1.0), ScorerConfig.inhouse())  # scene ego 4 x 2
    got = score(scorer, straight(6, 1.0), start_speed=np.array([RATE]))
    np.testing.assert_allclose(got.q_prog, [0.6 * 0.5])  # gated by min(q_obj = 1, q_lane = 0.5)
    assert np.isnan(got.q_ctr[0])  # no lanes: centering unavailable, weights renormalised over 5 + 3
    np.testing.assert_allclose(got.reward, [(5 * 0.3 + 3 * 1.0) / 8])


def test_inhouse_centering_on_the_nearest_lane():
    x = np.array([-50.0, 50.0])

    def lane(centre, left, right):
        return tuple(np.stack([x, [y, y]], 1) for y in (centre, left, right))

    lanes = [lane(50.0, 52.0, 48.0), lane(0.25, 2.0, -1.5), lane(-30.0, -17.0, -43.0)]
    scorer = SceneScorer(reward_scene(gap=10.0, ego_half_width=1.0, lanes=lanes), ScorerConfig.inhouse())
    got = score(scorer, np.concatenate([straight(6, 1.0), straight(6, 1.0, y=-30.0)]),
                start_xyyaw=np.array([[0, 0, 0], [0, -30, 0]], float), start_speed=np.full(2, RATE))
    q_ctr = 1 - 0.5 / 3.5  # d_l = 2, d_r = 1.5
    np.testing.assert_allclose(got.q_ctr[0], q_ctr)
    assert np.isnan(got.q_ctr[1])  # that lane's boundaries are 13 m away: beyond centering_radius
    np.testing.assert_allclose(got.reward[0], (5 * 0.6 + 3 * 1.0 + 2 * q_ctr) / 10)


def test_ablation_switches():
    T = 10
    agent = static_agent(T, 3.0, 0.0)  # overlaps the ego from the first point on
    scene = reward_scene(agents=[agent], ego_half_width=1.0)
    traj, speed = straight(6, 1.0), np.array([RATE])
    full = score(SceneScorer(scene, ScorerConfig(**CFG)), traj, start_speed=speed)
    assert full.is_terminal[0] and full.reward[0] == -5.0
    no_col = score(SceneScorer(scene, ScorerConfig(**CFG, use_collision=False)), traj, start_speed=speed)
    assert no_col.is_collision[0] and not no_col.is_terminal[0] and no_col.terminal_index[0] == -1
    np.testing.assert_allclose(no_col.reward, [(5 * 0.6 + 3 * 1.0 + 2 * 0.5) / 10])  # clearance: q_lane only
    no_quality = score(SceneScorer(scene, ScorerConfig(**CFG, use_collision=False, use_quality=False)), traj,
                       start_speed=speed)
    np.testing.assert_allclose(no_quality.reward, [0.5])  # only clearance is left
    safety_only = ScorerConfig.inhouse(use_collision=False, use_lane=False, use_quality=False)
    nothing = score(SceneScorer(scene, safety_only), traj, start_speed=speed)
    assert not nothing.is_terminal[0] and nothing.reward[0] == 0.0  # no valid term left
    line = np.array([[1.5, -5.0], [1.5, 5.0]])
    crossing = make_scene(T, boundary=[line])
    no_lane = score(SceneScorer(crossing, ScorerConfig(**CFG, use_lane=False)), straight(1, 0.0))
    assert no_lane.is_lane_violation[0] and not no_lane.is_terminal[0] and no_lane.q_lane[0] == 0.0


# ---------------------------------------------------------------- presets, validation

def test_presets():
    assert ScorerConfig.nuscenes() == ScorerConfig()
    nus = ScorerConfig.nuscenes()
    assert (nus.ego_length, nus.ego_width, nus.ego_shift, nus.quality_term, nus.gate_progress) == (
        4.084, 1.85, 0.5, "clearance", False)
    inh = ScorerConfig.inhouse()
    assert (inh.ego_length, inh.ego_width, inh.ego_shift, inh.quality_term, inh.gate_progress) == (
        None, None, 0.0, "centering", True)
    assert (inh.c_fail, inh.delta_minus, inh.delta_plus, inh.e_max, inh.dv_max, inh.centering_radius) == (
        -5.0, 1.5, 3.0, 10.0, 2.5, 12.0)
    assert ScorerConfig.inhouse(e_max=5.0).e_max == 5.0
    # scene ego 5 m long: the in-house front (2.5 m) clears a rear edge at 2.52 m; nuScenes' (2.542 m) hits it
    T = 3
    scene = make_scene(T, agents=[static_agent(T, 4.52, 0.0)], ego_size=(5.0, 2.0, 1.5))
    assert not score(SceneScorer(scene, inh), np.zeros((1, 1, 3))).is_collision[0]
    assert score(SceneScorer(scene, nus), np.zeros((1, 1, 3))).is_collision[0]


def test_config_errors_are_gathered():
    with pytest.raises(ValueError) as err:
        ScorerConfig(delta_minus=3.0, delta_plus=1.5, e_max=0.0, w_prog=-1.0, quality_term="speed")
    for name in ("delta_minus", "e_max", "w_prog", "quality_term"):
        assert name in str(err.value)
    with pytest.raises(ValueError, match="ego_length and ego_width"):
        ScorerConfig(ego_length=None)


def test_score_input_errors():
    T = 4
    scorer = SceneScorer(make_scene(T), ScorerConfig(**CFG))
    ok = dict(traj=np.zeros((2, 3, 3)), start_frame=0, start_xyyaw=np.zeros((2, 3)), start_speed=np.zeros(2))
    bad = [(dict(traj=np.zeros((2, 3))), "traj"), (dict(start_frame=T), "start_frame"),
           (dict(start_frame=0.0), "start_frame"), (dict(start_frame=np.zeros(3, int)), "start_frame"),
           (dict(start_xyyaw=np.zeros((2, 2))), "start_xyyaw"),
           (dict(start_speed=-np.ones(2)), "start_speed"),
           (dict(traj=np.full((2, 3, 3), np.nan)), "traj")]
    for change, name in bad:
        with pytest.raises(ValueError, match=name):
            scorer.score(**{**ok, **change})
    scene = make_scene(T)
    scene.agent_valid = np.zeros((0, T + 1), bool)
    with pytest.raises(SceneError, match="agent_valid"):
        SceneScorer(scene)


def test_empty_batch():
    got = score(SceneScorer(make_scene(4), ScorerConfig.inhouse()), np.zeros((0, 3, 3)))
    assert got.reward.shape == (0,) and got.terminal_index.shape == (0,)


def test_at_fault_rule_hand_cases():
    from roxdrive.scoring import is_agent_behind, is_at_fault_collision

    ego = np.array([0.0, 0.0, 0.0])
    # rear-end (agent straight behind), front, lateral; behind-left at 153.4 deg (inside the 30 deg rear cone)
    # and at 145.0 deg (outside it: a lateral contact)
    agents = np.array([[-5.0, 0.0], [5.0, 0.0], [0.0, 2.0], [-5.0, 2.5], [-5.0, 3.5]])
    assert is_agent_behind(np.broadcast_to(ego, (5, 3)), agents).tolist() == [True, False, False, True, False]
    assert is_at_fault_collision(np.broadcast_to(ego, (5, 3)), np.full(5, 5.0), agents).tolist() == [
        False, True, True, False, True]
    # a stopped ego (<= 0.05 m/s) is never at fault, even hit from the front
    assert is_at_fault_collision(ego, 0.04, np.array([5.0, 0.0])).item() is False
    assert is_at_fault_collision(ego, 0.05, np.array([5.0, 0.0])).item() is False
    assert is_at_fault_collision(ego, 0.06, np.array([5.0, 0.0])).item() is True
    # headings across the +-pi seam and pointing along +y: behind is along the negative heading
    assert is_agent_behind(np.array([10.0, 0.0, np.pi]), np.array([15.0, 0.0])).item() is True
    assert is_agent_behind(np.array([10.0, 0.0, -np.pi + 1e-9]), np.array([15.0, 0.2])).item() is True
    assert is_agent_behind(np.array([0.0, 0.0, np.pi / 2]), np.array([0.0, -6.0])).item() is True
    assert is_agent_behind(np.array([0.0, 0.0, np.pi / 2]), np.array([0.0, 6.0])).item() is False


def test_contacted_agents_on_the_parked_car_scene():
    from closed_loop_scenes import straight_scene

    from roxdrive.scoring import contacted_agents

    scene = straight_scene("parked", car_x=20.0)
    # ego box 4.5 m long centred at x = 16: front bumper at 18.25 > the car's rear at 17.75 -> contact
    assert contacted_agents(scene, np.array([16.0, 0.0, 0.0]), 10, 4.5, 1.9).tolist() == [0]
    # 1 m further back the boxes are 0.5 m apart; beside the car with 2.5 m lateral offset: 0.6 m apart
    assert contacted_agents(scene, np.array([14.5, 0.0, 0.0]), 10, 4.5, 1.9).tolist() == []
    assert contacted_agents(scene, np.array([20.0, 2.5, 0.0]), 10, 4.5, 1.9).tolist() == []


def test_scene_scorers_share_one_scorer_per_scene_and_it_keeps_no_state_between_windows():

    from closed_loop_scenes import straight_scene

    from roxdrive.rollout import scene_scorers

    free, car = straight_scene("free"), straight_scene("car", car_x=30.0)
    scorers = scene_scorers([free, car, free, car], ScorerConfig())
    assert scorers[0] is scorers[2] and scorers[1] is scorers[3] and scorers[0] is not scorers[1]
    xyyaw = car.ego_xyyaw()

    def window(start: int) -> tuple:  # the logged path from ``start``: 24 points, drives into the parked car
        return xyyaw[None, start + 1 : start + 25], np.array([start]), xyyaw[None, start], np.array([5.0])

    scorers[1].score(*window(2))  # a first window through the shared scorer ...
    shared, fresh = scorers[3].score(*window(40)), SceneScorer(car, ScorerConfig()).score(*window(40))
    assert shared.values.keys() == fresh.values.keys() == REWARD_TERMS.keys()
    for name in REWARD_TERMS:  # ... leaves the second one as a scorer of its own scores it
        np.testing.assert_array_equal(getattr(shared, name), getattr(fresh, name))
    np.testing.assert_array_equal(shared.terminal_index, fresh.terminal_index)
    assert bool(shared.is_collision[0])  # the window reaches the car: a real contact compared, not two zeros
