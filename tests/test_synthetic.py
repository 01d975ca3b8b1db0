"""The embedded synthetic world: schema, expert safety (checked here by a plain shapely loop), determinism, mix,
kinematics, splits, resumability."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest
import shapely

from roxdrive.scenes import CATEGORIES, SPLITS, SceneIndex, read_scene, validate_dir
from roxdrive.scenes import synthetic as syn

N_SMALL, N_MIX = 12, 24
RATE = 12.0
# Per-category bounds on speed (m/s) and acceleration magnitude (m/s^2, longitudinal and lateral together).
BOUNDS = {"car": (16.0, 8.0), "truck": (16.0, 8.0), "bus": (16.0, 8.0), "motorcycle": (16.0, 8.0),
          "cyclist": (6.5, 4.0), "pedestrian": (1.85, 1.5)}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    paths = syn.generate_dataset(out, num_scenes=N_SMALL, seed=0)
    return out, paths


@pytest.fixture(scope="module")
def mix():
    return [syn.generate_scene(0, i, syn.scene_split(0, i)) for i in range(N_MIX)]


def _box(x: float, y: float, yaw: float, length: float, width: float) -> shapely.Polygon:
    c, s = math.cos(yaw), math.sin(yaw)
    pts = [(x + c * dx - s * dy, y + s * dx + c * dy)
           for dx, dy in ((length / 2, width / 2), (-length / 2, width / 2), (-length / 2, -width / 2),
                          (length / 2, -width / 2))]
    return shapely.Polygon(pts)


def test_files_validate_and_index(small):
    out, paths = small
    assert validate_dir(out) == []
    assert len(paths) == N_SMALL and all(p.is_file() for p in paths)
    assert len(SceneIndex(out)) == N_SMALL
    scene = read_scene(paths[0])
    assert scene.source == "synthetic" and scene.frame_rate == RATE
    assert scene.num_frames == 240
    np.testing.assert_array_equal(scene.timestamps, np.arange(240) / 12.0)
    np.testing.assert_array_equal(scene.ego_size, np.float32([4.5, 1.9, 1.6]))
    key = scene.agent_keyframe
    assert key[:, ::6].all() and not np.delete(key, np.s_[::6], axis=1).any()
    for layer in ("boundary", "divider", "lane_centerline", "lane_left", "lane_right", "drivable"):
        poly = scene.map[layer]
        assert len(poly) > 0, layer
        for line in poly.lines():
            assert np.linalg.norm(np.diff(line, axis=0), axis=1).max() <= 1.0 + 1e-9, layer
    ring = scene.map["drivable"][0]
    np.testing.assert_allclose(ring[0], ring[-1])
    assert shapely.Polygon(ring).is_valid


def test_expert_never_collides_nor_touches_boundary(small):
    """Brute force: ego box at every frame against every valid agent box and every boundary polyline."""
    for path in small[1]:
        scene = read_scene(path)
        ego = scene.ego_xyyaw()
        length, width = float(scene.ego_size[0]), float(scene.ego_size[1])
        boundaries = [shapely.LineString(line) for line in scene.map["boundary"].lines()]
        worst = math.inf
        for t in range(scene.num_frames):
            box = _box(ego[t, 0], ego[t, 1], ego[t, 2], length, width)
            for line in boundaries:
                assert not box.intersects(line), (scene.scene_id, t)
                worst = min(worst, box.distance(line))
            for a in range(scene.num_agents):
                if not scene.agent_valid[a, t]:
                    continue
                x, y, _, yaw = scene.agent_pose[a, t]
                other = _box(x, y, yaw, float(scene.agent_size[a, 0]), float(scene.agent_size[a, 1]))
                assert not box.intersects(other), (scene.scene_id, t, scene.agent_id[a])
                worst = min(worst, box.distance(other))
        assert worst >= 0.3, (scene.scene_id, worst)


def test_agents_do_not_overlap_each_other(small):
    scene = read_scene(small[1][0])
    for t in range(0, scene.num_frames, 3):
        live = np.flatnonzero(scene.agent_valid[:, t])
        boxes = [_box(*scene.agent_pose[a, t, [0, 1, 3]], *scene.agent_size[a, :2].astype(float)) for a in live]
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                assert not boxes[i].intersects(boxes[j]), (t, scene.agent_id[live[i]], scene.agent_id[live[j]])


def test_deterministic_per_seed():
    a, b = syn.generate_scene(3, 5, "val"), syn.generate_scene(3, 5, "val")
    for key, value in a.to_arrays().items():
        other = b.to_arrays()[key]
        assert value.dtype == other.dtype and value.tobytes() == other.tobytes(), key
    c = syn.generate_scene(4, 5, "val")
    assert not np.array_equal(a.ego_pose, c.ego_pose)


def test_mix_covers_road_types_categories_and_hard_share(mix):
    roads = Counter(syn.parse_scene_id(s.scene_id)["road"] for s in mix)
    assert set(roads) == set(syn.ROAD_TYPES)
    categories = set(np.concatenate([s.agent_category for s in mix]).tolist())
    assert {"car", "truck", "bus", "motorcycle", "cyclist", "pedestrian"} <= categories <= set(CATEGORIES)
    hard = sum(syn.is_hard(s.scene_id) for s in mix) / len(mix)
    assert 0.15 <= hard <= 0.5
    splits = Counter(s.split for s in mix)
    assert set(splits) == set(SPLITS) and splits["train"] > splits["val"]


def test_ego_moves_within_speed_limits(mix):
    moving, stopped = 0, 0
    for scene in mix:
        xyyaw = scene.ego_xyyaw()
        speed = np.linalg.norm(np.diff(xyyaw[:, :2], axis=0), axis=1) * RATE
        assert speed.max() <= 15.0 + 1e-6, scene.scene_id
        moving += speed.mean() > 2.0
        stopped += speed.min() < 0.1
        np.testing.assert_array_equal(scene.ego_pose[:, 2, 3], 0.0)
        # heading follows the motion wherever the ego moves
        step = np.diff(xyyaw[:, :2], axis=0)
        go = speed > 1.0
        heading = np.arctan2(step[go, 1], step[go, 0])
        mid = (xyyaw[:-1, 2] + np.angle(np.exp(1j * (xyyaw[1:, 2] - xyyaw[:-1, 2]))) / 2)[go]
        assert np.abs(np.angle(np.exp(1j * (heading - mid)))).max() < 0.05, scene.scene_id
    assert moving >= 0.8 * len(mix)
    assert stopped >= 1


def test_agent_tracks_are_kinematically_plausible(mix):
    """Finite differences over consecutive valid frames: speed and acceleration bounds; yaw along velocity."""
    dt = 1.0 / RATE
    for scene in mix:
        for a in range(scene.num_agents):
            cat = str(scene.agent_category[a])
            valid = scene.agent_valid[a]
            xy, yaw = scene.agent_pose[a, :, :2], scene.agent_pose[a, :, 3]
            np.testing.assert_allclose(scene.agent_pose[a, :, 2], scene.agent_size[a, 2] / 2, rtol=1e-6)
            vel = np.diff(xy, axis=0) / dt  # (T-1, 2)
            ok_v = valid[1:] & valid[:-1]
            speed = np.linalg.norm(vel, axis=1)
            v_max, a_max = BOUNDS[cat]
            assert speed[ok_v].max(initial=0.0) <= v_max, (scene.scene_id, scene.agent_id[a], cat)
            acc = np.linalg.norm(np.diff(vel, axis=0), axis=1) / dt
            ok_a = ok_v[1:] & ok_v[:-1]
            assert acc[ok_a].max(initial=0.0) <= a_max, (scene.scene_id, scene.agent_id[a], cat)
            moving = ok_v & (speed > 0.5)
            err = np.angle(np.exp(1j * (np.arctan2(vel[:, 1], vel[:, 0]) - yaw[:-1])))[moving]
            assert np.abs(err).max(initial=0.0) < 0.15, (scene.scene_id, scene.agent_id[a], cat)


def test_agents_enter_and_leave(mix):
    partial = sum(int((~s.agent_valid.all(axis=1) & s.agent_valid.any(axis=1)).sum()) for s in mix)
    assert partial > 0


def test_splits_and_attributes_do_not_depend_on_count():
    ids = [syn.scene_id(7, i) for i in range(30)]
    assert ids[:10] == [syn.scene_id(7, i) for i in range(10)]
    assert all(syn.parse_scene_id(x)["index"] == i for i, x in enumerate(ids))
    assert Counter(syn.scene_split(7, i) for i in range(30)).keys() == set(SPLITS)
    assert Counter(syn.scene_split(7, i, (1.0, 0.0, 0.0)) for i in range(30)) == {"train": 30}


def test_resumable(small, monkeypatch):
    out, paths = small
    stamps = [p.stat().st_mtime_ns for p in paths]
    written = []
    monkeypatch.setattr(syn, "write_scene", lambda scene, path: written.append(path))
    assert syn.generate_dataset(out, num_scenes=N_SMALL, seed=0) == paths
    assert written == [] and [p.stat().st_mtime_ns for p in paths] == stamps
    with pytest.raises(ValueError, match="duration_s"):
        syn.generate_dataset(out, num_scenes=N_SMALL, seed=0, duration_s=30.0)


def test_summary(small):
    text = syn.summarize(small[0])
    assert f"{N_SMALL} scenes" in text and f"{N_SMALL * 240} frames" in text
    for word in ("train", "val", "test", "hard scenes", "pedestrian", "car"):
        assert word in text


def test_bad_input_is_named():
    with pytest.raises(ValueError, match="split"):
        syn.generate_scene(0, 0, "dev")
    with pytest.raises(ValueError, match="duration_s"):
        syn.generate_scene(0, 0, "train", duration_s=5.0)
    with pytest.raises(ValueError, match="seed"):
        syn.generate_scene(-1, 0, "train")
    with pytest.raises(ValueError, match="split_fractions"):
        syn.generate_dataset("/nonexistent", 2, split_fractions=(0.5, 0.1, 0.1))
    with pytest.raises(ValueError, match="scene_id"):
        syn.is_hard("scene-0001")
    assert syn.is_hard("synth-s0-00012-narrow-hard") and not syn.is_hard("synth-s0-00012-narrow-easy")


def python_idm(path, s_init, v_init, v_des, length, p, obstacles, dt):
    """The IDM time loop in plain Python floats (the implementation ``syn._idm_kernel`` replaced)."""
    half = length / 2
    ahead = [(o.rear.tolist(), o.speed.tolist(), o.active.tolist()) for o in obstacles if o.rear[0] > s_init + half]
    env, step, last = path.v_env.tolist(), path.step, len(path.v_env) - 1
    s, v, s_out, v_out = s_init, v_init, [s_init], [v_init]
    root = 2 * math.sqrt(p.a * p.b)
    for t in range(len(v_des) - 1):
        front = s + half
        gap, v_lead = math.inf, 0.0
        for rear, speed, active in ahead:
            if active[t] and rear[t] > front - 3.0 and rear[t] - front < gap:
                gap, v_lead = rear[t] - front, speed[t]
        v_free = max(min(v_des[t], env[min(max(int(s / step), 0), last)]), 0.01)
        acc = p.a * (1.0 - (v / v_free) ** 4)
        if gap < math.inf:
            acc -= p.a * ((p.s0 + max(0.0, v * p.th + v * (v - v_lead) / root)) / max(gap, 0.05)) ** 2
        v_new = max(v + min(max(acc, -p.b_max), p.a) * dt, 0.0)
        s += 0.5 * (v + v_new) * dt
        v = v_new
        s_out.append(s)
        v_out.append(v)
    return np.array(s_out), np.array(v_out)


def test_compiled_idm_equals_the_python_loop_bit_for_bit():
    """Random drivers behind random leaders (stopping, appearing, crossing), on a curved path with a speed
    envelope: the compiled ``_idm_drive`` gives the plain Python loop's arc lengths and speeds exactly."""
    rng = np.random.default_rng(3)
    xs = np.linspace(0.0, 300.0, 61)
    path = syn._Path(np.stack([xs, 8.0 * np.sin(xs / 40.0)], axis=1))
    T, dt = 240, 1 / RATE
    braked = 0
    for _ in range(40):
        p = syn._IDM(a=rng.uniform(1, 2.5), b=rng.uniform(1.5, 3), th=rng.uniform(0.8, 2), s0=rng.uniform(1, 3),
                     b_max=rng.uniform(4, 8))
        obstacles = []
        for _ in range(rng.integers(0, 4)):
            rear = rng.uniform(10, 120) + np.cumsum(np.maximum(rng.normal(4, 6, T), 0.0)) * dt
            obstacles.append(syn._Obstacle(rear=rear, speed=np.gradient(rear) / dt, active=rng.random(T) < 0.9))
        v_des = np.clip(rng.uniform(5, 14) + np.cumsum(rng.normal(0, 0.3, T)), 0.0, 20.0)
        args = (path, float(rng.uniform(0, 20)), float(rng.uniform(0, 12)), v_des, 4.5, p, obstacles, dt)
        s, v = syn._idm_drive(*args)
        s_ref, v_ref = python_idm(*args)
        assert s.tobytes() == s_ref.tobytes() and v.tobytes() == v_ref.tobytes()
        braked += bool((np.diff(v) < -2.0 * dt).any())
    assert braked >= 10  # leaders made many drivers brake: the gap term was exercised
