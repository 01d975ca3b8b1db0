"""Stage-tagged checkpoints: every stage stamps its checkpoints so the next stage can refuse a wrong one.

Checkpoints hold plain types only (tensors, numbers, strings, lists, tuples, dicts) and are read with
``torch.load(weights_only=True)``: a checkpoint whose pickle names any other global (one that could run code
while loading) is refused with a ``CheckpointError`` before anything in it is built. ``SafeCheckpointIO`` does
the same for Lightning's own loads (``--ckpt_path`` resume, ``validate`` / ``test --ckpt_path``).
"""

from __future__ import annotations

import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

STAGE_KEY = "roxdrive_stage"
#: the command that produces each stage's checkpoint, quoted in errors.
STAGE_COMMANDS = {
    "pretrain": "python train.py fit --config configs/pretrain.yaml",
    "avfe": "python train.py fit --config configs/avfe.yaml",
    "grpo": "python train.py fit --config configs/grpo.yaml",
}


class CheckpointError(ValueError):
    """A checkpoint is missing, unreadable, or from another stage than the one asked for."""


#: hyper-parameter entries Lightning writes; ``stamp`` turns them into plain dicts.
HPARAM_KEYS = ("hyper_parameters", "datamodule_hyper_parameters")


def plain(value: Any, where: str = "checkpoint") -> Any:
    """``value`` in the types ``weights_only=True`` loads: mappings (``AttributeDict``, jsonargparse
    ``Namespace``) become dicts, paths strings, NumPy scalars / arrays Python numbers / lists; anything else
    that is not a tensor, number, string, bytes, None, list, tuple or dict is a ``CheckpointError`` naming ``where``."""
    if value is None or isinstance(value, (bool, int, float, str, bytes, torch.Tensor)):
        return value
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, (np.generic, np.ndarray)):
        return value.tolist()
    if hasattr(value, "as_dict") and not isinstance(value, Mapping):  # jsonargparse Namespace
        value = value.as_dict()
    if isinstance(value, Mapping):
        return {k: plain(v, f"{where}[{k!r}]") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v, f"{where}[{i}]") for i, v in enumerate(value))
    raise CheckpointError(f"{where} is a {type(value).__qualname__}; checkpoints hold only tensors and plain "
                          "Python values (they are loaded with weights_only=True)")


def stamp(checkpoint: dict[str, Any], stage: str, **extra: Any) -> None:
    """Mark a Lightning checkpoint dict (in ``on_save_checkpoint``) as produced by ``stage``; its hyper-parameters
    become plain dicts (``plain``) so the checkpoint loads with ``weights_only=True``."""
    checkpoint[STAGE_KEY] = stage
    checkpoint.setdefault("roxdrive_meta", {}).update(extra)
    for key in HPARAM_KEYS:
        if key in checkpoint:
            checkpoint[key] = plain(checkpoint[key], key)


def load_checkpoint_file(path: str | os.PathLike) -> Any:
    """``torch.load(path, weights_only=True)`` on CPU; a pickle that names any non-allow-listed global is refused.

    Nothing but torch's own weights-only types is allow-listed: every checkpoint this project writes holds plain
    types only (``stamp``), so no ``torch.serialization.add_safe_globals`` entry is needed.
    """
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises many types for a corrupt file, UnpicklingError for a refused one
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(err))
        if found is not None:  # any code a pickle runs is reached through a global
            raise CheckpointError(f"checkpoint {path} holds the global {found.group(1)}, which could run code while "
                                  "loading; RoXDrive loads only checkpoints of plain types (weights_only=True) and "
                                  "refuses this one") from err
        reason = re.search(r"WeightsUnpickler error:\s*(.+)", str(err))
        detail = reason.group(1).strip() if reason else f"{type(err).__name__}: {err}"
        raise CheckpointError(f"checkpoint {path} is unreadable ({detail})") from err


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO with loads through ``load_checkpoint_file`` (``weights_only=True``, whatever the
    caller asks): ``--ckpt_path`` resume and ``validate`` / ``test --ckpt_path`` refuse a code-running pickle."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict[str, Any]:
        if not Path(path).is_file():
            raise CheckpointError(f"checkpoint {path} does not exist")
        return load_checkpoint_file(path)


def load_stage_checkpoint(path: str | os.PathLike, stages: tuple[str, ...] | str) -> dict[str, Any]:
    """Load a checkpoint on CPU (``load_checkpoint_file``) and check that one of ``stages`` wrote it; errors say
    which command to run."""
    stages = (stages,) if isinstance(stages, str) else tuple(stages)
    path = Path(path)
    if not path.is_file():
        hint = " or ".join(f"`{STAGE_COMMANDS[s]}`" for s in stages if s in STAGE_COMMANDS)
        raise CheckpointError(f"checkpoint {path} does not exist; produce it with {hint}")
    ckpt = load_checkpoint_file(path)
    found = ckpt.get(STAGE_KEY) if isinstance(ckpt, dict) else None
    if found not in stages:
        hint = " or ".join(f"`{STAGE_COMMANDS[s]}`" for s in stages if s in STAGE_COMMANDS)
        raise CheckpointError(
            f"checkpoint {path} was written by stage {found!r}, but a {' or '.join(stages)} checkpoint is needed "
            f"(produce one with {hint})"
        )
    return ckpt
