"""Rectified-Flow math of the Action-Vision Faithfulness Evaluator (paper Sec. 4.2: Eq. 5 as ``rf_interpolate``,
``rf_target`` and ``rf_loss``, the geometric term as ``geo_loss``; App. D and "More Implementation Details").

Noise convention: ``sigma = 0`` is clean data, ``sigma = 1`` is pure Gaussian noise; the straight path is
``a_sigma = (1 - sigma) a + sigma eps`` and its velocity ``d a_sigma / d sigma = eps - a``.
Sequences are batched as ``[B, L, D]`` (B sequences, L tokens, D numbers per token, D = 9 for
action tokens); ``sigma`` is one noise level per sequence, shape ``[B]`` (or already broadcastable).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from roxdrive.geometry import compose_tokens, wrap_angle


def _per_sequence(sigma: Tensor, like: Tensor) -> Tensor:
    """Reshape a per-sequence ``sigma [B]`` to ``[B, 1, ..., 1]`` so it broadcasts against ``like``."""
    if not isinstance(sigma, Tensor):
        raise ValueError(f"sigma must be a torch.Tensor, got {type(sigma).__name__}")
    if sigma.dim() == 1 and like.dim() > 1:
        if sigma.shape[0] != like.shape[0]:
            raise ValueError(
                f"sigma of shape {tuple(sigma.shape)} does not match batch of {tuple(like.shape)}"
            )
        return sigma.reshape(-1, *([1] * (like.dim() - 1)))
    try:
        torch.broadcast_shapes(sigma.shape, like.shape)
    except RuntimeError as err:
        raise ValueError(
            f"sigma of shape {tuple(sigma.shape)} does not broadcast to {tuple(like.shape)}"
        ) from err
    return sigma


def rf_interpolate(a: Tensor, eps: Tensor, sigma: Tensor) -> Tensor:
    """Noised actions ``a_sigma = (1 - sigma) a + sigma eps`` (Eq. 5).

    ``a, eps``: ``[B, ...]``; ``sigma``: ``[B]`` (one level per sequence) or broadcastable, e.g. ``[B, 1, 1]``.
    """
    if a.shape != eps.shape:
        raise ValueError(f"a and eps must have the same shape, got {tuple(a.shape)} and {tuple(eps.shape)}")
    sigma = _per_sequence(sigma, a)
    return (1.0 - sigma) * a + sigma * eps


def rf_target(a: Tensor, eps: Tensor) -> Tensor:
    """Target RF velocity ``v* = eps - a`` (Eq. 5), same shape as ``a``."""
    if a.shape != eps.shape:
        raise ValueError(f"a and eps must have the same shape, got {tuple(a.shape)} and {tuple(eps.shape)}")
    return eps - a


def rf_loss(v_pred: Tensor, v_target: Tensor, mask: Tensor | None = None) -> Tensor:
    """RF objective ``||v_phi - v*||^2`` (Eq. 5) as a scalar mean squared error.

    The squared error is averaged over every (sequence, token, dimension) entry, i.e. the squared L2
    of Eq. 5 divided by the token dimension D and by the number of (valid) tokens.

    Args:
        v_pred, v_target: ``[..., L, D]`` predicted and target velocities.
        mask: optional ``[..., L]`` (bool or 0/1) marking valid tokens; masked-out tokens contribute
            nothing and are not counted. An all-False mask raises ValueError.
    """
    if v_pred.shape != v_target.shape:
        raise ValueError(f"v_pred {tuple(v_pred.shape)} and v_target {tuple(v_target.shape)} must match")
    squared = (v_pred - v_target).square()  # (..., L, D)
    if mask is None:
        return squared.mean()
    if mask.shape != v_pred.shape[:-1]:
        raise ValueError(f"mask must have shape {tuple(v_pred.shape[:-1])} (tokens), got {tuple(mask.shape)}")
    weight = mask.to(squared.dtype)
    count = weight.sum() * v_pred.shape[-1]
    if count.item() == 0:
        raise ValueError("mask selects no token: rf_loss is undefined on an empty set")
    return (squared * weight.unsqueeze(-1)).sum() / count


def clean_estimate(a_sigma: Tensor, sigma: Tensor, v_pred: Tensor) -> Tensor:
    """Clean action estimate ``a_hat = a_sigma - sigma v_pred`` (paper Sec. 4.2, before Eq. 6).

    Its error obeys Eq. 6: ``a_hat - a = -sigma (v_pred - v*)``. ``sigma``: ``[B]`` or broadcastable.
    """
    if a_sigma.shape != v_pred.shape:
        raise ValueError(f"a_sigma {tuple(a_sigma.shape)} and v_pred {tuple(v_pred.shape)} must match")
    return a_sigma - _per_sequence(sigma, a_sigma) * v_pred


def sample_sigma(
    batch: int,
    shift: float = 10.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """One RF noise level per sequence from a shifted logit-normal schedule (App. F: shift 10, no extra
    high-noise sampling).

    ``u ~ N(0, 1)``, ``s = sigmoid(u)`` (logit-normal on (0, 1)), then the SD3 / Flux timestep shift
    ``sigma = shift s / (1 + (shift - 1) s)``. ``shift = 1`` is the plain logit-normal; ``shift > 1`` moves
    mass toward high noise (``shift = 10`` gives median sigma = 10/11). CDF: ``P(sigma <= x) =
    Phi(logit(x / (shift - (shift - 1) x)))``.

    Returns:
        ``[batch]`` noise levels in (0, 1).
    """
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    if not shift > 0:
        raise ValueError(f"shift must be > 0, got {shift}")
    u = torch.randn(batch, generator=generator, device=device, dtype=dtype)
    s = torch.sigmoid(u)
    return shift * s / (1.0 + (shift - 1.0) * s)


def geo_gate(sigma: Tensor, low: float = 0.2, high: float = 0.7) -> Tensor:
    """Noise gate ``m(sigma) = 1[low <= sigma <= high]`` of L_geo (paper Sec. 4.2), as ``sigma``'s float
    dtype.

    Only L_geo is gated; the RF loss uses every sampled sigma.
    """
    if not low <= high:
        raise ValueError(f"geo_gate needs low <= high, got low={low}, high={high}")
    return ((sigma >= low) & (sigma <= high)).to(sigma.dtype if sigma.is_floating_point() else torch.float32)


def geo_loss(
    pred_tokens: Tensor,
    true_tokens: Tensor,
    horizons: Sequence[int],
    beta_p: float = 1.0,
    beta_psi: float = 0.1,
    lambda_psi: float = 5.0,
    se2: bool = False,
) -> Tensor:
    """Geometry-aware multi-horizon trajectory loss L_geo (Eq. 7), per sequence.

    ``L_geo = sum_{h in H} [ sum_{x,y} SmoothL1_{beta_p}(p_hat_h - p_h) + lambda_psi SmoothL1_{beta_psi}(wrap(psi_hat_h - psi_h)) ]``
    with ``(p_h, psi_h) = Phi_h(a_{1:h})`` from :func:`roxdrive.geometry.compose_tokens` (differentiable).
    SmoothL1_beta(e) = ``0.5 e^2 / beta`` if ``|e| < beta`` else ``|e| - 0.5 beta``.

    Args:
        pred_tokens: ``[..., L, 9]`` predicted action tokens (e.g. :func:`clean_estimate` of the RF output).
        true_tokens: ``[..., L, 9]`` ground-truth action tokens.
        horizons: token counts ``h`` (1-based prefix lengths, ``1 <= h <= L``, distinct); see :func:`horizon_frames`.
        beta_p: position Smooth-L1 transition (m), paper 1.0.
        beta_psi: heading Smooth-L1 transition (rad), paper 0.1.
        lambda_psi: heading weight, paper 5.0.
        se2: compose in strict SE(2) (Eq. 14) instead of full SE(3).

    Returns:
        ``[...]`` loss per sequence (not gated: multiply by :func:`geo_gate` of the sequence's sigma).
    """
    if pred_tokens.shape != true_tokens.shape:
        raise ValueError(
            f"pred_tokens {tuple(pred_tokens.shape)} and true_tokens {tuple(true_tokens.shape)} must match"
        )
    if pred_tokens.dim() < 2 or pred_tokens.shape[-1] != 9:
        raise ValueError(f"pred_tokens must have shape [..., L, 9], got {tuple(pred_tokens.shape)}")
    num_tokens = pred_tokens.shape[-2]
    horizons = list(horizons)
    if not horizons:
        raise ValueError("horizons must not be empty")
    bad = [h for h in horizons if isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= num_tokens]
    if bad:
        raise ValueError(f"horizons must be ints in [1, L={num_tokens}] (token counts), got invalid {bad}")
    if len(set(horizons)) != len(horizons):
        raise ValueError(f"horizons must be distinct, got {horizons}")
    if not (beta_p > 0 and beta_psi > 0):
        raise ValueError(f"beta_p and beta_psi must be > 0, got {beta_p}, {beta_psi}")
    index = torch.tensor([h - 1 for h in horizons], device=pred_tokens.device)
    pos_hat, psi_hat = compose_tokens(pred_tokens, se2=se2)  # (..., L, 2), (..., L)
    pos, psi = compose_tokens(true_tokens, se2=se2)
    pos_err = (pos_hat - pos).index_select(-2, index)  # (..., |H|, 2)
    psi_err = wrap_angle(psi_hat - psi).index_select(-1, index)  # (..., |H|)
    position_term = F.smooth_l1_loss(pos_err, torch.zeros_like(pos_err), beta=beta_p, reduction="none").sum(
        (-1, -2)
    )
    heading_term = F.smooth_l1_loss(psi_err, torch.zeros_like(psi_err), beta=beta_psi, reduction="none").sum(
        -1
    )
    return position_term + lambda_psi * heading_term


def horizon_frames(
    horizons_s: Sequence[float], frame_rate: float, num_tokens: int
) -> tuple[list[int], list[float]]:
    """Convert horizons in seconds to token counts and keep those inside the token window.

    ``h_tokens = floor(h_s * frame_rate + 0.5)`` (round half up; one token spans ``1 / frame_rate`` s).
    Paper: ``H = {0.5, 1, 2, 4, 6}`` s at 12 Hz -> 6, 12, 24, 48, 72 tokens.

    Returns:
        ``(kept, dropped)``: token counts ``<= num_tokens`` in input order, and the horizons (seconds)
        dropped because they exceed the window. A horizon that rounds to 0 tokens, or two that
        round to the same count, raise ValueError.
    """
    if not frame_rate > 0:
        raise ValueError(f"frame_rate must be > 0, got {frame_rate}")
    if num_tokens < 1:
        raise ValueError(f"num_tokens must be >= 1, got {num_tokens}")
    counts = [math.floor(h * frame_rate + 0.5) for h in horizons_s]
    too_short = [h for h, c in zip(horizons_s, counts, strict=True) if c < 1]
    if too_short:
        raise ValueError(f"horizons_s {too_short} are shorter than half a frame at {frame_rate} Hz")
    if len(set(counts)) != len(counts):
        raise ValueError(
            f"horizons_s {list(horizons_s)} map to repeated token counts {counts} at {frame_rate} Hz"
        )
    kept = [c for c in counts if c <= num_tokens]
    dropped = [h for h, c in zip(horizons_s, counts, strict=True) if c > num_tokens]
    return kept, dropped


def euler_sample(
    velocity_fn: Callable[[Tensor, Tensor], Tensor],
    shape: Sequence[int],
    steps: int = 10,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
    noise: Tensor | None = None,
) -> Tensor:
    """Integrate the RF ODE ``d a / d sigma = v(a, sigma)`` from sigma = 1 (noise) to 0 with Euler steps (the
    RF ODE of Eq. 5; Algorithm 2).

    Uniform grid ``sigma_i = 1 - i / steps``; update ``a <- a - (sigma_i - sigma_{i+1}) v(a, sigma_i)``.
    ``velocity_fn(a_sigma [B, ...], sigma [B]) -> [B, ...]`` is never called at sigma = 0.

    Args:
        shape: ``(B, ...)`` of the sample, e.g. ``(B, L, 9)``.
        steps: number of Euler steps (>= 1).
        noise: optional starting noise of ``shape``; drawn from N(0, I) with ``generator`` otherwise.

    Returns:
        ``shape`` tensor: the sample at sigma = 0.
    """
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    shape = tuple(shape)
    if not shape:
        raise ValueError("shape must start with the batch size B")
    if noise is None:
        a = torch.randn(shape, generator=generator, device=device, dtype=dtype)
    elif tuple(noise.shape) != shape:
        raise ValueError(f"noise must have shape {shape}, got {tuple(noise.shape)}")
    else:
        a = noise
    sigmas = torch.linspace(1.0, 0.0, steps + 1, device=a.device, dtype=a.dtype)
    for i in range(steps):
        sigma = sigmas[i].expand(shape[0])  # (B,)
        a = a - (sigmas[i] - sigmas[i + 1]) * velocity_fn(a, sigma)
    return a
