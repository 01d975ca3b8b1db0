"""Behaviour lock of the GRPO stage: a fixed-seed 5-update run (sample mode with the AVFE filter and the
hard-scene queue; tree mode without them) must reproduce the per-update losses and the policy weights recorded
before the rollout engine, the filter / queue rules and the timing moved out of the stage (losses to 1e-6, the
weight checksums to 1e-4: float32 rounding differs between CPUs)."""

import lightning.pytorch as pl
import pytest
import torch
from closed_loop_scenes import TINY_CAMERA
from grpo_world import CHUNK, STEPS, datamodule, make_world
from lightning.pytorch.callbacks import Callback
from roxdrive.callbacks import AVFEFilter, HardSceneQueue

from roxdrive.grpo_update import GroupConfig
from roxdrive.stages.grpo import GRPOModule
from roxdrive.world_model import EmbeddedWorldModel

nan = float("nan")
#: recorded at 1a6210f (before issue 13's move): per update, the values of LOSS_KEYS; then the weight checksum.
#: Re-recorded once, for issue 14's batched world-model step and fused renderer: the rollouts and losses are the
#: same within 1e-6 (only the ~1e-7 KL values move in their third digit), the weight sums moved by 1.2e-5 (sample)
#: and 2.8e-5 (tree) through float32 rounding of the batched poses and images (images agree to 2.4e-7).
REFERENCE = {
    "sample": ([[0.23202204704284668, 0.23255987465381622, 0.0, 0.5378298759460449, nan, 0.8774750232696533],
                [0.15173514187335968, 0.15227605402469635, 1.1525321497174446e-07, 0.5409512519836426,
                 3.522296905517578, -2.0474250316619873],
                [0.2321174442768097, 0.2326585054397583, 2.6589896151563153e-07, 0.5411607623100281, nan,
                 -2.0499000549316406],
                [-0.0005384666728787124, -0.0, 4.962249704476562e-07, 0.5386651158332825, 3.5206868648529053, 0.875],
                [0.23150554299354553, 0.23204536736011505, 7.943158379930537e-07, 0.5401349067687988, nan,
                 0.8876000046730042]],
               (16.64534581142152, 11.99429305666326)),
    "tree": ([[0.621324896812439, 0.6218644380569458, 0.0, 0.5395345687866211, nan, 0.9499250054359436],
              [0.6236239671707153, 0.6241614818572998, 8.079405233729631e-08, 0.5375759601593018, nan,
               0.9499250054359436],
              [-0.0005425838171504438, -0.0, 3.6674646253231913e-07, 0.542730450630188, nan, -5.0],
              [0.5338882803916931, 0.5344283580780029, 5.992160367895849e-07, 0.5402917265892029, nan,
               0.9536374807357788],
              [-0.0005428693257272243, -0.0, 9.646464604884386e-07, 0.5432551503181458, nan, -5.0]],
             (16.64293307459002, 11.993243881034303)),
}
LOSS_KEYS = ("loss/total", "loss/cl_grpo", "loss/kl", "loss/entropy", "revision/loss", "train/return_mean")


class LossRecorder(Callback):
    def __init__(self):
        self.updates = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.updates.append([float(trainer.callback_metrics[k]) for k in LOSS_KEYS])


def checksum(module: GRPOModule) -> tuple[float, float]:
    """(sum, index-weighted sum) of the policy's parameters in float64."""
    flat = torch.cat([p.detach().double().flatten() for p in module.policy.parameters()])
    return float(flat.sum()), float((flat * torch.arange(1, len(flat) + 1, dtype=torch.float64) / len(flat)).sum())


def run(tmp_path, mode: str) -> tuple[list[list[float]], tuple[float, float]]:
    world = make_world(tmp_path / "world")
    pl.seed_everything(0, verbose=False)
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, unfaithful_prob=0.5, seed=0)
    recorder = LossRecorder()
    if mode == "sample":
        module = GRPOModule(planner_checkpoint=world["planner"], world_model=wm,
                            group=GroupConfig(size=3, steps=STEPS), picture_every_n_updates=0)
        callbacks = [AVFEFilter(checkpoint=world["avfe"]), HardSceneQueue(every_n_updates=2, max_steps_per_scene=2)]
    else:
        module = GRPOModule(planner_checkpoint=world["planner"], world_model=wm,
                            group=GroupConfig(mode="tree", size=2, steps=STEPS), picture_every_n_updates=0)
        callbacks = []
    fit = pl.Trainer(accelerator="cpu", devices=1, max_steps=5, logger=False, enable_progress_bar=False,
                     enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                     enable_checkpointing=False, default_root_dir=tmp_path, callbacks=[*callbacks, recorder])
    fit.fit(module, datamodule(world, batch_size=1 if mode == "tree" else 2))
    return recorder.updates, checksum(module)


@pytest.mark.parametrize("mode", ["sample", "tree"])
def test_five_update_run_matches_the_recorded_losses_and_weights(tmp_path, mode):
    updates, weights = run(tmp_path, mode)
    losses, expected_weights = REFERENCE[mode]
    torch.testing.assert_close(torch.tensor(updates, dtype=torch.float64), torch.tensor(losses, dtype=torch.float64),
                               atol=1e-6, rtol=0, equal_nan=True)
    # the weight checksums are sums of float32 weights after 5 Adam steps: another CPU's float32 rounding moves
    # them by up to 3.1e-5 (measured on the CI machine: 1.0e-5 sample, 3.1e-5 tree, with the losses equal to 1e-6)
    assert weights == pytest.approx(expected_weights, abs=1e-4, rel=0)
