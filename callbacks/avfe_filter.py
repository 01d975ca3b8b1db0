"""AVFEFilter: keep the action-faithful world-model rollouts (paper Algorithm 2, Eq. sr, appendix "More
Implementation Details").

Eligibility (appendix: "AVFE is applied only when a rollout contains a world-model observation subsequently
consumed by the policy and its ego speed remains above 0.6 m/s"): a rollout is AVFE-eligible iff

* the policy consumed at least one generated frame (``RolloutRecord.consumed_generated``): a rollout whose decisions
  all came from logged frames cannot have been misled by the world model, and
* its commanded ego speed stays above ``min_speed`` at every executed frame (speed = |p_t - p_{t-1}| *
  frame_rate on the commanded poses, ``roxdrive.faithfulness.low_speed_mask``): near standstill the relative
  errors of Eq. sr are dominated by jitter.

Ineligible rollouts are KEPT (the AVFE has no reliable verdict on them, so they are treated as faithful);
eligible ones are kept iff ``S_g <= eta``. Sessions the world model failed are not scored and not judged here;
the GRPO module drops them with its own ``is_session_failed`` mask. With this callback absent every rollout is
kept (the paper's "RL w. All Rollouts" ablation).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import lightning as L
import torch
from torch import Tensor

from roxdrive.avfe import AVFE
from roxdrive.evaluation import RolloutRecord
from roxdrive.faithfulness import faithfulness_score, low_speed_mask

#: estimate_trajectory(frames [N, T, 3, H, W], generator=...) -> [N, T-1, 3] ego poses in the first frame's frame
Estimator = Callable[..., Tensor]


class FilterResult(NamedTuple):
    """Per-rollout verdicts, each ``[B, G]``."""

    is_faithful: Tensor  #: bool: kept by the filter (ineligible, or eligible with S_g <= eta)
    is_eligible: Tensor  #: bool: AVFE-eligible (see the module docstring)
    score: Tensor  #: float: S_g of Eq. sr; NaN where not eligible


def avfe_eligible(consumed_generated: Tensor, commanded: Tensor, frames_executed: Tensor, frame_rate: float = 12.0,
                  min_speed: float = 0.6) -> Tensor:
    """AVFE eligibility of S rollouts (appendix "More Implementation Details").

    Args:
        consumed_generated: ``[S]`` bool, the policy consumed a generated frame.
        commanded: ``[S, T, 3]`` commanded poses (x, y m; yaw rad) of the executed frames, in the ego frame of
            the rollout start (the start pose is the origin); rows past ``frames_executed`` are ignored.
        frames_executed: ``[S]`` long, frames each rollout executed (<= T).
        frame_rate: Hz of the poses; min_speed: m/s the speed must stay above (paper 0.6).

    Returns:
        ``[S]`` bool; a rollout that executed no frame is not eligible.
    """
    if commanded.dim() != 3 or commanded.shape[-1] != 3:
        raise ValueError(f"commanded must have shape [S, T, 3], got {list(commanded.shape)}")
    S, T = commanded.shape[:2]
    if consumed_generated.shape != (S,) or frames_executed.shape != (S,):
        raise ValueError(f"consumed_generated and frames_executed must have shape [{S}], got "
                         f"{list(consumed_generated.shape)}, {list(frames_executed.shape)}")
    if T == 0:
        return torch.zeros(S, dtype=torch.bool)
    is_executed = torch.arange(T) < frames_executed[:, None]  # (S, T)
    safe = torch.where(is_executed[..., None], commanded, torch.zeros_like(commanded))  # NaN rows -> 0
    is_slow = low_speed_mask(safe.double(), frame_rate, min_speed) & is_executed  # (S, T)
    return consumed_generated & (frames_executed > 0) & ~is_slow.any(-1)


def judged_frames(frames_executed: Tensor, is_terminal: Tensor, terminal_index: Tensor, chunk_frames: int) -> Tensor:
    """Generated frames ``[B, G]`` the AVFE judges: all executed ones, or for a terminal rollout those up to and
    including its first terminal point (Sec. "Dense Safety-Aware Scoring": a terminal rollout "is stopped
    immediately").

    Args:
        frames_executed: ``[B, G]`` long, generated frames after the start frame.
        is_terminal: ``[B, G, L]`` bool, the valid terminal steps; terminal_index ``[B, G, L]`` long, the first
            terminal point (0-based) of each step's chunk.
        chunk_frames: frames per decision step.
    """
    has_terminal = is_terminal.any(-1)  # (B, G)
    step = is_terminal.int().argmax(-1)  # (B, G) the first terminal step
    point = terminal_index.gather(-1, step.unsqueeze(-1)).squeeze(-1)  # (B, G)
    through_terminal = step * chunk_frames + point + 1
    return torch.where(has_terminal, torch.minimum(frames_executed, through_terminal), frames_executed)


class AVFEFilter(L.Callback):
    """Owns the frozen AVFE E_phi and eta; :meth:`filter` returns the faithful mask of a group of rollouts.

    The GRPO module finds this callback in ``trainer.callbacks`` by type and calls :meth:`filter` on every
    rollout record (Algorithm 1: "Get G using E_phi by Algorithm 2").

    Args:
        checkpoint: the AVFE stage's checkpoint (``python train.py fit --config configs/avfe.yaml`` writes it);
            loaded in ``setup`` with ``AVFE.from_checkpoint``.
        eta: retention threshold on S_g (paper 0.75).
        min_speed: eligibility speed (m/s, paper 0.6); see the module docstring.
        frame_rate: Hz of the rollout frames (the data rate, 12 in the paper).
        sampler_steps: Euler steps of the AVFE's rectified-flow sampler.
        seed: seed of the sampler's starting noise (a per-rank generator: seed + global rank).
    """

    def __init__(self, checkpoint: str = "runs/avfe/checkpoints/last.ckpt", eta: float = 0.75, min_speed: float = 0.6,
                 frame_rate: float = 12.0, sampler_steps: int = 10, seed: int = 0):
        super().__init__()
        problems = []
        if not eta > 0:
            problems.append(f"eta={eta}: must be > 0")
        if min_speed < 0:
            problems.append(f"min_speed={min_speed}: must be >= 0")
        if not frame_rate > 0:
            problems.append(f"frame_rate={frame_rate}: must be > 0")
        if sampler_steps < 1:
            problems.append(f"sampler_steps={sampler_steps}: must be >= 1")
        if problems:
            raise ValueError("AVFEFilter: " + "; ".join(problems))
        self.checkpoint, self.eta, self.min_speed = checkpoint, float(eta), float(min_speed)
        self.frame_rate = float(frame_rate)
        self.sampler_steps, self.seed = sampler_steps, seed
        self.avfe: AVFE | None = None
        self.estimator: Estimator | None = None
        self.generator = torch.Generator().manual_seed(seed)

    @classmethod
    def from_estimator(cls, estimator: Estimator, **kwargs) -> AVFEFilter:
        """A filter around an already built estimator (an ``AVFE.estimate_trajectory`` or a test stand-in)."""
        out = cls(**kwargs)
        out.estimator = estimator
        return out

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        """Load the frozen AVFE (wrong-stage or missing checkpoints raise ``CheckpointError``)."""
        self.generator = torch.Generator().manual_seed(self.seed + trainer.global_rank)
        if self.estimator is None:
            self.avfe = AVFE.from_checkpoint(self.checkpoint)
            self.estimator = self.avfe.estimate_trajectory

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        """Move the AVFE to the policy's device (known only once the strategy has placed the module)."""
        if self.avfe is not None:
            self.avfe.to(pl_module.device)

    def _device(self) -> torch.device:
        return next(self.avfe.parameters()).device if self.avfe is not None else torch.device("cpu")

    def filter(self, record: RolloutRecord) -> FilterResult:
        """Faithful mask ``[B, G]`` of a rollout record (``roxdrive.evaluation.rollout`` or the tree rollout).

        A rollout is judged on its frames up to its first terminal point (``judged_frames``): the rest of a
        terminal chunk shows the ego driving through what it hit, which no world model renders faithfully.
        """
        frames = judged_frames(record.video_valid.sum(-1) - 1, record.is_terminal & record.is_valid,
                               record.terminal_index, record.chunk_frames)
        return self.faithful_mask(record.video, record.commanded_from_start(), frames, record.consumed_generated,
                                  record.is_session_failed)

    @torch.no_grad()
    def faithful_mask(self, video: Tensor, commanded: Tensor, frames_executed: Tensor, consumed_generated: Tensor,
                      is_session_failed: Tensor) -> FilterResult:
        """Faithful mask of B x G rollouts (Algorithm 2).

        Args:
            video: ``[B, G, 1 + T, 3, H, W]`` front frames: the start frame, then every generated frame.
            commanded: ``[B, G, T, 3]`` commanded poses in the ego frame of the rollout start (NaN after a stop).
            frames_executed: ``[B, G]`` long, frames each rollout executed.
            consumed_generated: ``[B, G]`` bool, the policy consumed a generated frame.
            is_session_failed: ``[B, G]`` bool, the world model failed (not sent to the AVFE, not eligible).

        The AVFE reads each eligible rollout's first ``1 + frames_executed`` frames (one AVFE batch per length)
        and its estimate is compared with the commanded poses (Eq. sr).
        """
        if self.estimator is None:
            raise RuntimeError("AVFEFilter has no estimator: it is loaded in setup(); outside a Trainer build it "
                               "with AVFEFilter.from_estimator(...)")
        B, G = frames_executed.shape
        flat = lambda x: x.reshape(B * G, *x.shape[2:]).cpu()  # noqa: E731  (B, G, ...) -> (S, ...)
        commanded, executed = flat(commanded), flat(frames_executed)
        is_eligible = avfe_eligible(flat(consumed_generated), commanded, executed, self.frame_rate, self.min_speed)
        is_eligible &= ~flat(is_session_failed)
        score = torch.full((B * G,), float("nan"), dtype=torch.float64)
        for t in torch.unique(executed[is_eligible]).tolist():  # one AVFE batch per rollout length
            index = torch.nonzero(is_eligible & (executed == t)).flatten()
            clip = video.reshape(B * G, *video.shape[2:])[index.to(video.device), : t + 1]  # (N, 1 + t, 3, H, W)
            clip = clip.to(self._device())
            estimated = self.estimator(clip, steps=self.sampler_steps, generator=self.generator)  # (N, t, 3)
            score[index] = faithfulness_score(estimated.double().cpu(), commanded[index, :t].double())
        is_faithful = ~is_eligible | (score <= self.eta)
        view = lambda x: x.view(B, G)  # noqa: E731  (S,) -> (B, G)
        return FilterResult(view(is_faithful), view(is_eligible), view(score))
