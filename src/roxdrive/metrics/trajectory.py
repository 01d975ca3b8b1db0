"""Inverse-dynamics trajectory metrics of composed action tokens (paper Table 1: 3 s / 6 s ADE and 6 s FDE,
SE(3)-composed and strict SE(2); Table 2: mean / final rotation error in degrees).

Every metric compares predicted and ground-truth action tokens ``[B, L, 9]`` (see :mod:`roxdrive.geometry`)
after composing both with Phi_h (:func:`roxdrive.geometry.compose_tokens`), so errors are positions (m) and
rotations in the ego frame of the window's first frame. States are sums and counts reduced with ``sum``, so
torchmetrics synchronises them across DDP ranks. A window of ``L`` tokens covers the horizons of at most
``L / frame_rate`` seconds; longer horizons are skipped for it (one warning per metric), and ``compute``
reports only the horizons some window covered.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor
from torchmetrics import Metric
from torchmetrics.utilities import rank_zero_warn

from roxdrive.checks import check_tensor
from roxdrive.flow import horizon_frames
from roxdrive.geometry import compose_tokens, tokens_to_poses


def _check_pair(pred_tokens: Tensor, true_tokens: Tensor) -> None:
    if pred_tokens.shape != true_tokens.shape:
        raise ValueError(f"pred_tokens {tuple(pred_tokens.shape)} and true_tokens {tuple(true_tokens.shape)} must match")
    check_tensor(pred_tokens, "tokens", (9,), min_dims=2, min_len=1)


def displacement_errors(pred_tokens: Tensor, true_tokens: Tensor, se2: bool = False) -> Tensor:
    """Position error after each token, ``[..., L, 9] x 2 -> [..., L]`` (m, first-frame ego frame).

    ``|p_hat_h - p_h|`` with positions from Phi_h; ``se2`` composes in strict SE(2) (Eq. 14).
    """
    _check_pair(pred_tokens, true_tokens)
    pred, _ = compose_tokens(pred_tokens, se2=se2)
    true, _ = compose_tokens(true_tokens, se2=se2)
    return torch.linalg.vector_norm(pred - true, dim=-1)


def rotation_errors(pred_tokens: Tensor, true_tokens: Tensor) -> Tensor:
    """Geodesic angle between composed SE(3) rotations after each token, ``[..., L, 9] x 2 -> [..., L]`` (rad).

    ``angle(R_hat_h^T R_h) = atan2(|vee(M - M^T)| / 2, (tr M - 1) / 2)`` in [0, pi], stable near 0 and pi.
    """
    _check_pair(pred_tokens, true_tokens)
    pred = tokens_to_poses(pred_tokens)[..., 1:, :3, :3]
    true = tokens_to_poses(true_tokens)[..., 1:, :3, :3]
    m = pred.transpose(-1, -2) @ true  # (..., L, 3, 3)
    vee = torch.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], dim=-1)
    trace = m.diagonal(dim1=-2, dim2=-1).sum(-1)
    return torch.atan2(torch.linalg.vector_norm(vee, dim=-1) / 2.0, (trace - 1.0) / 2.0)


def _horizon_name(seconds: float) -> str:
    return f"{seconds:g}s"


class DisplacementError(Metric):
    """ADE and FDE of composed trajectories at horizons in seconds (paper Table 1).

    ``ade_<h>s`` = mean over windows of the mean position error over tokens ``1..h``; ``fde_<h>s`` = mean
    over windows of the error after token ``h`` (``h = round(seconds * frame_rate)`` tokens). Keys get
    ``prefix`` (e.g. ``"se2_"``).

    Args:
        frame_rate: token rate (Hz), 12 for every shipped source.
        ade_horizons_s: ADE horizons (s), default (3, 6).
        fde_horizons_s: FDE horizons (s), default (6,).
        se2: compose in strict SE(2) instead of SE(3).
        prefix: prepended to every key of :meth:`compute`.
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(
        self,
        frame_rate: float = 12.0,
        ade_horizons_s: Sequence[float] = (3.0, 6.0),
        fde_horizons_s: Sequence[float] = (6.0,),
        se2: bool = False,
        prefix: str = "",
        **kwargs,
    ):
        super().__init__(**kwargs)
        self.frame_rate = float(frame_rate)
        self.se2 = se2
        self.prefix = prefix
        self.horizons = {"ade": tuple(float(h) for h in ade_horizons_s), "fde": tuple(float(h) for h in fde_horizons_s)}
        for kind, hs in self.horizons.items():
            horizon_frames(hs, self.frame_rate, 1)  # validates: positive, distinct after rounding
            self.add_state(f"{kind}_sum", torch.zeros(len(hs), dtype=torch.float64), dist_reduce_fx="sum")
            self.add_state(f"{kind}_count", torch.zeros(len(hs), dtype=torch.float64), dist_reduce_fx="sum")
        self._warned = False

    def update(self, pred_tokens: Tensor, true_tokens: Tensor) -> None:
        """Accumulate ``[B, L, 9]`` predicted / ground-truth tokens of B windows."""
        error = displacement_errors(pred_tokens, true_tokens, se2=self.se2).double()  # (B, L)
        num_tokens = error.shape[-1]
        for kind, hs in self.horizons.items():
            kept, dropped = horizon_frames(hs, self.frame_rate, num_tokens)
            covered = [i for i, h in enumerate(hs) if h not in dropped]
            if dropped and not self._warned:
                rank_zero_warn(
                    f"{type(self).__name__}: windows of {num_tokens} tokens ({num_tokens / self.frame_rate:g} s) "
                    f"do not cover horizons {dropped} s; those are reported only over windows that cover them"
                )
                self._warned = True
            sums, counts = getattr(self, f"{kind}_sum"), getattr(self, f"{kind}_count")
            for i, h in zip(covered, kept, strict=True):
                per_window = error[..., :h].mean(-1) if kind == "ade" else error[..., h - 1]  # (B,)
                sums[i] += per_window.sum()
                counts[i] += per_window.numel()

    def compute(self) -> dict[str, Tensor]:
        """``{prefix + "ade_3s": m, ...}`` for every horizon covered by at least one window."""
        out = {}
        for kind, hs in self.horizons.items():
            sums, counts = getattr(self, f"{kind}_sum"), getattr(self, f"{kind}_count")
            for i, h in enumerate(hs):
                if counts[i] > 0:
                    out[f"{self.prefix}{kind}_{_horizon_name(h)}"] = (sums[i] / counts[i]).float()
        return out


class RotationError(Metric):
    """Mean and final geodesic rotation error of composed SE(3) trajectories in degrees (paper Table 2).

    ``rot_mean_deg`` = mean over windows of the mean over all tokens; ``rot_final_deg`` = mean over windows
    of the error after the last token. Keys get ``prefix``.
    """

    full_state_update = False
    higher_is_better = False
    is_differentiable = False

    def __init__(self, prefix: str = "", **kwargs):
        super().__init__(**kwargs)
        self.prefix = prefix
        self.add_state("mean_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("final_sum", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("count", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred_tokens: Tensor, true_tokens: Tensor) -> None:
        """Accumulate ``[B, L, 9]`` predicted / ground-truth tokens of B windows."""
        error = torch.rad2deg(rotation_errors(pred_tokens, true_tokens).double())  # (B, L)
        self.mean_sum += error.mean(-1).sum()
        self.final_sum += error[..., -1].sum()
        self.count += error[..., -1].numel()

    def compute(self) -> dict[str, Tensor]:
        """``{prefix + "rot_mean_deg": m, prefix + "rot_final_deg": m}``; NaN before any update."""
        count = self.count if self.count > 0 else torch.tensor(math.nan, dtype=torch.float64)
        return {
            f"{self.prefix}rot_mean_deg": (self.mean_sum / count).float(),
            f"{self.prefix}rot_final_deg": (self.final_sum / count).float(),
        }

