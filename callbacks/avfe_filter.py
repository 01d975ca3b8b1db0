"""AVFEFilter: keep the action-faithful world-model rollouts (paper Algorithm 2, Eq. 22, App. F).

Eligibility (appendix: "AVFE is applied only when a rollout contains a world-model observation subsequently
consumed by the policy and its ego speed remains above 0.6 m/s"): a rollout is AVFE-eligible iff

* the policy consumed at least one generated frame (``RolloutRecord.consumed_generated``): a rollout whose decisions
  all came from logged frames cannot have been misled by the world model, and
* its commanded ego speed stays above ``min_speed`` at every executed frame (speed = |p_t - p_{t-1}| *
  frame_rate on the commanded poses, ``roxdrive.faithfulness.low_speed_mask``): near standstill the relative
  errors of Eq. 22 are dominated by jitter.

Ineligible rollouts are KEPT (the AVFE has no reliable verdict on them, so they are treated as faithful);
eligible ones are kept iff ``S_g <= eta``. Sessions the world model failed are not scored and not judged here;
the GRPO module drops them with its own ``is_session_failed`` mask. With this callback absent every rollout is
kept (the paper's "RL w. All Rollouts" ablation).
"""

from __future__ import annotations

import lightning.pytorch as pl
import torch
from torch import Tensor

from roxdrive.avfe import AVFE
from roxdrive.faithfulness import Estimator, FilterResult, faithful_mask, judge_record
from roxdrive.rollout import RolloutRecord


class AVFEFilter(pl.Callback):
    """Owns the frozen AVFE E_phi and eta; :meth:`filter` returns the faithful mask of a group of rollouts.

    In ``setup`` it attaches itself to the GRPO module (``pl_module.avfe_filter``, a
    ``roxdrive.faithfulness.RolloutFilter``), which calls :meth:`filter` on every rollout record (Algorithm 1:
    "Get G using E_phi by Algorithm 2"); ``teardown`` detaches it.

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

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Load the frozen AVFE (wrong-stage or missing checkpoints raise ``CheckpointError``) and attach."""
        if not hasattr(pl_module, "avfe_filter"):
            raise ValueError(f"AVFEFilter is a callback of the GRPO stage; {type(pl_module).__name__} has no "
                             "avfe_filter to attach to")
        observed = getattr(getattr(pl_module, "world_model", None), "observed_history", None)
        if observed is not None:
            raise ValueError(f"AVFEFilter reads the rollouts' front video, but the GRPO world model is built with "
                             f"observed_history={observed}, which draws only the planner's frames and keeps no "
                             "video: remove observed_history from the world model's init_args")
        self.generator = torch.Generator().manual_seed(self.seed + trainer.global_rank)
        if self.estimator is None:
            self.avfe = AVFE.from_checkpoint(self.checkpoint)
            self.estimator = self.avfe.estimate_trajectory
        pl_module.avfe_filter = self

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        pl_module.avfe_filter = None

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Move the AVFE to the policy's device (known only once the strategy has placed the module)."""
        if self.avfe is not None:
            self.avfe.to(pl_module.device)

    def _check_estimator(self) -> None:
        if self.estimator is None:
            raise RuntimeError("AVFEFilter has no estimator: it is loaded in setup(); outside a Trainer build it "
                               "with AVFEFilter.from_estimator(...)")

    def _device(self) -> torch.device:
        return next(self.avfe.parameters()).device if self.avfe is not None else torch.device("cpu")

    def filter(self, record: RolloutRecord) -> FilterResult:
        """Faithful mask ``[B, G]`` of a rollout record (``roxdrive.rollout``, any group mode): Algorithm 2 with this
        filter's estimator, thresholds and noise stream (``roxdrive.faithfulness.judge_record``: each rollout is
        judged on its frames up to its first terminal point)."""
        self._check_estimator()
        return judge_record(self.estimator, record, self.eta, self.min_speed, self.frame_rate, self.sampler_steps,
                            self.generator, self._device())

    def faithful_mask(self, video: Tensor, commanded: Tensor, frames_executed: Tensor, consumed_generated: Tensor,
                      is_session_failed: Tensor) -> FilterResult:
        """``roxdrive.faithfulness.faithful_mask`` with this filter's estimator, thresholds and noise stream."""
        self._check_estimator()
        return faithful_mask(self.estimator, video, commanded, frames_executed, consumed_generated, is_session_failed,
                             self.eta, self.min_speed, self.frame_rate, self.sampler_steps, self.generator,
                             self._device())


class OracleFilter(pl.Callback):
    """The filter ablation's upper bound: keeps exactly the sessions the world model drew as faithful.

    It reads the world model's own error draw (``RolloutRecord.is_faithful``, the embedded world model's
    ``is_faithful`` state), so it measures what a perfect AVFE would buy and, against ``AVFEFilter``, what the
    AVFE's own errors cost (docs/results.md; the paper has no such row). Every rollout counts as judged
    (``is_eligible`` all True, ``score`` NaN). A training world model that draws no faithfulness is refused in
    ``on_fit_start``: the oracle would keep everything and look like the unfiltered run.
    """

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        """Attach to the GRPO module (``pl_module.avfe_filter``)."""
        if not hasattr(pl_module, "avfe_filter"):
            raise ValueError(f"OracleFilter is a callback of the GRPO stage; {type(pl_module).__name__} has no "
                             "avfe_filter to attach to")
        pl_module.avfe_filter = self

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        """Refuse a training world model that draws no faithfulness (its sessions would all count as faithful)."""
        if not hasattr(pl_module.world_model, "unfaithful_prob"):
            raise ValueError("OracleFilter needs a world model that reports which sessions it drew unfaithful "
                             f"(roxdrive.world_model.EmbeddedWorldModel); got {type(pl_module.world_model).__name__}")

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        pl_module.avfe_filter = None

    def filter(self, record: RolloutRecord) -> FilterResult:
        """``is_faithful [B, G]`` = the world model's own draw; failed sessions are dropped by the GRPO module."""
        truth = record.is_faithful
        return FilterResult(truth.clone(), torch.ones_like(truth), torch.full(truth.shape, float("nan")))
