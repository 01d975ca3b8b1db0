"""Stage-tagged checkpoints: every stage stamps its checkpoints so the next stage can refuse a wrong one."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

STAGE_KEY = "roxdrive_stage"
#: the command that produces each stage's checkpoint, quoted in errors.
STAGE_COMMANDS = {
    "pretrain": "python train.py fit --config configs/pretrain.yaml",
    "avfe": "python train.py fit --config configs/avfe.yaml",
    "grpo": "python train.py fit --config configs/grpo.yaml",
}


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or from another stage than the one asked for."""


def stamp(checkpoint: dict[str, Any], stage: str, **extra: Any) -> None:
    """Mark a Lightning checkpoint dict (in ``on_save_checkpoint``) as produced by ``stage``."""
    checkpoint[STAGE_KEY] = stage
    checkpoint.setdefault("roxdrive_meta", {}).update(extra)


def load_stage_checkpoint(path: str | os.PathLike, stages: tuple[str, ...] | str) -> dict[str, Any]:
    """Load a checkpoint on CPU and check that one of ``stages`` wrote it; errors say which command to run."""
    stages = (stages,) if isinstance(stages, str) else tuple(stages)
    path = Path(path)
    if not path.is_file():
        hint = " or ".join(f"`{STAGE_COMMANDS[s]}`" for s in stages if s in STAGE_COMMANDS)
        raise CheckpointError(f"checkpoint {path} does not exist; produce it with {hint}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many types for a corrupt file
        raise CheckpointError(f"checkpoint {path} is unreadable ({type(err).__name__}: {err})") from err
    found = ckpt.get(STAGE_KEY) if isinstance(ckpt, dict) else None
    if found not in stages:
        hint = " or ".join(f"`{STAGE_COMMANDS[s]}`" for s in stages if s in STAGE_COMMANDS)
        raise CheckpointError(
            f"checkpoint {path} was written by stage {found!r}, but a {' or '.join(stages)} checkpoint is needed "
            f"(produce one with {hint})"
        )
    return ckpt
