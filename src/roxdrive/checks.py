"""The tensor argument checks of the math modules (geometry, flow targets, losses, GRPO, faithfulness, metrics):
each raises one ``ValueError`` that names the argument, the expected shape and what was given."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def check_tensor(x: Tensor, name: str, trailing: Sequence[int] = (), min_dims: int | None = None,
                 min_len: int | None = None, finite: bool = False) -> None:
    """``x`` must be a floating tensor with at least ``min_dims`` dims (default ``len(trailing)``) whose last dims
    are ``trailing``; with ``min_len``, the dim before them must hold at least that many entries; with ``finite``,
    no NaN or infinity."""
    trailing = tuple(trailing)
    if not isinstance(x, Tensor):
        raise ValueError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    need = len(trailing) if min_dims is None else min_dims
    if x.dim() < need or tuple(x.shape[x.dim() - len(trailing):]) != trailing:
        shape = ", ".join(["...", *(["N"] if min_len is not None else []), *(str(s) for s in trailing)])
        raise ValueError(f"{name} must have shape [{shape}] (at least {need} dims), got {tuple(x.shape)}")
    if min_len is not None and x.shape[-len(trailing) - 1] < min_len:
        raise ValueError(f"{name} must have at least {min_len} entries along dim {-len(trailing) - 1}, got shape "
                         f"{tuple(x.shape)}")
    if finite and not torch.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or infinite values")


def check_mask(mask: Tensor, name: str, shape: Sequence[int]) -> None:
    """``mask`` must be a bool tensor of exactly ``shape``."""
    if not isinstance(mask, Tensor) or mask.dtype != torch.bool:
        raise ValueError(f"{name} must be a bool torch.Tensor")
    if tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{name} must have shape {list(shape)}, got {list(mask.shape)}")
