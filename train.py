"""RoXDrive entry point: ``python train.py {fit,validate,test,predict} --config <stage>.yaml``.

A ``--config`` value that is not a file in the working directory is looked up in this repository's
``configs/`` folder, with or without ``.yaml``: ``--config avfe.yaml``, ``--config avfe`` and
``--config configs/avfe.yaml`` name the same file. Seeding is on by default (``--seed_everything``),
the resolved config is saved beside every run (``config.yaml`` in the logger's folder, and in
the wandb run's config), and every run gets ``roxdrive.callbacks.StageTimer`` (where the time went, printed at the end)
and ``roxdrive.callbacks.RunSummary`` (what a fit or validate produced: key metrics beside their baseline, the
checkpoint, the next command). A bad argument or input prints ``error: <message>`` and the argument it names,
and exits 2; ``--debug`` (or ``ROXDRIVE_DEBUG=1``) shows the traceback instead. Checkpoints load with
``weights_only=True`` (``roxdrive.stages.checkpoint_io.SafeCheckpointIO``).
"""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch import LightningDataModule, LightningModule, Trainer
from lightning.pytorch.cli import LightningArgumentParser, LightningCLI, SaveConfigCallback
from lightning.pytorch.loggers import WandbLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from roxdrive.callbacks import RunSummary, StageTimer

from roxdrive.checkpoints import load_checkpoint_file
from roxdrive.errors import debug_requested, readable_errors
from roxdrive.stages.checkpoint_io import SafeCheckpointIO

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def resolve_config_args(argv: list[str], config_dir: Path = CONFIG_DIR) -> list[str]:
    """Rewrite each ``--config NAME`` that is not an existing file to ``configs/NAME[.yaml]`` when that exists."""

    def resolve(value: str) -> str:
        if Path(value).is_file():
            return value
        for candidate in (config_dir / value, config_dir / f"{value}.yaml",
                          config_dir.parent / value):
            if candidate.is_file():
                return str(candidate)
        return value

    out, i = [], 0
    while i < len(argv):
        arg = argv[i]
        if arg == "--config" and i + 1 < len(argv):
            out += [arg, resolve(argv[i + 1])]
            i += 2
            continue
        if arg.startswith("--config="):
            arg = "--config=" + resolve(arg.split("=", 1)[1])
        out.append(arg)
        i += 1
    return out


class RunConfigSaver(SaveConfigCallback):
    """Save the resolved config beside the run and into the wandb run's config."""

    def save_config(self, trainer: Trainer, pl_module: LightningModule, stage: str) -> None:
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                logger.experiment.config.update({"cli": self.config.as_dict()}, allow_val_change=True)


CONFIG_HELP = ("Path to a YAML or JSON config file; repeat to compose (later files override earlier ones). A bare "
               "name that is not a file in the working directory is looked up in configs/ (with or without "
               ".yaml): --config avfe.yaml, --config avfe and --config configs/avfe.yaml name the same file.")


def config_options(config: Any) -> dict[str, Any]:
    """``--key: value`` of every leaf of a parsed LightningCLI config's subcommand (what ``blame`` searches)."""
    sub = config.get("subcommand") if config is not None else None
    branch = config[sub] if sub else config
    return {f"--{k}": v for k, v in branch.items()} if branch is not None else {}


def quiet_wandb(logger: WandbLogger) -> None:
    """Start a wandb run without its two spurious warnings: Lightning passes ``anonymous=None``, which wandb
    >= 0.19 reports as "The anonymous setting has no effect"; and wandb looks for the git root from the run
    folder, "git root runs/avfe does not exist" when that folder is not made yet (made here)."""
    if logger._wandb_init.get("anonymous") is None:
        logger._wandb_init.pop("anonymous", None)
    if logger.save_dir:
        Path(logger.save_dir).mkdir(parents=True, exist_ok=True)


class RoXDriveCLI(LightningCLI):
    """LightningCLI with model and data in subclass mode and the config lookup of ``resolve_config_args``.

    ``options`` (a dict) receives ``config_options`` of the parsed config, for the error report of ``main``.
    """

    def __init__(self, *args, options: dict[str, Any] | None = None, **kwargs):
        self.options = {} if options is None else options
        super().__init__(*args, **kwargs)

    def init_parser(self, **kwargs) -> LightningArgumentParser:
        parser = super().init_parser(**kwargs)
        for action in parser._actions:  # the --config LightningCLI adds: document the configs/ lookup
            if action.dest == "config":
                action.help = CONFIG_HELP
        return parser

    def parse_arguments(self, parser: LightningArgumentParser, args) -> None:
        """Parse ``args`` (``sys.argv[1:]`` when None) after resolving bare ``--config`` names."""
        if args is None or isinstance(args, list):
            self.config = parser.parse_args(resolve_config_args(list(sys.argv[1:] if args is None else args)))
        else:
            super().parse_arguments(parser, args)
        self.options.update(config_options(self.config))

    def _parse_ckpt_path(self) -> None:
        """Lightning's CLI reads ``--ckpt_path``'s hyperparameters here, before any stage sees the file: a file that is
        no checkpoint is the project's ``CheckpointError`` (``load_checkpoint_file``), not torch's unpickling text."""
        ckpt_path = self.config[self.config.subcommand].get("ckpt_path") if self.config.get("subcommand") else None
        if ckpt_path and Path(ckpt_path).is_file():
            load_checkpoint_file(ckpt_path)
        super()._parse_ckpt_path()

    def instantiate_trainer(self, **kwargs: Any) -> Trainer:
        """The trainer, loading checkpoints through ``SafeCheckpointIO`` and with quiet wandb loggers."""
        trainer = super().instantiate_trainer(**kwargs)
        if type(trainer.strategy.checkpoint_io) is TorchCheckpointIO:  # a user-configured CheckpointIO stays
            trainer.strategy.checkpoint_io = SafeCheckpointIO()
        for logger in trainer.loggers:
            if isinstance(logger, WandbLogger):
                quiet_wandb(logger)
        return trainer


def default_threads(cpu_count: int | None) -> int:
    """Intra-op threads for the main process: all cores but two, which the data-loading workers use (with
    both 2 threads and 2 workers on a 2-core machine the threads spin-wait and a step runs ~10x slower)."""
    return max(1, (cpu_count or 1) - 2)


def main(argv: list[str] | None = None, run: bool = True) -> RoXDriveCLI:
    """Run the CLI on ``argv`` (the command line when None); ``OMP_NUM_THREADS`` overrides the thread count.

    ``run=False`` only builds model, data and trainer from ``argv`` (no subcommand; benchmarks and tests).
    A project error (``roxdrive.errors.project_error``) exits 2 after ``error: <message>``; ``--debug`` anywhere
    in ``argv`` or ``ROXDRIVE_DEBUG=1`` lets it propagate with its traceback.
    """
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    if "OMP_NUM_THREADS" not in os.environ:
        torch.set_num_threads(default_threads(os.cpu_count()))
    # "Seed set to 0" would precede an error report; the seed is in the saved config and the run summary
    logging.getLogger("lightning.fabric.utilities.seed").setLevel(logging.WARNING)
    options: dict[str, Any] = {}
    with readable_errors(debug, options):
        return RoXDriveCLI(
            LightningModule,
            LightningDataModule,
            subclass_mode_model=True,
            subclass_mode_data=True,
            seed_everything_default=0,
            save_config_callback=RunConfigSaver,
            save_config_kwargs={"overwrite": True},
            parser_kwargs={"description": __doc__},
            args=argv,
            run=run,
            auto_configure_optimizers=False,
            trainer_defaults={"callbacks": [StageTimer(), RunSummary()]},  # the summary prints last
            options=options,
        )


if __name__ == "__main__":
    main()
