"""Where the time of a GRPO update goes: world model, policy, scoring, AVFE, backward, framework.

Usage: ``python benchmarks/bench_grpo.py [--config configs/grpo.yaml] [--updates 5] [override ...]``

Builds the model, the data and the ``AVFEFilter`` / ``HardSceneQueue`` callbacks from the stage config exactly as
``python train.py fit`` would (extra arguments are CLI overrides, e.g. ``--model.init_args.group_size 6``), then
runs ``--updates`` RL updates without logger, checkpoints or validation and prints ``callbacks.StageTimer``'s
summary (seconds and share per section, scene rollouts per second). Needs the pretrain and AVFE checkpoints the config
names.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import lightning.pytorch as pl

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import train  # noqa: E402
from callbacks import AVFEFilter, HardSceneQueue, StageTimer  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/grpo.yaml")
    parser.add_argument("--updates", type=int, default=5)
    args, overrides = parser.parse_known_args()
    cli = train.main(["--config", args.config, *overrides], run=False)
    callbacks = [c for c in cli.trainer.callbacks if isinstance(c, (AVFEFilter, HardSceneQueue, StageTimer))]
    trainer = pl.Trainer(accelerator=cli.trainer.accelerator, devices=1, max_steps=args.updates, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, limit_val_batches=0,
                        num_sanity_val_steps=0, callbacks=callbacks)
    trainer.fit(cli.model, cli.datamodule)  # StageTimer.on_train_end prints the summary


if __name__ == "__main__":
    main()
