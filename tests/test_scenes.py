"""Canonical scene format: round trip, validator messages, index, CLI exit codes, atomic writes."""

import json
import subprocess
import sys

import numpy as np
import pytest
from factories import arc_scene

from roxdrive.scenes import (
    Polylines,
    SceneError,
    SceneIndex,
    driving_commands,
    read_scene,
    validate_dir,
    validate_file,
    write_index,
    write_scene,
)


def test_round_trip_is_exact(tmp_path):
    scene = arc_scene("a", "train")
    back = read_scene(write_scene(scene, tmp_path / "a.npz"))
    for name, value in scene.to_arrays().items():
        np.testing.assert_array_equal(back.to_arrays()[name], value, err_msg=name)
    assert back.scene_id == "a" and back.frame_rate == 12.0 and back.num_agents == 1
    assert back.map["boundary"].lines()[1].tolist() == [[-10.0, 20.0], [60.0, 20.0]]


def test_polylines_ragged_layout():
    poly = Polylines.from_list([np.zeros((2, 2)), np.ones((3, 2))])
    assert poly.offsets.tolist() == [0, 2, 5] and len(poly) == 2 and poly[1].shape == (3, 2)
    assert len(Polylines.from_list([])) == 0


def corrupt(tmp_path, name, **changes):
    arrays = arc_scene(name, "train").to_arrays()
    arrays.update(changes)
    path = tmp_path / f"{name}.npz"
    np.savez(path, **arrays)
    return path


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        (lambda a: {"ego_pose": np.where(np.arange(80)[:, None, None] == 5, np.nan, a["ego_pose"])}, "ego_pose",
         "NaN or inf pose at frame 5"),
        (lambda a: {"timestamps": a["timestamps"][::-1].copy()}, "timestamps", "not strictly increasing"),
        (lambda a: {"timestamps": a["timestamps"] * 2}, "timestamps", "does not match frame_rate"),
        (lambda a: {"agent_pose": a["agent_pose"][:, :10]}, "agent_pose", "wrong shape [1, 10, 4]"),
        (lambda a: {"schema_version": np.array("9.9")}, "schema_version", "unknown schema version"),
        (lambda a: {"agent_category": np.array(["spaceship"])}, "agent_category", "unknown categories"),
        (lambda a: {"map_boundary_offsets": np.array([0, 1, 4])}, "map_boundary_offsets", "at least 2 points"),
        (lambda a: {"camera_name": np.array(["CAM_FRONT"])}, "camera_image", "come all together"),
    ],
)
def test_validator_names_file_and_field(tmp_path, change, field, words):
    base = arc_scene("x", "train").to_arrays()
    path = corrupt(tmp_path, "bad", **change(base))
    problems = validate_file(path)
    assert problems, "a corrupted scene must not validate"
    assert any(p.field == field and words in p.message and p.file == str(path) for p in problems), problems
    with pytest.raises(SceneError, match=field):
        read_scene(path)


def test_missing_image_and_truncated_file(tmp_path):
    scene = arc_scene("cam", "train")
    scene.camera_name = np.array(["CAM_FRONT"])
    scene.camera_intrinsics = np.eye(3)[None]
    scene.camera_extrinsics = np.eye(4)[None]
    scene.camera_hw = np.array([[4, 4]])
    scene.camera_image = np.array([[f"img/{t}.jpg" for t in range(80)]])
    path = write_scene(scene, tmp_path / "cam.npz")
    assert any("missing image file img/0.jpg" in p.message for p in validate_file(path))
    truncated = tmp_path / "trunc.npz"
    truncated.write_bytes(path.read_bytes()[:200])
    problems = validate_file(truncated)
    assert len(problems) == 1 and problems[0].field == "file" and "unreadable" in problems[0].message


def test_index_and_validate_dir(tmp_path):
    for i in range(3):
        write_scene(arc_scene(f"s{i}", ["train", "val", "test"][i]), tmp_path / "scenes" / f"s{i}.npz")
    (tmp_path / "scenes" / "half.npz.tmp").write_bytes(b"partial")  # an interrupted write is not a scene
    write_index(tmp_path)
    index = SceneIndex(tmp_path)
    assert [e.scene_id for e in index.split("val")] == ["s1"] and len(index) == 3
    assert validate_dir(tmp_path) == []
    (tmp_path / "scenes" / "s2.npz").unlink()
    assert any("lists scenes/s2.npz, which does not exist" in p.message for p in validate_dir(tmp_path))
    (tmp_path / "index.json").write_text("{not json")
    with pytest.raises(SceneError, match="corrupt scene index"):
        SceneIndex(tmp_path)


def test_cli_validate_exit_codes(tmp_path):
    write_scene(arc_scene("ok", "train"), tmp_path / "ok.npz")
    write_index(tmp_path)
    cmd = [sys.executable, "-m", "roxdrive.scenes", "validate", str(tmp_path)]
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    corrupt(tmp_path, "ok", timestamps=np.zeros(80))
    res = subprocess.run(cmd, capture_output=True, text=True)
    assert res.returncode == 1
    assert "ok.npz: timestamps: not strictly increasing" in res.stdout
    assert json.loads((tmp_path / "index.json").read_text())["scenes"][0]["file"] == "ok.npz"


def test_driving_commands_by_lateral_displacement():
    t = np.arange(60) / 12.0
    straight = np.stack([10 * t, np.zeros_like(t), np.zeros_like(t)], -1)
    assert (driving_commands(straight, 12.0) == 1).all()
    # a left arc of radius 20 m at 10 m/s: 3 s later the lateral offset is 20 (1 - cos 1.5) = 18.6 m
    yaw = 0.5 * t
    left = np.stack([20 * np.sin(yaw), 20 * (1 - np.cos(yaw)), yaw], -1)
    assert driving_commands(left, 12.0)[0] == 0
    right = left * np.array([1, -1, -1])
    assert driving_commands(right, 12.0)[0] == 2
    # 1.9 m vs 2.1 m lateral offset at the 3 s horizon around the 2 m threshold
    drift = np.stack([10 * t, np.where(t >= 3, 1.9, 0.0), np.zeros_like(t)], -1)
    assert driving_commands(drift, 12.0)[0] == 1
    drift[:, 1] = np.where(t >= 3, 2.1, 0.0)
    assert driving_commands(drift, 12.0)[0] == 0


def test_cli_validate_names_truncated_file_and_nan_pose(tmp_path):
    for name in ("good", "cut", "nan"):
        write_scene(arc_scene(name, "train"), tmp_path / f"{name}.npz")
    write_index(tmp_path)
    cut = tmp_path / "cut.npz"
    cut.write_bytes(cut.read_bytes()[: cut.stat().st_size // 2])
    arrays = arc_scene("nan", "train").to_arrays()
    arrays["ego_pose"][10, 1, 3] = np.nan
    np.savez(tmp_path / "nan.npz", **arrays)
    res = subprocess.run([sys.executable, "-m", "roxdrive.scenes", "validate", str(tmp_path)],
                         capture_output=True, text=True)
    assert res.returncode == 1
    assert f"{cut}: file: unreadable scene file" in res.stdout
    assert f"{tmp_path / 'nan.npz'}: ego_pose: NaN or inf pose at frame 10" in res.stdout
    assert "good.npz:" not in res.stdout
    with pytest.raises(SceneError, match="ego_pose"):
        read_scene(tmp_path / "nan.npz")
