"""benchmarks/frames_unchanged.py: its renderer swap draws every front view with the reference renderer (the
dataset's ``SceneRenderer.front`` and the world model's ``front_views``), counts them, and restores both."""

import importlib.util
import sys
from pathlib import Path

import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene

import roxdrive.world_model
from roxdrive.render import SceneRenderer, front_views
from roxdrive.render_reference import reference_front

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("frames_unchanged", REPO / "benchmarks/frames_unchanged.py")
frames_unchanged = importlib.util.module_from_spec(spec)
sys.modules["frames_unchanged"] = frames_unchanged
spec.loader.exec_module(frames_unchanged)


def test_reference_frames_swaps_both_entry_points_and_restores_them():
    scenes = [straight_scene("a", car_x=12.0), straight_scene("b", car_x=20.0)]
    renderers = [SceneRenderer(s, TINY_CAMERA) for s in scenes]
    ego = torch.as_tensor(scenes[0].ego_xyyaw()[[3, 5, 7]], dtype=torch.float64)
    frame, scene_index = torch.tensor([3, 5, 7]), torch.tensor([1, 0, 1])
    fused_front, fused_views = renderers[0].front(ego, frame), front_views(renderers, scene_index, ego, frame)
    original_front = SceneRenderer.front
    with frames_unchanged.reference_frames() as drawn:
        front = renderers[0].front(ego, frame)
        views = roxdrive.world_model.front_views(renderers, scene_index, ego, frame)
    assert drawn == {"front": 3, "front_views": 3}
    assert torch.equal(front, reference_front(renderers[0], ego, frame))
    for i, s in enumerate(scene_index.tolist()):  # image i is scene s's reference image of pose i
        assert torch.equal(views[i], reference_front(renderers[s], ego[i:i + 1], frame[i:i + 1])[0])
    assert (views - fused_views).abs().max() < 1e-5 and (front - fused_front).abs().max() < 1e-5
    assert SceneRenderer.front is original_front
    assert roxdrive.world_model.front_views is front_views
    with frames_unchanged.reference_frames(active=False) as drawn:
        renderers[0].front(ego, frame)
    assert drawn == {"front": 0, "front_views": 0}
