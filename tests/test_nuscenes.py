"""nuScenes -> canonical scenes: geometry helpers, the converter on a fixture in the official layout."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np
import pytest
import shapely
from nuscenes_fixture import (
    CAMERA_OFFSET_US,
    FRONT_TRANSLATION,
    INTRINSIC,
    KEY_EVERY,
    LEAD,
    SAMPLE_OFFSET_US,
    SPEED,
    TURN_RADIUS,
    build_nuscenes,
)

from roxdrive.scenes import SceneIndex, read_scene, validate_dir
from roxdrive.scenes.nuscenes import (
    CAMERAS,
    MINI_TRAIN_SCENES,
    MINI_VAL_SCENES,
    TRAIN_SCENES,
    VAL_SCENES,
    NuScenesError,
    arcline_to_polyline,
    canonical_category,
    convert,
    interpolate_track,
    nearest_indices,
    official_split,
    quaternion_to_matrix,
    quaternion_yaw,
    slerp,
)

KEYFRAMES = 11
T = KEY_EVERY * (KEYFRAMES - 1) + 1  # CAM_FRONT frames from the first to the last keyframe


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("nuscenes")
    fx = build_nuscenes(root / "data", keyframes=KEYFRAMES)
    out = root / "out"
    written = convert(fx.root, version="v1.0-mini", out=out, workers=0, progress=False)
    return fx, out, written


def _scene(out: Path, name: str):
    return read_scene(out / "scenes" / f"{name}.npz", root=out)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------------ geometry
def _hamilton(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def test_quaternion_to_matrix_hand_values_and_hamilton_product():
    s = math.sqrt(0.5)
    np.testing.assert_allclose(quaternion_to_matrix([s, 0, 0, s]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    # nuScenes CAM_FRONT: camera z -> ego x, camera x -> ego -y, camera y -> ego -z
    np.testing.assert_allclose(quaternion_to_matrix([0.5, -0.5, 0.5, -0.5]), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]],
                               atol=1e-12)
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    v = rng.normal(size=(5, 3))
    R = quaternion_to_matrix(q)  # batched
    for i in range(5):
        conj = q[i] * [1, -1, -1, -1]
        rotated = _hamilton(_hamilton(q[i], np.r_[0.0, v[i]]), conj)[1:]  # q v q*
        np.testing.assert_allclose(R[i] @ v[i], rotated, atol=1e-12)


def test_yaw_and_slerp_across_the_seam():
    def q(yaw):
        return np.array([math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)])

    np.testing.assert_allclose(quaternion_yaw(np.stack([q(0.3), -q(0.3), q(math.pi)])), [0.3, 0.3, -math.pi],
                               atol=1e-12)
    s = math.sqrt(0.5)
    np.testing.assert_allclose(slerp([1, 0, 0, 0], [s, 0, 0, s], 0.5), q(math.pi / 4), atol=1e-12)
    # pi - 0.1 -> -pi + 0.1 (stored with opposite quaternion signs): the short way passes through pi
    f = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
    yaw = quaternion_yaw(slerp(q(math.pi - 0.1)[None], q(-math.pi + 0.1)[None], f))
    np.testing.assert_allclose(_wrap(yaw - (math.pi - 0.1 + 0.2 * f)), 0, atol=1e-12)
    assert np.all((yaw >= -math.pi) & (yaw < math.pi))


def test_interpolate_track_on_the_sample_clock_hand_numbers():
    """Annotations at sample times 0.12 s / 0.30 s on frames 1 / 4; frames at their own (camera) times."""
    def q(yaw):
        return [math.cos(yaw / 2), 0, 0, math.sin(yaw / 2)]

    t = np.array([0.0, 0.10, 0.20, 0.305, 0.33, 0.5])
    pose, valid = interpolate_track([0.12, 0.30], [1, 4], [[0, 0, 0], [9, 18, 3]],
                                    [q(math.pi - 0.1), q(-math.pi + 0.1)], t)
    assert valid.tolist() == [False, True, True, True, True, False]  # first..last annotated frame
    np.testing.assert_allclose(pose[[0, 5]], 0)
    f = (0.20 - 0.12) / 0.18  # frame 2: 4/9 of the way on the sample clock
    np.testing.assert_allclose(pose[2, :3], [9 * f, 18 * f, 3 * f], atol=1e-12)
    assert _wrap(pose[2, 3] - (math.pi - 0.1 + 0.2 * f)) == pytest.approx(0, abs=1e-12)
    # frame 1's camera time is before its sample, frame 4's after: both carry their annotation unchanged
    np.testing.assert_allclose(pose[1], [0, 0, 0, math.pi - 0.1], atol=1e-12)
    np.testing.assert_allclose(pose[4], [9, 18, 3, -math.pi + 0.1], atol=1e-12)
    np.testing.assert_allclose(pose[3], pose[4], atol=1e-12)  # a sweep past the next sample time: clamped
    single, ok = interpolate_track([0.2], [2], [[1, 2, 3]], [q(0.5)], t)
    assert ok.tolist() == [False, False, True, False, False, False]
    np.testing.assert_allclose(single[2], [1, 2, 3, 0.5], atol=1e-12)
    with pytest.raises(ValueError, match="knot_frame"):
        interpolate_track([0.1, 0.2], [3, 1], [[0, 0, 0]] * 2, [q(0)] * 2, t)


def test_nearest_indices_brute_force():
    rng = np.random.default_rng(1)
    times = np.sort(rng.choice(10_000, 40, replace=False))
    ref = rng.integers(-500, 10_500, 200)
    brute = [int(np.argmin(np.abs(times - r))) for r in ref]
    np.testing.assert_array_equal(nearest_indices(ref, times), brute)
    np.testing.assert_array_equal(nearest_indices(ref[:3], times[:1]), [0, 0, 0])


def test_arcline_left_quarter_then_straight_and_right_semicircle():
    # left arc r = 10 from the origin heading +x: centre (0, 10), quarter turn ends at (10, 10) heading +y
    pts = arcline_to_polyline(dict(start_pose=[0, 0, 0], shape="LSR", radius=10.0,
                                   segment_length=[5 * math.pi, 5.0, 0.0]), resolution_m=0.5)
    np.testing.assert_allclose(pts[0], [0, 0], atol=1e-12)
    np.testing.assert_allclose(pts[-1], [10, 15], atol=1e-9)
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    on_arc = s < 5 * math.pi - 1e-6
    np.testing.assert_allclose(np.linalg.norm(pts[on_arc] - [0, 10], axis=1), 10, atol=1e-9)
    np.testing.assert_allclose(pts[~on_arc, 0], 10, atol=1e-9)
    assert np.diff(pts, axis=0).__abs__().max() <= 0.5 + 1e-9
    # right turns r = 5 from heading +y: semicircle about (5, 0) ending at (10, 0)
    pts = arcline_to_polyline(dict(start_pose=[0, 0, math.pi / 2], shape="RSR", radius=5.0,
                                   segment_length=[2.5 * math.pi, 0.0, 2.5 * math.pi]))
    np.testing.assert_allclose(np.linalg.norm(pts - [5, 0], axis=1), 5, atol=1e-9)
    np.testing.assert_allclose(pts[-1], [10, 0], atol=1e-9)
    assert pts[:, 1].max() == pytest.approx(5.0, abs=0.01)


def test_category_map():
    expected = {
        "vehicle.car": "car", "vehicle.truck": "truck", "vehicle.trailer": "truck", "vehicle.construction": "truck",
        "vehicle.bus.bendy": "bus", "vehicle.bus.rigid": "bus", "human.pedestrian.adult": "pedestrian",
        "human.pedestrian.child": "pedestrian", "human.pedestrian.construction_worker": "pedestrian",
        "human.pedestrian.police_officer": "pedestrian", "human.pedestrian.stroller": "pedestrian",
        "vehicle.bicycle": "cyclist", "vehicle.motorcycle": "motorcycle", "movable_object.barrier": "barrier",
        "movable_object.trafficcone": "cone", "vehicle.emergency.ambulance": "other",
        "vehicle.emergency.police": "other", "animal": "other", "movable_object.debris": "other",
        "movable_object.pushable_pullable": "other", "static_object.bicycle_rack": "other",
        "vehicle.cart": "other",
    }
    assert {k: canonical_category(k) for k in expected} == expected


def test_official_splits():
    assert len(TRAIN_SCENES) == 700 and len(VAL_SCENES) == 150
    assert not set(TRAIN_SCENES) & set(VAL_SCENES)
    assert set(MINI_TRAIN_SCENES) | set(MINI_VAL_SCENES) <= set(TRAIN_SCENES) | set(VAL_SCENES)
    full, mini = official_split("v1.0-trainval"), official_split("v1.0-mini")
    assert (full["scene-0061"], full["scene-0103"], full["scene-0553"]) == ("train", "val", "val")
    assert (mini["scene-0061"], mini["scene-0103"], mini["scene-0553"]) == ("train", "val", "train")
    with pytest.raises(ValueError, match="version"):
        official_split("v1.0-test")


# ----------------------------------------------------------------------------------------- converter
def test_timeline_ego_and_cameras(converted):
    fx, out, written = converted
    assert written == ["scene-0061", "scene-0103", "scene-0553"]
    for name, sc in fx.scenes.items():
        scene = _scene(out, name)
        front = np.array(sc.cam_us["CAM_FRONT"][LEAD:], dtype=np.int64)  # leading sweeps dropped
        assert scene.num_frames == T and scene.frame_rate == 12.0
        np.testing.assert_allclose(scene.timestamps, (front - front[0]) / 1e6, atol=1e-9)
        for t in (0, 7, T - 1):
            s = SPEED * (front[t] - front[0]) / 1e6
            a = s / TURN_RADIUS
            x, y, yaw = {"straight": (s, 0, 0), "left": (TURN_RADIUS * math.sin(a), TURN_RADIUS * (1 - math.cos(a)), a),
                         "right": (TURN_RADIUS * math.sin(a), -TURN_RADIUS * (1 - math.cos(a)), -a)}[sc.motion]
            c, n = math.cos(yaw), math.sin(yaw)
            np.testing.assert_allclose(scene.ego_pose[t], [[c, -n, 0, x], [n, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]],
                                       atol=1e-9)
        assert scene.camera_name.tolist() == list(CAMERAS)
        np.testing.assert_allclose(scene.camera_extrinsics[0], [[0, 0, 1, FRONT_TRANSLATION[0]], [-1, 0, 0, 0],
                                                                [0, -1, 0, FRONT_TRANSLATION[2]], [0, 0, 0, 1]],
                                   atol=1e-12)
        np.testing.assert_allclose(scene.camera_intrinsics[3], INTRINSIC)
        assert scene.camera_hw.tolist() == [[9, 16]] * 6
        for c, ch in enumerate(CAMERAS):
            us = np.array(sc.cam_us[ch])
            nearest = [int(np.argmin(np.abs(us - f))) for f in front]
            assert scene.camera_image[c].tolist() == [sc.cam_files[ch][i] for i in nearest]
        back = CAMERAS.index("CAM_BACK")
        gap = sc.dropped_back - LEAD  # CAM_BACK (+25 ms) misses this sweep: the earlier one is nearer
        assert scene.camera_image[back, gap] == sc.cam_files["CAM_BACK"][sc.dropped_back - 1]
        assert CAMERA_OFFSET_US["CAM_BACK"] > 0


def test_interpolated_box_across_the_yaw_seam(converted):
    fx, out, _ = converted
    scene = _scene(out, "scene-0061")
    sc = fx.scenes["scene-0061"]
    front = np.array(sc.cam_us["CAM_FRONT"][LEAD:], dtype=np.int64)
    a = scene.agent_id.tolist().index("0061-seam")
    k0, k1 = 3 * KEY_EVERY, 4 * KEY_EVERY  # frames of keyframes 3 and 4
    s0, s1 = sc.sample_us[3], sc.sample_us[4]  # their samples: 14 ms before / 20 ms after the camera
    assert (s0 - front[k0], s1 - front[k1]) == (SAMPLE_OFFSET_US[1], SAMPLE_OFFSET_US[0]) == (-14000, 20000)
    for j in (k0 + 2, k0 + 4):
        f = (front[j] - s0) / (s1 - s0)  # the frame's camera time on the sample clock
        # keyframe 3: centre (36, -2.5, 1), yaw pi - 0.1; keyframe 4: centre (38, -2, 1), yaw -pi + 0.1
        np.testing.assert_allclose(scene.agent_pose[a, j, :3], [36 + 2 * f, -2.5 + 0.5 * f, 1.0], atol=1e-9)
        assert _wrap(scene.agent_pose[a, j, 3] - (math.pi - 0.1 + 0.2 * f)) == pytest.approx(0, abs=1e-9)
        camera_clock = (front[j] - front[k0]) / (front[k1] - front[k0])  # the knots put on the camera clock
        assert abs(2 * (f - camera_clock)) > 5e-3  # ... would be off by more than 5 mm
    assert scene.agent_pose[a, k0 + 2, 3] > 3.0 and scene.agent_pose[a, k0 + 4, 3] < -3.0
    np.testing.assert_allclose(scene.agent_size[a], [7.0, 2.5, 3.0])  # nuScenes (w, l, h) -> (l, w, h)
    assert scene.agent_category[a] == "truck"


def test_keyframes_validity_and_categories(converted):
    fx, out, _ = converted
    scene = _scene(out, "scene-0061")
    ids = scene.agent_id.tolist()
    for tr in fx.scenes["scene-0061"].tracks:
        a = ids.index(tr.token)
        frames = [KEY_EVERY * k for k in tr.keyframes]
        assert np.flatnonzero(scene.agent_keyframe[a]).tolist() == frames
        assert np.flatnonzero(scene.agent_valid[a]).tolist() == list(range(frames[0], frames[-1] + 1))
        assert np.all(scene.agent_pose[a, ~scene.agent_valid[a]] == 0)
        for k, t in zip(tr.keyframes, frames, strict=True):  # annotated frames carry the annotation
            np.testing.assert_allclose(scene.agent_pose[a, t, :3], tr.centre(k), atol=1e-9)
    ped = ids.index("0061-ped")  # enters at keyframe 2 and leaves after keyframe 5
    assert not scene.agent_valid[ped, : 2 * KEY_EVERY].any() and not scene.agent_valid[ped, 5 * KEY_EVERY + 1 :].any()
    # ... and is valid exactly on both, though the first camera time is before its sample and the last after
    sc = fx.scenes["scene-0061"]
    front = sc.cam_us["CAM_FRONT"][LEAD:]
    assert front[2 * KEY_EVERY] < sc.sample_us[2] and front[5 * KEY_EVERY] > sc.sample_us[5]
    assert scene.agent_valid[ped, 2 * KEY_EVERY] and scene.agent_valid[ped, 5 * KEY_EVERY]
    assert dict(zip(ids, scene.agent_category.tolist(), strict=True)) == {
        "0061-car": "car", "0061-seam": "truck", "0061-ped": "pedestrian", "0061-cone": "cone",
        "0061-police": "other"}


def test_boundary_polylines_are_the_surface_rings(converted, tmp_path):
    fx, out, _ = converted
    scene = _scene(out, "scene-0061")
    x_end = scene.ego_pose[-1, 0, 3]  # ego drives along y = 0 from x = 0 to x_end
    # union of road_segment [-50, 250] x [-10, 10] (hole [50, 60] x [-2, 2]) and lane [80, 300] x [-4, 4],
    # clipped to 80 m around the path: the cut adds no boundary of its own
    cut = x_end + math.sqrt(80**2 - 10**2)
    exterior = shapely.LineString([(cut, -10), (-50, -10), (-50, 10), (cut, 10)])
    hole = shapely.LinearRing([(50, -2), (60, -2), (60, 2), (50, 2)])
    lines = shapely.MultiLineString(scene.map["boundary"].lines())
    assert lines.length == pytest.approx(exterior.length + hole.length, abs=0.1)
    assert shapely.hausdorff_distance(lines, shapely.union(exterior, hole)) < 0.05
    # dividers: lane divider on y = 0 cut at x_end + 80; road divider on y = 6 cut at x_end + sqrt(80^2 - 6^2)
    div = sorted(scene.map["divider"].lines(), key=lambda d: d[0, 1])
    np.testing.assert_allclose(div[0][[0, -1]], [[0, 0], [x_end + 80, 0]], atol=1e-6)
    np.testing.assert_allclose(div[1][[0, -1]], [[-50, 6], [x_end + math.sqrt(80**2 - 36), 6]], atol=0.05)
    # one lane with a centerline and both dividers (the divider-less lane is left out), oriented along +x
    assert len(scene.map["lane_centerline"]) == len(scene.map["lane_left"]) == len(scene.map["lane_right"]) == 1
    cl = scene.map["lane_centerline"][0]
    np.testing.assert_allclose(cl[[0, -1]], [[80, 0], [300, 0]], atol=1e-9)
    np.testing.assert_allclose(scene.map["lane_left"][0], [[80, 4], [190, 4], [300, 4]])
    np.testing.assert_allclose(scene.map["lane_right"][0], [[80, -4], [300, -4]])
    # drivable: closed rings of the clipped surface
    rings = scene.map["drivable"].lines()
    assert all(np.allclose(r[0], r[-1]) for r in rings)
    # x <= x_end: the 20 m wide road minus the hole; beyond: the strip |y| <= 10 of a disc of radius 80
    cap = 10 * math.sqrt(80**2 - 10**2) + 80**2 * math.asin(10 / 80)  # integral of 2 sqrt(80^2 - y^2) over y in [0, 10]
    area = 20 * (x_end + 50) - 4 * 10 + cap
    assert shapely.Polygon(rings[0], rings[1:]).area == pytest.approx(area, rel=1e-3)
    # the v1.0 map of boston-seaport has no arcline paths: no lanes, all three layers empty
    assert len(_scene(out, "scene-0103").map["lane_centerline"]) == 0

    # uncropped: the exact rings; drivable_area as the surface: its rectangle
    for surface, length in (("road_lane", 740 + 28), ("drivable_area", 2 * (370 + 24))):
        wide = tmp_path / surface
        convert(fx.root, version="v1.0-mini", out=wide, workers=0, map_radius_m=1000.0, surface=surface,
                progress=False)
        m = _scene(wide, "scene-0061").map
        assert shapely.MultiLineString(m["boundary"].lines()).length == pytest.approx(length, abs=1e-9)
    exact = shapely.union(shapely.LinearRing([(-50, -10), (250, -10), (250, -4), (300, -4), (300, 4), (250, 4),
                                              (250, 10), (-50, 10)]), hole)
    got = shapely.MultiLineString(_scene(tmp_path / "road_lane", "scene-0061").map["boundary"].lines())
    assert shapely.hausdorff_distance(got, exact) < 1e-9


def test_split_and_command(converted, tmp_path):
    fx, out, _ = converted
    assert {e.scene_id: e.split for e in SceneIndex(out).entries} == {
        "scene-0061": "train", "scene-0103": "val", "scene-0553": "train"}
    # left circle r = 20 m at 5 m/s: 3 s ahead the lateral offset is r (1 - cos 0.75) = 5.37 m > 2 m;
    # near the end the look-ahead is clamped and the offset falls under 2 m (arc < 9.02 m = 21.6 frames)
    left, right = _scene(out, "scene-0103").command, _scene(out, "scene-0553").command
    assert np.all(left[: T - 36] == 0) and np.all(left[-21:] == 1)
    assert np.all(right[: T - 36] == 2) and np.all(right[-21:] == 1)
    assert np.all(_scene(out, "scene-0061").command == 1)
    strict = tmp_path / "strict"
    convert(fx.root, version="v1.0-mini", out=strict, workers=0, command_threshold_m=6.0, progress=False)
    assert np.all(_scene(strict, "scene-0103").command == 1)  # 5.37 m < 6 m


def test_trainval_split(tmp_path):
    fx = build_nuscenes(tmp_path / "data", version="v1.0-trainval", keyframes=3)
    convert(fx.root, version="v1.0-trainval", out=tmp_path / "out", workers=0, progress=False)
    assert {e.scene_id: e.split for e in SceneIndex(tmp_path / "out").entries} == {
        "scene-0061": "train", "scene-0103": "val", "scene-0553": "val"}


def test_resume_after_interrupted_run(tmp_path):
    fx = build_nuscenes(tmp_path / "data", keyframes=3)
    out = tmp_path / "out"
    assert convert(fx.root, version="v1.0-mini", out=out, workers=2, progress=False) == [
        "scene-0061", "scene-0103", "scene-0553"]
    scenes = out / "scenes"
    before = {p.name: p.stat().st_mtime_ns for p in scenes.glob("*.npz")}
    (scenes / "scene-0103.npz").unlink()  # interrupted: one scene never renamed into place ...
    (scenes / "scene-0103.npz.tmp").write_bytes(b"half a zip")  # ... and its half-written temporary
    (scenes / "scene-0061.npz.tmp").write_bytes(b"half a zip")  # a stray one of a finished scene
    assert [e.scene_id for e in SceneIndex(out).entries] == ["scene-0061", "scene-0103", "scene-0553"]
    assert convert(fx.root, version="v1.0-mini", out=out, workers=0, progress=False) == ["scene-0103"]
    after = {p.name: p.stat().st_mtime_ns for p in scenes.glob("*.npz")}
    assert after["scene-0061.npz"] == before["scene-0061.npz"] and after["scene-0553.npz"] == before["scene-0553.npz"]
    assert not list(scenes.glob("*.tmp"))
    assert [e.file for e in SceneIndex(out).entries] == [f"scenes/{n}.npz" for n in ("scene-0061", "scene-0103",
                                                                                     "scene-0553")]
    assert validate_dir(out) == []


def test_validate_dir_finds_the_images(converted):
    _, out, _ = converted
    assert validate_dir(out) == []
    scene = _scene(out, "scene-0553")
    assert (out / scene.camera_image[0, 5]).resolve().is_file() and (out / "sweeps").is_symlink()


def test_bad_input_names_the_file(tmp_path):
    fx = build_nuscenes(tmp_path / "data", keyframes=3)
    table = fx.root / "v1.0-mini" / "instance.json"
    table.rename(table.with_suffix(".bak"))
    with pytest.raises(NuScenesError, match=r"v1\.0-mini/instance\.json: file not found"):
        convert(fx.root, version="v1.0-mini", out=tmp_path / "o1", workers=0, progress=False)
    table.with_suffix(".bak").rename(table)

    image = fx.root / fx.scenes["scene-0103"].cam_files["CAM_BACK_LEFT"][4]
    os.remove(image)
    with pytest.raises(NuScenesError, match=rf"sample_data\.json: sample_data \S+ points at a missing image "
                                            rf"{image}"):
        convert(fx.root, version="v1.0-mini", out=tmp_path / "o2", workers=0, progress=False)
    image.write_bytes(b"")

    (fx.root / "maps" / "expansion" / "boston-seaport.json").unlink()
    with pytest.raises(NuScenesError, match=r"maps/expansion/boston-seaport\.json: map expansion file not found "
                                            r"\(needed by scene-0103, scene-0553\)"):
        convert(fx.root, version="v1.0-mini", out=tmp_path / "o3", workers=0, progress=False)
    with pytest.raises(NuScenesError, match=r"no table folder for version v1\.0-trainval"):
        convert(fx.root, version="v1.0-trainval", out=tmp_path / "o4", workers=0, progress=False)
    with pytest.raises(ValueError, match="workers=-1"):
        convert(fx.root, version="v1.0-mini", out=tmp_path / "o5", workers=-1)


def test_scene_outside_the_official_split_is_an_error(tmp_path):
    fx = build_nuscenes(tmp_path / "data", keyframes=3)
    scene_json = fx.root / "v1.0-mini" / "scene.json"
    scene_json.write_text(scene_json.read_text().replace('"name": "scene-0553"', '"name": "scene-0077"'))
    with pytest.raises(NuScenesError, match=r"scene\.json: scene scene-0077 is in neither official split"):
        convert(fx.root, version="v1.0-mini", out=tmp_path / "out", workers=0, progress=False)


@pytest.mark.parametrize("task", ["imitation", "inverse_dynamics", "closed_loop"])
def test_datamodule_reads_every_task_window(converted, task):
    from roxdrive.datamodules import DrivingDataModule

    _, out, _ = converted
    dm = DrivingDataModule(source="nuscenes", root=str(out), task=task, cameras=["CAM_FRONT"], batch_size=2,
                           num_workers=0, image_height=9, image_width=16)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert set(batch.scene_id) <= {"scene-0061", "scene-0553"}  # mini_train scenes
    if task != "closed_loop":
        assert batch.frames.shape[-2:] == (9, 16)
    assert len(dm.val_dataset) >= 1
