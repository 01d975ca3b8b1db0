"""Headroom search and at-fault accounting on hand-placed straight-road scenes (by-hand outcomes)."""

import numpy as np
import torch
from closed_loop_scenes import RATE, TINY_CAMERA, straight_scene

from roxdrive.evaluation import ClosedLoopEvaluator, at_fault_collisions
from roxdrive.headroom import headroom
from roxdrive.planner import Planner, PlannerOutput
from roxdrive.rollout import rollout
from roxdrive.world_model import EmbeddedWorldModel

CHUNK = 12
SPEEDS = (0.0, 6.0, 9.0)  # m/s of the three straight candidates


class KeepSpeedPlanner(Planner):
    """K = 3 straight candidates at 0, 6 and 9 m/s; the logits prefer the candidate nearest the observed speed
    (``-|v_k - v| / 1 m/s``), so a planner that has stopped stays stopped and one at 6 m/s keeps driving."""

    def __init__(self, speeds=SPEEDS):
        super().__init__(num_anchors=len(speeds), horizon=CHUNK)
        self.speeds = torch.tensor(speeds)
        self.bias = torch.nn.Parameter(torch.zeros(()))

    def forward(self, obs) -> PlannerOutput:
        S = len(obs.speed)
        t = torch.arange(1, CHUNK + 1, dtype=torch.float32) / RATE
        traj = torch.zeros(S, len(self.speeds), CHUNK, 3)
        traj[..., 0] = self.speeds[:, None] * t
        logits = -(self.speeds[None] - obs.speed[:, None]).abs() + self.bias
        return PlannerOutput(traj, logits)

    def head_parameters(self):
        return [self.bias]


def moving_car_scene(scene_id: str, x0: float, vx: float, y0: float = 0.0, vy: float = 0.0):
    """The straight scene with its one car (4.5 m x 1.9 m, yaw 0) at (x0 + vx t, y0 + vy t)."""
    scene = straight_scene(scene_id, car_x=0.0)
    t = np.arange(scene.num_frames) / RATE
    scene.agent_pose[0, :, 0], scene.agent_pose[0, :, 1] = x0 + vx * t, y0 + vy * t
    return scene


def make_world_model():
    return EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK)


def test_headroom_finds_the_one_safe_anchor():
    # The ego starts at x = 5 m, 6 m/s, behind a car parked at x = 20: the greedy planner keeps 6 m/s and hits it
    # in step 1 (test_evaluation's hand computation). Of the three first decisions only stopping is safe: the
    # planner then sees speed 0 and stays stopped; 6 and 9 m/s reach the car.
    scenes = [straight_scene("car_ahead", car_x=20.0), straight_scene("free")]
    result = headroom(KeepSpeedPlanner(), make_world_model, scenes, torch.tensor([10, 10]), steps=4, samples=4,
                      temperature=0.05)
    assert result.episodes == 2 and len(result.is_at_fault) == 1  # only the car_ahead episode failed
    assert result.safe_candidates.tolist() == [1] and result.has_safe_candidate.tolist() == [True]
    # at T = 0.05 the logits -6 / 0 / -3 sample the greedy choice: no safe sample
    assert result.safe_samples.tolist() == [0] and result.is_at_fault.tolist() == [True]
    assert result.summary() == {"episodes": 2, "failures": 1, "at_fault": 1, "not_at_fault": 0, "obj_collisions": 1,
                                "safe_sample": 0, "safe_candidate": 1, "avoidable": 1, "unavoidable": 0,
                                "unavoidable_at_fault": 0}


def test_at_fault_cases_rear_end_stopped_ego_front_and_lateral():
    # starts at frame 10: the logged ego is at x = 5 m moving +x at 6 m/s
    scenes = [
        moving_car_scene("rear_end", x0=-10.0, vx=9.0),  # a faster car from behind: not at fault
        straight_scene("front", car_x=20.0),  # a parked car ahead: at fault
        moving_car_scene("lateral", x0=0.0, vx=6.0, y0=3.0, vy=-1.5),  # a car alongside cutting in: at fault
        moving_car_scene("oncoming", x0=40.0, vx=-9.0),  # head-on while the ego stands: not at fault
    ]
    starts = torch.tensor([10, 10, 10, 10])
    drive = rollout(KeepSpeedPlanner(), make_world_model(), scenes[:3], starts[:3], 1, 4)
    assert (drive.is_terminal & drive.is_collision).any(-1)[:, 0].tolist() == [True, True, True]
    assert at_fault_collisions(drive, scenes[:3])[:, 0].tolist() == [False, True, True]
    stand = rollout(KeepSpeedPlanner(speeds=(0.0,)), make_world_model(), scenes[3:], starts[3:], 1, 4)
    assert (stand.is_terminal & stand.is_collision).any().item()
    assert at_fault_collisions(stand, scenes[3:]).tolist() == [[False]]


def test_closed_loop_table_counts_at_fault_columns_beside_all_failures():
    class Swerve(KeepSpeedPlanner):
        def forward(self, obs):
            out = super().forward(obs)
            t = torch.arange(1, CHUNK + 1, dtype=torch.float32) / RATE
            out.trajectories[..., 1] = 6.0 * t  # 6 m/s to the left: the y = +5 m kerb within the first step
            return out

    scenes = [moving_car_scene("rear_end", x0=-10.0, vx=9.0), straight_scene("front", car_x=20.0)]
    evaluator = ClosedLoopEvaluator(make_world_model(), steps=4)
    evaluator(KeepSpeedPlanner(), scenes, torch.tensor([10, 10]))
    table = evaluator.metrics.compute()
    assert table["closed_loop/failures"] == 2 and table["closed_loop/obj_collisions"] == 2
    assert table["closed_loop/at_fault_collisions"] == 1 and table["closed_loop/at_fault_failures"] == 1
    swerve = ClosedLoopEvaluator(make_world_model(), steps=4)
    swerve(Swerve(), [straight_scene("free")], torch.tensor([10]))  # a boundary contact is always at fault
    table = swerve.metrics.compute()
    assert table["closed_loop/lane_violations"] == 1 and table["closed_loop/at_fault_failures"] == 1
    assert table["closed_loop/at_fault_collisions"] == 0


def test_headroom_command_searches_the_episodes_of_a_test_config(tmp_path, capsys):
    from test_evaluation import planner_checkpoints

    from roxdrive.evaluation.__main__ import main
    from roxdrive.scenes import write_index, write_scene

    _, paths = planner_checkpoints(tmp_path)
    for scene in (straight_scene("car_ahead", car_x=20.0), straight_scene("free")):
        write_scene(scene, tmp_path / "data" / f"{scene.scene_id}.npz")
    write_index(tmp_path / "data")
    config = tmp_path / "eval.yaml"
    config.write_text(f"""
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args: {{planner: {paths['pretrain']}, preset: embedded, episodes_per_scene: 2, episode_stride: 12}}
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args: {{source: scenes, root: {tmp_path / 'data'}, task: closed_loop, image_height: 16, image_width: 32,
               future_frames: {CHUNK}, num_workers: 0}}
""")
    main(["headroom", "--config", str(config), "--planner", str(paths["pretrain"]), "--samples", "2"])
    out = capsys.readouterr().out
    assert "on the 4 episodes of" in out  # 2 scenes x 2 episodes from frame 8 and 20
    assert "| planner | episodes | failures | at_fault |" in out
    (row,) = [line for line in out.splitlines() if line.startswith(f"| {paths['pretrain']} |")]  # the planner's row
    assert "." not in row.replace(str(paths["pretrain"]), "")  # every headroom column is a count, printed as one
