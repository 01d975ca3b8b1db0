"""The planner contract of RoXDrive and the planners that ship with it.

A planner maps an observation to K scored candidate trajectories (paper Sec. 4.3 (dense safety-aware scoring),
first paragraph: the policy pi_theta(k | s) is a distribution over trajectory candidates; App. F: an
anchor-selection head over a fixed anchor vocabulary plus an offset regression
head). ``Planner.forward(obs) -> PlannerOutput(trajectories [B, K, n, 3], logits [B, K])``:

* ``obs`` is a ``roxdrive.batches.Observation`` or anything with its fields (an ``ImitationBatch``
  has them): ``frames [B, T_h, C, 3, H, W]`` in [0, 1] (oldest first, last = now), ``speed [B]`` m/s,
  ``acceleration [B]`` m/s^2, ``command [B]`` long (0 left, 1 straight, 2 right).
* ``trajectories`` are in the ego frame of the current frame (x forward, y left; metres; yaw in rad,
  wrapped to [-pi, pi)); point i is at time ``(i + 1) / frame_rate`` s. Candidate k is vocabulary anchor
  k plus a predicted offset. ``logits`` are unnormalized scores; the policy is ``softmax(logits)``.
* ``vocabulary`` is a ``[K, n, 3]`` buffer (saved in ``state_dict``), set from a vocabulary file with
  ``set_vocabulary`` (``roxdrive.vocabulary``).
* ``head_parameters()`` are the classification (anchor-selection) and regression (offset) layers, trained at
  the base learning rate in RL; ``backbone_parameters()`` are the other trainable parameters (0.1x in RL).

Wrapping an external planner (``ModulePlanner``): write a thin ``nn.Module`` whose ``forward(obs)`` builds
the planner's own inputs from the observation fields and returns ``(logits [B, K], offsets [B, K, n, 3])``
or a dict ``{"logits", "offsets"}`` (or ``{"logits", "trajectories"}`` for absolute candidates), and point
``ModulePlanner.module`` at it with a ``class_path``:

* DiffusionDrive: its truncated-diffusion decoder already refines K anchors and scores them; return the
  per-anchor classification scores as ``logits`` and the denoised trajectories as ``trajectories``
  (resampled to the data rate), and name the score/regression branches in ``head_modules``.
* SparseDrive: the motion planner's mode queries are the candidates: return ``plan_cls`` as ``logits`` and
  ``plan_reg`` (cumulative, in the ego frame) as ``trajectories`` for the command-selected modes.
* TransFuser: the stock model regresses one trajectory; add an anchor-selection head and an offset head on its
  fused feature (as the paper does), i.e. exactly ``CameraPlanner``'s heads on TransFuser's backbone.
* A VLA: score each vocabulary anchor (e.g. the log-likelihood of its action tokens, or a value head on the
  anchor's embedding) as ``logits`` and return zero ``offsets``; ``head_modules`` names the scoring head.

If the wrapped planner runs at another rate or horizon, resample its output to the data's ``n`` points at
12 Hz inside the wrapper: the vocabulary and every metric assume the data rate.
"""

from __future__ import annotations

import inspect
import json
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from roxdrive.geometry import wrap_angle
from roxdrive.vocabulary import Vocabulary

NUM_COMMANDS = 3


@dataclass
class PlannerOutput:
    """K scored candidates per observation.

    trajectories [B, K, n, 3] (x, y m; yaw rad) in the ego frame of the current frame (x forward, y left)
    logits       [B, K] unnormalized anchor-selection scores; pi(k | s) = softmax(logits)[k]
    """

    trajectories: Tensor
    logits: Tensor

    def __post_init__(self) -> None:
        t, z = self.trajectories, self.logits
        if t.dim() != 4 or t.shape[-1] != 3:
            raise ValueError(f"PlannerOutput.trajectories must have shape [B, K, n, 3], got {tuple(t.shape)}")
        if tuple(z.shape) != tuple(t.shape[:2]):
            raise ValueError(f"PlannerOutput.logits must have shape [B, K] = {list(t.shape[:2])}, got {tuple(z.shape)}")

    def best(self) -> Tensor:
        """``[B, n, 3]`` the highest-scoring candidate of each observation (the open-loop plan)."""
        index = self.logits.argmax(dim=-1)  # (B,)
        return self.trajectories[torch.arange(len(index), device=index.device), index]


def _status_features(obs: Any, speed_scale: float, accel_scale: float) -> Tensor:
    """``[B, 5]`` ego status: speed / speed_scale, acceleration / accel_scale, one-hot command (3)."""
    command = obs.command.long()
    if command.min() < 0 or command.max() >= NUM_COMMANDS:
        raise ValueError(f"obs.command must hold 0 (left), 1 (straight) or 2 (right), got {command.unique().tolist()}")
    one_hot = F.one_hot(command, NUM_COMMANDS).to(obs.speed.dtype)
    return torch.cat([obs.speed[:, None] / speed_scale, obs.acceleration[:, None] / accel_scale, one_hot], dim=-1)


class Planner(nn.Module, ABC):
    """Base class of every planner: the contract in this module's docstring.

    Args:
        num_anchors: K, the vocabulary size (the number of candidates).
        horizon: n, points per trajectory at the data rate (36 = 3 s at 12 Hz).
    """

    vocabulary: Tensor

    def __init__(self, num_anchors: int, horizon: int):
        super().__init__()
        if num_anchors < 1 or horizon < 1:
            raise ValueError(f"num_anchors={num_anchors}, horizon={horizon}: both must be >= 1")
        self.num_anchors, self.horizon = num_anchors, horizon
        self.register_buffer("vocabulary", torch.zeros(num_anchors, horizon, 3))
        self._vocabulary_checked = False

    def save_init_args(self, init_locals: dict[str, Any], ignore: tuple[str, ...] = ()) -> None:
        """Record this class's own ``__init__`` arguments (``locals()``) as ``hparams``, which ``config`` serializes
        (only the class's own: a planner built inside another module's ``__init__`` records nothing of it)."""
        names = [n for n in inspect.signature(type(self).__init__).parameters if n != "self" and n not in ignore]
        self._init_args = {n: init_locals[n] for n in names}

    @property
    def hparams(self) -> dict[str, Any]:
        """The ``__init__`` arguments ``save_init_args`` recorded (empty when it was not called)."""
        return dict(self.__dict__.get("_init_args", {}))

    def set_vocabulary(self, anchors: Tensor | Vocabulary) -> None:
        """Copy ``anchors [K, n, 3]`` (ego frame) into the ``vocabulary`` buffer; K and n must match."""
        anchors = anchors.anchors if isinstance(anchors, Vocabulary) else anchors
        if tuple(anchors.shape) != tuple(self.vocabulary.shape):
            raise ValueError(f"vocabulary has shape {list(anchors.shape)}, but this planner has K={self.num_anchors} "
                             f"anchors of n={self.horizon} points; set num_anchors/horizon to match the file")
        with torch.no_grad():
            self.vocabulary.copy_(anchors)
        self._vocabulary_checked = False

    def anchors(self) -> Tensor:
        """The ``[K, n, 3]`` vocabulary, checked (once) to have been set."""
        if not self._vocabulary_checked:
            if not torch.any(self.vocabulary != 0):
                raise ValueError(f"{type(self).__name__}: the vocabulary is not set; call set_vocabulary(...) with a "
                                 "file from `python -m roxdrive.vocabulary build` or load a checkpoint")
            self._vocabulary_checked = True
        return self.vocabulary

    def refine(self, offsets: Tensor) -> Tensor:
        """Candidates ``[B, K, n, 3]``: the anchors plus ``offsets [B, K, n, 3]``, yaw wrapped to [-pi, pi)."""
        traj = self.anchors() + offsets  # (B, K, n, 3)
        return torch.cat([traj[..., :2], wrap_angle(traj[..., 2:])], dim=-1)

    @abstractmethod
    def forward(self, obs: Any) -> PlannerOutput:
        """Score K candidates for each observation (see the module docstring for ``obs``)."""

    @abstractmethod
    def head_parameters(self) -> list[nn.Parameter]:
        """The classification and regression layers (base learning rate in RL)."""

    def backbone_parameters(self) -> list[nn.Parameter]:
        """Every other trainable parameter (0.1x the base learning rate in RL)."""
        head = {id(p) for p in self.head_parameters()}
        return [p for p in self.parameters() if p.requires_grad and id(p) not in head]

    def config(self) -> dict[str, Any] | None:
        """``{"class_path", "init_args"}`` that rebuilds this planner, or None when it cannot be serialized."""
        cls = type(self)
        init_args = dict(self.hparams)
        try:
            json.dumps(init_args)
        except TypeError:
            return None
        return {"class_path": f"{cls.__module__}.{cls.__qualname__}", "init_args": init_args}


class AnchorHeadPlanner(Planner):
    """A planner that encodes each observation into a scene feature ``f [B, d]`` read by the paper's two heads
    (App. F: an anchor-selection head and an offset regression head):

    * Anchor-selection head (one logit per anchor): ``z_k = w_k . f - ADE(p, anchor_k) / tau``, a free linear
      score of the scene feature ``f`` plus a soft nearest-anchor prior: ``p [n, 2]`` is a coarse path
      regressed from ``f``, ``ADE`` the mean (x, y) distance and ``tau`` (m) a learned temperature. Both are
      trained by the cross-entropy alone.
    * Offset regression head: each anchor is embedded from its (x, y, yaw) sequence relative to the coarse path
      (``anchor - (p, 0)``, so the embedding says how the anchor departs from what the scene suggests), and a
      per-anchor query ``MLP(GELU(LN(f + anchor embedding)))`` regresses n x 3 offsets added to the anchor
      (zero-initialized, so training starts from the vocabulary).

    Subclasses call ``build_heads(d, temperature)`` in ``__init__`` and return ``heads(f)`` from ``forward``.
    """

    def build_heads(self, hidden_dim: int, temperature: float) -> None:
        """Create the two heads on a ``hidden_dim``-wide scene feature; ``temperature`` is the initial tau (m)."""
        if hidden_dim < 1 or not temperature > 0:
            raise ValueError(f"{type(self).__name__}: the heads need hidden_dim={hidden_dim} >= 1 and "
                             f"temperature={temperature} > 0")
        num_anchors, horizon = self.num_anchors, self.horizon
        self.classification_head = nn.Linear(hidden_dim, num_anchors)
        self.path_head = nn.Linear(hidden_dim, horizon * 2)
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature)))
        self.anchor_input = nn.Linear(horizon * 3, hidden_dim)
        self.anchor_encoder = nn.Sequential(nn.LayerNorm(hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        self.query_norm = nn.LayerNorm(hidden_dim)
        self.query = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.GELU())
        self.regression_head = nn.Linear(hidden_dim, horizon * 3)
        nn.init.zeros_(self.regression_head.weight)
        nn.init.zeros_(self.regression_head.bias)

    def heads(self, scene: Tensor) -> PlannerOutput:
        """The K candidates and logits of scene features ``scene [B, d]``."""
        b = scene.shape[0]
        anchors = self.anchors()  # (K, n, 3)
        path = self.path_head(scene).view(b, 1, self.horizon, 2)  # (B, 1, n, 2)
        prior = torch.linalg.vector_norm(anchors[None, ..., :2] - path, dim=-1).mean(-1)  # (B, K) ADE in m
        logits = self.classification_head(scene) - prior / self.log_temperature.exp()  # (B, K)
        # anchor_input(anchor - (p, 0)), computed as anchor_input(anchor) - W (p, 0): O((B + K) n d), not O(B K n d)
        relative_path = F.pad(path[:, 0], (0, 1)).flatten(1)  # (B, n*3), yaw channel 0
        embedded = self.anchor_input(anchors.flatten(1))[None] - F.linear(relative_path, self.anchor_input.weight)[:, None]
        anchor = self.anchor_encoder(embedded)  # (B, K, d)
        query = self.query(F.gelu(self.query_norm(scene[:, None] + anchor)))  # (B, K, d)
        offsets = self.regression_head(query).view(b, self.num_anchors, self.horizon, 3)  # (B, K, n, 3)
        return PlannerOutput(trajectories=self.refine(offsets), logits=logits)

    def head_parameters(self) -> list[nn.Parameter]:
        return [*self.classification_head.parameters(), *self.path_head.parameters(), self.log_temperature,
                *self.regression_head.parameters()]


class CameraPlanner(AnchorHeadPlanner):
    """A small camera planner, TransFuser-like in spirit: frames + ego status -> feature -> the two heads.

    The history frames of every camera are stacked on channels (early fusion) and encoded by a CNN (a
    4 x 4 stride-4 patchify stem, then stride-2 3 x 3 stages) pooled to a 4 x 8 grid (so it keeps where
    things are). The ego status (speed, acceleration, one-hot driving command) joins through an MLP; speed and
    acceleration also enter as sinusoidal features ``sin / cos(2^j pi x / 2)``, j < ``status_frequencies``,
    so that the fine speed differences that separate neighbouring anchors are one layer away.

    The heads are ``AnchorHeadPlanner``'s on the fused scene feature.

    Args:
        num_anchors: K (the vocabulary file must hold K anchors).
        horizon: n points per trajectory (36 = 3 s at 12 Hz; the data's ``future_frames``).
        history_frames: T_h frames per observation (the data's ``history_frames``).
        cameras: C cameras per frame (the data's ``len(cameras)``).
        channels: output channels of the stem, then of each stride-2 stage.
        hidden_dim: width d of the scene feature, the anchor embedding and the per-anchor query.
        speed_scale: m/s that maps to 1 in the status input; accel_scale: m/s^2 likewise.
        status_frequencies: sinusoidal frequencies per status scalar (0: the raw scalars only).
        temperature: initial tau (m) of the nearest-anchor prior.
    """

    def __init__(self, num_anchors: int = 128, horizon: int = 36, history_frames: int = 3, cameras: int = 1,
                 channels: tuple[int, ...] = (32, 64, 64), hidden_dim: int = 128, speed_scale: float = 10.0,
                 accel_scale: float = 3.0, status_frequencies: int = 8, temperature: float = 1.0):
        super().__init__(num_anchors, horizon)
        self.save_init_args(locals())
        if not channels or min(channels) < 1 or hidden_dim < 1 or history_frames < 1 or cameras < 1:
            raise ValueError("CameraPlanner: channels must be non-empty and positive; hidden_dim, history_frames and "
                             "cameras must be >= 1")
        if status_frequencies < 0 or not temperature > 0:
            raise ValueError(f"CameraPlanner: status_frequencies={status_frequencies} must be >= 0 and "
                             f"temperature={temperature} > 0")
        self.history_frames, self.cameras = history_frames, cameras
        self.speed_scale, self.accel_scale = speed_scale, accel_scale
        c_in = history_frames * cameras * 3
        layers: list[nn.Module] = [nn.Conv2d(c_in, channels[0], 4, stride=4), nn.GroupNorm(min(8, channels[0]),
                                                                                           channels[0]), nn.GELU()]
        c_in = channels[0]
        for c_out in channels[1:]:
            layers += [nn.Conv2d(c_in, c_out, 3, stride=2, padding=1), nn.GroupNorm(min(8, c_out), c_out), nn.GELU()]
            c_in = c_out
        layers += [nn.AdaptiveAvgPool2d((4, 8)), nn.Flatten(), nn.Linear(c_in * 32, hidden_dim), nn.GELU()]
        self.image_encoder = nn.Sequential(*layers)
        self.register_buffer("status_freqs", 2.0 ** torch.arange(status_frequencies) * math.pi / 2, persistent=False)
        self.status_encoder = nn.Sequential(nn.Linear(2 + NUM_COMMANDS + 4 * status_frequencies, hidden_dim), nn.GELU())
        self.fusion = nn.Sequential(nn.Linear(2 * hidden_dim, hidden_dim), nn.GELU(), nn.Linear(hidden_dim, hidden_dim))
        self.build_heads(hidden_dim, temperature)

    def forward(self, obs: Any) -> PlannerOutput:
        frames = obs.frames
        if frames.dim() != 6 or frames.shape[1] != self.history_frames or frames.shape[2] != self.cameras:
            raise ValueError(f"obs.frames must have shape [B, T_h={self.history_frames}, C={self.cameras}, 3, H, W], "
                             f"got {tuple(frames.shape)}")
        image = self.image_encoder(frames.flatten(1, 3) - 0.5)  # (B, d)
        status = _status_features(obs, self.speed_scale, self.accel_scale)  # (B, 5)
        phase = status[:, :2, None] * self.status_freqs  # (B, 2, F)
        status = torch.cat([status, phase.sin().flatten(1), phase.cos().flatten(1)], dim=-1)  # (B, 5 + 4F)
        return self.heads(self.fusion(torch.cat([image, self.status_encoder(status)], dim=-1)))  # scene (B, d)


class ConstantVelocityPlanner(Planner):
    """Baseline with K = 1: drive straight ahead at the current (signed, longitudinal) speed.

    Point i is ``(speed * (i + 1) / frame_rate, 0, 0)`` in the ego frame. No parameters; the vocabulary is
    the unit-speed straight line, scaled by the speed.

    Args:
        horizon: n points (36 = 3 s at 12 Hz); frame_rate: Hz of the points (12 in the paper).
    """

    def __init__(self, horizon: int = 36, frame_rate: float = 12.0):
        super().__init__(1, horizon)
        self.save_init_args(locals())
        if frame_rate <= 0:
            raise ValueError(f"frame_rate={frame_rate}: must be > 0")
        unit = torch.zeros(1, horizon, 3)
        unit[0, :, 0] = torch.arange(1, horizon + 1) / frame_rate
        self.set_vocabulary(unit)

    def forward(self, obs: Any) -> PlannerOutput:
        speed = obs.speed
        trajectories = speed[:, None, None, None] * self.anchors()[None]  # (B, 1, n, 3)
        return PlannerOutput(trajectories=trajectories, logits=speed.new_zeros(len(speed), 1))

    def head_parameters(self) -> list[nn.Parameter]:
        return []


class ModulePlanner(Planner):
    """Adapter: any ``nn.Module`` whose ``forward(obs)`` returns candidate scores and offsets becomes a Planner.

    The wrapped module returns ``(logits [B, K], offsets [B, K, n, 3])``, or a dict with ``logits`` and
    either ``offsets`` (added to the vocabulary anchors) or ``trajectories`` (absolute candidates, ego
    frame). From a config::

        model:
          init_args:
            planner:
              class_path: roxdrive.planner.ModulePlanner
              init_args:
                num_anchors: 256
                horizon: 36
                head_modules: [score_head, offset_head]
                module: {class_path: my_package.MyPlannerWrapper, init_args: {...}}

    Args:
        module: the wrapped planner (instantiated by jsonargparse from its ``class_path``).
        num_anchors: K; horizon: n (must match the module's outputs and the vocabulary file).
        head_modules: dotted names (inside ``module``) of its classification and regression layers. None:
            use ``module.head_parameters()``, which the module must then define.
    """

    def __init__(self, module: nn.Module, num_anchors: int, horizon: int, head_modules: list[str] | None = None):
        super().__init__(num_anchors, horizon)
        self.save_init_args(locals(), ignore=("module",))
        self.module = module
        if head_modules is None:
            if not callable(getattr(module, "head_parameters", None)):
                raise ValueError(f"ModulePlanner: {type(module).__name__} has no head_parameters(); name its "
                                 "classification/regression layers in head_modules")
        else:
            names = dict(module.named_modules())
            missing = [name for name in head_modules if name not in names]
            if missing:
                raise ValueError(f"ModulePlanner: head_modules {missing} are not submodules of {type(module).__name__} "
                                 f"(it has {sorted(n for n in names if n)})")
        self.head_modules = head_modules

    def forward(self, obs: Any) -> PlannerOutput:
        out = self.module(obs)
        if isinstance(out, dict):
            if "logits" not in out or ("offsets" in out) == ("trajectories" in out):
                raise ValueError(f"{type(self.module).__name__} returned a dict with keys {sorted(out)}; it needs "
                                 "'logits' and exactly one of 'offsets' or 'trajectories'")
            logits = out["logits"]
            offsets, absolute = out.get("offsets"), out.get("trajectories")
        elif isinstance(out, (tuple, list)) and len(out) == 2:
            (logits, offsets), absolute = out, None
        else:
            raise ValueError(f"{type(self.module).__name__} must return (logits, offsets) or a dict, got {type(out)}")
        candidates = absolute if absolute is not None else offsets
        expected = (len(logits), self.num_anchors, self.horizon, 3)
        if tuple(candidates.shape) != expected or tuple(logits.shape) != expected[:2]:
            raise ValueError(f"{type(self.module).__name__} returned logits {tuple(logits.shape)} and "
                             f"{'trajectories' if absolute is not None else 'offsets'} {tuple(candidates.shape)}; "
                             f"expected [B, K={self.num_anchors}] and [B, K, n={self.horizon}, 3]")
        trajectories = self.refine(offsets) if absolute is None else absolute
        return PlannerOutput(trajectories=trajectories, logits=logits)

    def head_parameters(self) -> list[nn.Parameter]:
        if self.head_modules is None:
            return list(self.module.head_parameters())
        return [p for name in self.head_modules for p in self.module.get_submodule(name).parameters()]

    def config(self) -> dict[str, Any] | None:
        """None: the wrapped module's own arguments are known only to the config that built it."""
        return None


def parameter_groups(planner: Planner, lr: float, backbone_lr_scale: float = 0.1,
                     weight_decay: float = 0.0) -> list[dict[str, Any]]:
    """Optimizer groups: the heads at ``lr``, the rest at ``backbone_lr_scale * lr`` (paper App. F:
    classification/regression layers at the base rate, other layers at 0.1x)."""
    groups = [(planner.head_parameters(), lr), (planner.backbone_parameters(), backbone_lr_scale * lr)]
    return [{"params": p, "lr": r, "weight_decay": weight_decay} for p, r in groups if p]
