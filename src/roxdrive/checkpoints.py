"""Stage-tagged checkpoints: every stage stamps its checkpoints so the next stage can refuse a wrong one, and
``load_planner`` rebuilds the planner a ``pretrain`` or ``grpo`` checkpoint holds (weights and vocabulary).

Checkpoints hold plain types only (tensors, numbers, strings, lists, tuples, dicts) and are read with
``torch.load(weights_only=True)``: a checkpoint whose pickle names any other global (one that could run code
while loading) is refused with a ``CheckpointError`` before anything in it is built.
``roxdrive.stages.checkpoint_io.SafeCheckpointIO`` does the same for Lightning's own loads (``--ckpt_path``
resume, ``validate`` / ``test --ckpt_path``).
"""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from jsonargparse import ArgumentParser
from torch import Tensor

from roxdrive.planner import Planner
from roxdrive.vocabulary import Vocabulary, VocabularyError, load_vocabulary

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


def load_stage_checkpoint(path: str | os.PathLike, stages: tuple[str, ...] | str) -> dict[str, Any]:
    """Load a checkpoint on CPU (``load_checkpoint_file``) and check that one of ``stages`` wrote it; errors say
    which command to run (for a missing file, the first stage's: a GRPO run continues from a pretrain checkpoint, so
    ``("pretrain", "grpo")`` names the pretrain command)."""
    stages = (stages,) if isinstance(stages, str) else tuple(stages)
    path = Path(path)
    if not path.is_file():  # the first stage listed is the one that makes such a file from scratch
        hint = f"; produce it with `{STAGE_COMMANDS[stages[0]]}`" if stages[0] in STAGE_COMMANDS else ""
        raise CheckpointError(f"checkpoint {path} does not exist{hint}")
    ckpt = load_checkpoint_file(path)
    found = ckpt.get(STAGE_KEY) if isinstance(ckpt, dict) else None
    if found not in stages:
        hint = " or ".join(f"`{STAGE_COMMANDS[s]}`" for s in stages if s in STAGE_COMMANDS)
        raise CheckpointError(
            f"checkpoint {path} was written by stage {found!r}, but a {' or '.join(stages)} checkpoint is needed "
            f"(produce one with {hint})"
        )
    return ckpt


#: anchors (m, rad) closer than this are the same vocabulary: k-means rebuilt with another thread count differs
#: by float noise (~2e-6 m measured on the embedded K = 128 vocabulary).
ANCHOR_ATOL = 1e-4


def same_anchors(a: Tensor | None, b: Tensor) -> bool:
    """Whether two vocabularies ``[K, n, 3]`` are the same one (equal shapes, anchors within ``ANCHOR_ATOL``)."""
    return a is not None and a.shape == b.shape and torch.allclose(a.float(), b.float(), atol=ANCHOR_ATOL)


def planner_meta(planner: Planner, vocabulary: Vocabulary, config: dict[str, Any] | None,
                 state_prefix: str) -> dict[str, Any]:
    """The ``roxdrive_meta`` entries a stage stamps so ``load_planner`` can rebuild ``planner`` from a checkpoint.

    ``config`` is the planner's ``{"class_path", "init_args"}`` (None: the loader must be given a planner);
    ``state_prefix`` is the planner's key prefix in the LightningModule's ``state_dict`` (e.g. ``"planner."``).
    """
    return {
        "planner": {"config": config, "state_prefix": state_prefix, "class": type(planner).__qualname__},
        "vocabulary": {"anchors": planner.vocabulary.detach().cpu().clone(), "frame_rate": vocabulary.frame_rate,
                       "horizon_frames": vocabulary.horizon_frames, "source": vocabulary.source,
                       "k": vocabulary.k, "seed": vocabulary.seed},
    }


def _instantiate_planner(config: dict[str, Any]) -> Planner:
    parser = ArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(Planner, "planner", fail_untyped=False)
    return parser.instantiate_classes(parser.parse_object({"planner": config})).planner


def load_planner(path: str | os.PathLike, planner: Planner | None = None,
                 vocabulary: str | os.PathLike | Tensor | None = None,
                 frame_rate: float | None = None) -> Planner:
    """Rebuild the planner of a ``pretrain`` (or ``grpo``) checkpoint, weights and vocabulary included.

    Args:
        path: the checkpoint (``runs/pretrain/checkpoints/last.ckpt`` by default config).
        planner: a freshly built planner of the same architecture to load into; None rebuilds it from the
            ``class_path`` config stored in the checkpoint.
        vocabulary: a vocabulary file or ``[K, n, 3]`` anchors the caller expects (e.g. the RL config's);
            a checkpoint trained on other anchors is an error.
        frame_rate: the caller's data rate (Hz); a checkpoint whose vocabulary has another rate is an error.
    """
    ckpt = load_stage_checkpoint(path, ("pretrain", "grpo"))
    meta = ckpt.get("roxdrive_meta", {})
    if "planner" not in meta or "vocabulary" not in meta:
        raise CheckpointError(f"checkpoint {path} has no planner metadata (roxdrive_meta.planner / .vocabulary); "
                              "it was not written by PlannerPretrainModule or the GRPO stage")
    info, vocab = meta["planner"], meta["vocabulary"]
    anchors = vocab["anchors"]
    if frame_rate is not None and abs(vocab["frame_rate"] - frame_rate) > 1e-6:
        raise VocabularyError(f"checkpoint {path}: its vocabulary is at {vocab['frame_rate']} Hz but the data runs at "
                              f"{frame_rate} Hz")
    if vocabulary is not None:
        expected = (vocabulary if isinstance(vocabulary, Tensor)
                    else load_vocabulary(vocabulary, vocab["frame_rate"], vocab["horizon_frames"]).anchors)
        if not same_anchors(expected, anchors):
            raise VocabularyError(f"checkpoint {path} was trained on another vocabulary (K={anchors.shape[0]}, "
                                  f"{vocab['source']}, seed {vocab['seed']}) than the one given "
                                  f"(shape {list(expected.shape)}); use the checkpoint's vocabulary or retrain")
    if planner is None:
        if info["config"] is None:
            raise CheckpointError(f"checkpoint {path} holds no planner config ({info['class']} was built in Python, "
                                  "not from a class_path config); pass planner=<a new planner of that architecture>")
        planner = _instantiate_planner(info["config"])
    if tuple(planner.vocabulary.shape) != tuple(anchors.shape):
        raise VocabularyError(f"checkpoint {path} has a vocabulary of shape {list(anchors.shape)} but the planner "
                              f"expects {list(planner.vocabulary.shape)}; set num_anchors/horizon to match")
    prefix = info["state_prefix"]
    state = {k[len(prefix):]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
    try:
        planner.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(f"checkpoint {path}: planner weights do not fit {type(planner).__name__}: {err}") from err
    return planner


def weights_hash(module: torch.nn.Module) -> str:
    """The content hash of a module's weights (the first 12 hex digits of SHA-256 over every state entry's name,
    dtype, shape and bytes, in order): the identity of a paired table's reference, equal exactly when the weights
    are (bit-identical training gives the same hash). A module without state hashes to the name of its class."""
    state = module.state_dict()
    if not state:
        return type(module).__name__
    digest = hashlib.sha256()
    for name, value in state.items():
        digest.update(f"{name}:{value.dtype}:{tuple(value.shape)}".encode())
        digest.update(value.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:12]
