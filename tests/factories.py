"""Hand-built canonical scenes shared by the tests (independent of the synthetic generator)."""

import numpy as np

from roxdrive.scenes import Polylines, Scene

RATE = 12.0


def arc_scene(scene_id: str, split: str, T: int = 80, speed: float = 6.0, yaw_rate: float = 0.1) -> Scene:
    """Ego on a constant-curvature arc (speed m/s, yaw_rate rad/s) from the origin; one parked car."""
    t = np.arange(T) / RATE
    yaw = yaw_rate * t
    x = speed / yaw_rate * np.sin(yaw)
    y = speed / yaw_rate * (1 - np.cos(yaw))
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    pose[:, 0, 3], pose[:, 1, 3] = x, y
    agent_pose = np.zeros((1, T, 4))
    agent_pose[0, :, 0], agent_pose[0, :, 1], agent_pose[0, :, 2] = 20.0, 8.0, 0.8
    road = [np.array([[-10.0, -5.0], [60.0, -5.0]]), np.array([[-10.0, 20.0], [60.0, 20.0]])]
    return Scene(
        scene_id=scene_id, split=split, source="synthetic", frame_rate=RATE, timestamps=t, ego_pose=pose,
        ego_size=np.array([4.5, 1.9, 1.6], dtype=np.float32), command=np.ones(T, dtype=np.int8),
        agent_id=np.array(["car0"]), agent_category=np.array(["car"]),
        agent_size=np.array([[4.5, 1.9, 1.6]], dtype=np.float32), agent_pose=agent_pose,
        agent_valid=np.ones((1, T), dtype=bool), agent_keyframe=(np.arange(T) % 6 == 0)[None],
        map={"boundary": Polylines.from_list(road), "divider": Polylines.from_list([np.array([[-10.0, 7.0],
                                                                                             [60.0, 7.0]])]),
             "lane_centerline": Polylines(), "lane_left": Polylines(), "lane_right": Polylines(),
             "drivable": Polylines.from_list([np.array([[-10, -5], [60, -5], [60, 20], [-10, 20], [-10, -5.0]])])},
    )
