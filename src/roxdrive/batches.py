"""Typed batches of the shared DrivingDataModule, one per task, and the planner's ``Observation``; every shape is
documented here once (the world model builds ``Observation`` rows, so these types live in ``roxdrive``).

Legend (see ``roxdrive``): B windows/scenes, T frames, C cameras, H x W pixels, n future points at
the data rate (12 Hz), A agents (padded per batch), 9 = action token (3D translation + 6D rotation).
All trajectories are in the ego frame of the window's current frame (x forward, y left, yaw).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import torch

from roxdrive.scenes import Scene

if TYPE_CHECKING:  # batches sit below rendering in the import order: the type only
    from roxdrive.render import SceneRenderer

def build_datamodule(class_path: str, **init_args: Any) -> Any:
    """The DataModule that a config's ``class_path`` (``package.module.Class``) names, built with ``init_args``
    (the config decides the class: the package names no DataModule; its command lines, ``__main__`` modules,
    default to ``roxdrive.datamodules.DrivingDataModule``)."""
    module, _, name = class_path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as err:
        raise ValueError(f"DataModule class path {class_path!r} does not name a class ({err})") from err
    return cls(**init_args)


class _Movable:
    def to(self, device: torch.device | str):
        """Move every tensor field to ``device`` (Lightning calls this through ``transfer_batch_to_device``)."""
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                setattr(self, f.name, value.to(device))
        return self

    def __len__(self) -> int:
        return len(self.scene_id)


@dataclass
class Observation(_Movable):
    """What a planner sees at run time (an ``ImitationBatch`` carries the same fields, and more).

    frames [B, T_h, C, 3, H, W] float in [0, 1], oldest first; speed [B] m/s; acceleration [B] m/s^2;
    command [B] long (0 left, 1 straight, 2 right); scene_id list[str] (B).
    """

    frames: torch.Tensor
    speed: torch.Tensor
    acceleration: torch.Tensor
    command: torch.Tensor
    scene_id: list[str]


@dataclass
class ImitationBatch(_Movable):
    """``task: imitation`` — what a planner sees at run time, plus its expert target.

    frames         [B, T_h, C, 3, H, W] float in [0, 1]: observation history, oldest first, last = now
    speed          [B] m/s, acceleration [B] m/s^2 (longitudinal, finite differences of the log)
    command        [B] long: 0 left, 1 straight, 2 right
    future         [B, n, 3] expert future (x, y, yaw) at frames t+1..t+n, ego frame of frame t
    agents         [B, A, n, 5] logged agent boxes (x, y, yaw, length, width) at those frames, ego frame
    agents_valid   [B, A, n] bool; padded agents are False
    scene_id       list[str] (B); frame [B] long: index of the current frame in its scene
    """

    frames: torch.Tensor
    speed: torch.Tensor
    acceleration: torch.Tensor
    command: torch.Tensor
    future: torch.Tensor
    agents: torch.Tensor
    agents_valid: torch.Tensor
    scene_id: list[str]
    frame: torch.Tensor


@dataclass
class InverseDynamicsBatch(_Movable):
    """``task: inverse_dynamics`` — a front-view frame window and the ego motion between its frames.

    frames   [B, T, 3, H, W] float in [0, 1]: front camera, T = window frames
    tokens   [B, T-1, 9] relative-motion action tokens between adjacent frames (previous ego frame)
    poses    [B, T, 3] ego (x, y, yaw) of every frame in the ego frame of the first frame
    scene_id list[str] (B); frame [B] long: index of the window's first frame in its scene
    """

    frames: torch.Tensor
    tokens: torch.Tensor
    poses: torch.Tensor
    scene_id: list[str]
    frame: torch.Tensor


@dataclass
class ClosedLoopBatch(_Movable):
    """``task: closed_loop`` — initial states of B scenes and their whole logged context.

    scenes      list[Scene] (B): the full logged scene (agents, map, expert future) for the rollout
    start_frame [B] long: the rollout's initial frame (history frames before it are observed)
    scene_id    list[str] (B)
    renderers   list[SceneRenderer] (B) or None: each scene's renderer, when the loader built them
                (``DrivingDataModule(stream_renderers=True)``; the embedded world model adopts them)
    """

    scenes: list[Scene]
    start_frame: torch.Tensor
    scene_id: list[str]
    renderers: list[SceneRenderer] | None = None
