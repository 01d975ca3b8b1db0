"""A 2-process CPU DDP run of the GRPO stage through train.py (gloo): every rank ends with the same policy."""

import os
import subprocess
import sys

import pytest
import torch
from closed_loop_scenes import TINY_CAMERA
from grpo_world import CHUNK, REPO, STEPS, N, make_world

from roxdrive.checkpoints import load_planner


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("grpo_world"))


DUMP_CALLBACK = '''
import torch
from lightning.pytorch.callbacks import Callback


class DumpPolicy(Callback):
    """Each rank writes its final policy weights and the scenes it drew."""

    def __init__(self, folder: str):
        self.folder, self.scenes = folder, []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        self.scenes += list(zip(batch.scene_id, batch.start_frame.tolist()))

    def on_train_end(self, trainer, pl_module):
        torch.save({"policy": pl_module.policy.state_dict(), "scenes": self.scenes, "updates": pl_module.updates},
                   f"{self.folder}/rank{trainer.global_rank}.pt")
'''


def test_two_process_cpu_ddp_ends_with_identical_policies(world, tmp_path):
    """``python train.py fit ... --trainer.strategy=ddp --trainer.devices=2`` (gloo): each rank rolls out its own
    scenes, the gradients are averaged, so every rank ends with the same weights; the checkpoint holds both
    ranks' hard-scene queues."""
    (tmp_path / "dump_policy.py").write_text(DUMP_CALLBACK)
    config = tmp_path / "grpo_ddp.yaml"
    config.write_text(f"""
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: {world["planner"]}
    group: {{size: 2, steps: {STEPS}}}
    picture_every_n_updates: 0
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args: {{camera: {{height: {TINY_CAMERA.height}, width: {TINY_CAMERA.width}}}, chunk_frames: {CHUNK},
                  unfaithful_prob: 0.5}}
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args: {{source: scenes, root: {world["data"]}, task: closed_loop, batch_size: 1, num_workers: 0,
              image_height: {TINY_CAMERA.height}, image_width: {TINY_CAMERA.width}, future_frames: {N},
              rollout_frames: {CHUNK * STEPS}, window_stride: 30}}
trainer:
  accelerator: cpu
  max_steps: 2
  logger: false
  enable_progress_bar: false
  limit_val_batches: 0
  num_sanity_val_steps: 0
  callbacks:
    - class_path: roxdrive.callbacks.AVFEFilter
      init_args: {{checkpoint: {world["avfe"]}}}
    - class_path: roxdrive.callbacks.HardSceneQueue
      init_args: {{every_n_updates: 2}}
    - class_path: dump_policy.DumpPolicy
      init_args: {{folder: {tmp_path}}}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {{dirpath: {tmp_path / "ckpt"}, save_last: true, every_n_train_steps: 2}}
""")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), str(REPO), os.environ.get("PYTHONPATH", "")]),
               WANDB_MODE="offline", OMP_NUM_THREADS="1")
    res = subprocess.run([sys.executable, str(REPO / "train.py"), "fit", "--config", str(config),
                          "--trainer.strategy=ddp", "--trainer.devices=2"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    rank0, rank1 = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert rank0["updates"] == rank1["updates"] == 2
    assert not set(rank0["scenes"]) & set(rank1["scenes"])  # each rank rolled out its own scene windows
    initial = load_planner(world["planner"]).state_dict()
    for key, value in rank0["policy"].items():
        torch.testing.assert_close(value, rank1["policy"][key], rtol=0, atol=0)
    assert any(not torch.equal(v, initial[k]) for k, v in rank0["policy"].items())  # and they did train
    saved = torch.load(tmp_path / "ckpt" / "last.ckpt", weights_only=False)
    assert len(saved["callbacks"]["HardSceneQueue"]["queues"]) == 2  # both ranks' hard-scene queues are kept
