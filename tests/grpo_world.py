"""A tiny closed-loop world for the GRPO stage tests: straight-road scenes, a 4-anchor CameraPlanner checkpoint
and an untrained AVFE checkpoint, each stamped by its own stage's hook."""

from pathlib import Path

import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene
from roxdrive.datamodules import DrivingDataModule

from roxdrive.avfe import InverseDynamicsVelocityField
from roxdrive.planner import CameraPlanner
from roxdrive.scenes import write_index, write_scene
from roxdrive.stages.avfe import AVFEModule
from roxdrive.stages.pretrain import PlannerPretrainModule
from roxdrive.vocabulary import Vocabulary

REPO = Path(__file__).resolve().parents[1]
N, CHUNK, STEPS = 12, 6, 2  # planner horizon, frames per decision step, decision steps
SPEEDS = (0.0, 3.0, 6.0, 9.0)  # m/s of the K = 4 straight anchors


def anchors(speeds=SPEEDS) -> torch.Tensor:
    """``[K, N, 3]`` straight anchors at the given speeds (ego frame, 12 Hz)."""
    t = torch.arange(1, N + 1) / 12.0
    out = torch.zeros(len(speeds), N, 3)
    out[..., 0] = torch.tensor(speeds)[:, None] * t
    return out


def planner_checkpoint(path: Path, seed: int = 0) -> str:
    """A pretrain-stage checkpoint of a tiny CameraPlanner, stamped by the pretrain stage's own hook."""
    torch.manual_seed(seed)
    planner = CameraPlanner(num_anchors=len(SPEEDS), horizon=N, history_frames=3, channels=(4,), hidden_dim=8)
    planner.set_vocabulary(anchors())
    module = PlannerPretrainModule(planner, log_baseline=False)
    module.vocabulary_info = Vocabulary(anchors(), 12.0, N, "test", len(SPEEDS), 0)
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return str(path)


def avfe_checkpoint(path: Path) -> str:
    """An AVFE-stage checkpoint of a tiny untrained AVFE (identity token statistics), stamped by its hook."""
    torch.manual_seed(0)
    module = AVFEModule(InverseDynamicsVelocityField(d_model=8, num_layers=1, num_heads=2, ff_mult=1, channels=(4,)))
    module.avfe.normalizer.set_statistics(torch.zeros(9), torch.ones(9))
    ckpt = {"state_dict": module.state_dict()}
    module.on_save_checkpoint(ckpt)
    torch.save(ckpt, path)
    return str(path)


def make_world(root: Path) -> dict:
    """Two training scenes (a parked car ahead, a free road), one validation scene, and the checkpoints."""
    data = root / "data"
    for scene in (straight_scene("t_car", car_x=22.0, split="train"), straight_scene("t_free", split="train"),
                  straight_scene("v_car", car_x=20.0, split="val")):
        write_scene(scene, data / f"{scene.scene_id}.npz")
    write_index(data)
    return dict(root=root, data=str(data), planner=planner_checkpoint(root / "pretrain.ckpt"),
                avfe=avfe_checkpoint(root / "avfe.ckpt"))


def datamodule(world, batch_size: int = 2, **options) -> DrivingDataModule:
    return DrivingDataModule(source="scenes", root=world["data"], task="closed_loop", batch_size=batch_size,
                             num_workers=0, image_height=TINY_CAMERA.height, image_width=TINY_CAMERA.width,
                             future_frames=N, rollout_frames=CHUNK * STEPS, window_stride=30, **options)
