"""Hand-placed straight-road scenes for the world-model and closed-loop tests."""

import numpy as np
import torch
from torch import nn

from roxdrive.planner import PlannerOutput
from roxdrive.render import CameraConfig
from roxdrive.scenes import Polylines, Scene

RATE = 12.0
SPEED = 6.0  # m/s along +x: 0.5 m per frame
#: a tiny camera keeps the rendering cost of the tests low.
TINY_CAMERA = CameraConfig(height=16, width=32)


def straight_scene(scene_id: str, T: int = 80, car_x: float | None = None, split: str = "test") -> Scene:
    """Ego logged at x = SPEED t along y = 0 (yaw 0); boundaries at y = +-5 m; optionally a parked car (4.5 m x
    1.9 m, yaw 0) centred at (car_x, 0) on the ego's path."""
    t = np.arange(T) / RATE
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 3] = SPEED * t
    A = 0 if car_x is None else 1
    agent_pose = np.zeros((A, T, 4))
    if A:
        agent_pose[0, :, 0], agent_pose[0, :, 2] = car_x, 0.8
    road = [np.array([[-20.0, -5.0], [80.0, -5.0]]), np.array([[-20.0, 5.0], [80.0, 5.0]])]
    return Scene(
        scene_id=scene_id, split=split, source="synthetic", frame_rate=RATE, timestamps=t, ego_pose=pose,
        ego_size=np.array([4.5, 1.9, 1.6], dtype=np.float32), command=np.ones(T, dtype=np.int8),
        agent_id=np.array([f"car{i}" for i in range(A)], dtype=str), agent_category=np.array(["car"] * A, dtype=str),
        agent_size=np.tile(np.array([[4.5, 1.9, 1.6]], dtype=np.float32), (A, 1)), agent_pose=agent_pose,
        agent_valid=np.ones((A, T), dtype=bool), agent_keyframe=np.ones((A, T), dtype=bool),
        map={"boundary": Polylines.from_list(road),
             "divider": Polylines.from_list([np.array([[-20.0, 1.5], [80.0, 1.5]])]),
             "lane_centerline": Polylines(), "lane_left": Polylines(), "lane_right": Polylines(),
             "drivable": Polylines.from_list([np.array([[-20, -5], [80, -5], [80, 5], [-20, 5], [-20, -5.0]])])},
    )


class ThreeSpeedPlanner(nn.Module):
    """K = 3 straight candidates of 12 points at 0, 6 and 9 m/s; candidate 0's logit grows by ``scale`` (a
    parameter, so the policy can be trained) times the mean pixel of the observation, so logits depend on what the
    planner saw."""

    def __init__(self, scale: float = 1.0):
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale))

    def forward(self, obs):
        S = len(obs.speed)
        t = torch.arange(1, 13, dtype=torch.float32) / 12.0
        traj = torch.zeros(S, 3, 12, 3)
        traj[..., 0] = torch.tensor([0.0, 6.0, 9.0])[:, None] * t
        logits = torch.tensor([0.0, 1.0, 0.5]).repeat(S, 1)
        logits[:, 0] += self.scale * obs.frames.mean(dim=(1, 2, 3, 4, 5))
        return PlannerOutput(traj, logits)
