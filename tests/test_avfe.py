"""Stage 1, the AVFE: its objective, sampler and stage against independent computations, end to end.

The pure math is tested in test_flow.py (RF target and loss by hand, the Eq. 6 identity, a
gradcheck of L_geo through the clean estimate, the gate, the schedule's CDF, the Euler sampler with the true
straight-line velocity) and test_faithfulness.py (Eq. 22 on straight, turning and stopped trajectories). Here
the same quantities are checked where the stage composes them: in token units after the normaliser, through
``AVFEModule.avfe_loss`` and ``AVFE.estimate``, in a short training run, a CLI fit with the offline wandb logger,
``validate --ckpt_path`` and the checkpoint checks.
"""

from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
import sys
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from factories import arc_scene
from roxdrive.datamodules import DrivingDataModule
from torch import nn

from roxdrive.avfe import (
    AVFE,
    CorrelationMotionEncoder,
    InverseDynamicsVelocityField,
    TokenNormalizer,
    block_mean,
    correlation_volume,
    ground_grid,
)
from roxdrive.checkpoints import STAGE_KEY, CheckpointError, load_checkpoint_file
from roxdrive.flow import geo_gate, sample_sigma
from roxdrive.geometry import compose_tokens, xyyaw_to_tokens
from roxdrive.scenes import write_index, write_scene
from roxdrive.stages.avfe import AVFEModule

REPO = Path(__file__).resolve().parents[1]
F64 = torch.float64
IDENTITY_TOKEN = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


class OracleField(nn.Module):
    """Velocity field that knows the clean (normalised) tokens: ``v = (a_sigma - target) / sigma + offset``.

    With ``offset = 0`` this is the true straight-line velocity ``v* = eps - a`` for any ``eps``."""

    def __init__(self, target: torch.Tensor, offset: torch.Tensor | None = None):
        super().__init__()
        self.target = target
        self.offset = torch.zeros_like(target) if offset is None else offset

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        return frames.new_zeros(frames.shape[0], frames.shape[1] - 1, 1)

    def velocity(self, context: torch.Tensor, a_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return (a_sigma - self.target) / sigma[:, None, None] + self.offset

    def forward(self, frames: torch.Tensor, a_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.velocity(self.encode(frames), a_sigma, sigma)


class FixedVelocity(nn.Module):
    """Velocity field whose output is a free parameter (for finite differences of the loss in v_phi)."""

    def __init__(self, v: torch.Tensor):
        super().__init__()
        self.v = nn.Parameter(v)

    def forward(self, frames: torch.Tensor, a_sigma: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return self.v


def straight_tokens(batch: int, num_tokens: int, step: float) -> torch.Tensor:
    """``[batch, num_tokens, 9]`` tokens of driving straight ahead ``step`` metres per frame."""
    token = torch.tensor([step, *IDENTITY_TOKEN[1:]])
    return token.expand(batch, num_tokens, 9).clone()


def dummy_frames(batch: int, num_tokens: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.zeros(batch, num_tokens + 1, 3, 4, 8, dtype=dtype)


# ------------------------------------------------------------------------------------------- normaliser
def test_token_normalizer_guards_near_constant_dimensions():
    norm = TokenNormalizer(std_floor=1e-3)
    mean = torch.tensor([0.5, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0])
    std = torch.tensor([0.3, 0.002, 0.0, 1e-5, 0.006, 0.0, 0.006, 1e-5, 0.0])  # z, roll, pitch ~ 0
    norm.set_statistics(mean, std)
    assert norm.floored.tolist() == [False, False, True, True, False, True, False, True, True]
    tokens = torch.tensor([[0.8, 0.001, 0.0005, 1.0, 0.003, 0.0, -0.003, 1.0, 0.0]])
    z = norm.normalize(tokens)
    assert torch.isfinite(z).all()
    assert z[0, 0].item() == pytest.approx((0.8 - 0.5) / 0.3)
    assert z[0, 2].item() == pytest.approx(0.0005 / 1e-3)  # floored std, not a division by 0
    torch.testing.assert_close(norm.denormalize(z), tokens)
    with pytest.raises(ValueError, match="std must be >= 0"):
        norm.set_statistics(mean, -std)
    with pytest.raises(ValueError, match="mean must have shape"):
        norm.set_statistics(mean[:3], std)
    with pytest.raises(ValueError, match="NaN"):
        norm.set_statistics(mean, torch.full((9,), math.nan))


# -------------------------------------------------------------------------------------------- objective
def test_avfe_loss_on_hand_numbers():
    """L_AVFE with a velocity of known error, in metres after undoing the normalisation (worked by hand)."""
    module = AVFEModule(InverseDynamicsVelocityField(), lambda_geo=0.5)
    module.avfe.normalizer.set_statistics(torch.tensor([0.5, *IDENTITY_TOKEN[1:]]), torch.tensor([0.2, *[0.0] * 8]))
    tokens = straight_tokens(2, 12, 0.5)  # 1 s at 12 Hz: horizons 0.5 s (6 tokens) and 1 s (12) are inside
    a = module.avfe.normalizer.normalize(tokens)
    offset = torch.zeros_like(a)
    offset[..., 0] = 1.0  # velocity error +1 (normalised) on forward translation only
    module.avfe.model = OracleField(a, offset)
    sigma = torch.tensor([0.5, 0.9])  # first inside the gate [0.2, 0.7], second outside
    eps = torch.randn(a.shape, generator=torch.Generator().manual_seed(0))
    with pytest.warns(UserWarning, match="not supervised"):
        terms = module.avfe_loss(dummy_frames(2, 12), tokens, eps, sigma)
    # L_RF: squared error 1 on one of 9 dims -> 1/9
    assert terms["loss_rf"].item() == pytest.approx(1 / 9)
    # a_hat - a = -sigma * offset -> forward step 0.5 - 0.5 * 1 * 0.2 = 0.4 m: position error 0.1 h after h tokens
    # h = 6: 0.6 m -> SmoothL1_1 = 0.5 * 0.36 = 0.18; h = 12: 1.2 m -> 1.2 - 0.5 = 0.7; no heading error
    # sequence 2 is gated out: L_geo = (0.88 + 0) / 2
    assert terms["loss_geo"].item() == pytest.approx(0.44, abs=1e-5)
    assert terms["gate_fraction"].item() == 0.5
    assert terms["loss"].item() == pytest.approx(1 / 9 + 0.5 * 0.44, abs=1e-5)


def test_geo_loss_gradient_reaches_velocity_through_phi_by_finite_differences():
    module = AVFEModule(InverseDynamicsVelocityField(), horizons_s=[0.25, 0.5])  # 3 and 6 tokens
    module.avfe.normalizer.set_statistics(torch.tensor([0.5, *IDENTITY_TOKEN[1:]]),
                                          torch.tensor([0.3, 0.05, 0.01, 0.01, 0.05, 0.01, 0.05, 0.01, 0.01]))
    gen = torch.Generator().manual_seed(2)
    traj = torch.cumsum(torch.tensor([0.5, 0.0, 0.0]) + 0.1 * torch.randn(2, 7, 3, generator=gen), dim=-2)
    tokens = xyyaw_to_tokens(traj.double())  # (2, 6, 9) turning, varying speed
    a = module.avfe.normalizer.normalize(tokens)
    eps = torch.randn(a.shape, generator=gen, dtype=F64)
    sigma = torch.tensor([0.45, 0.05], dtype=F64)  # second sequence outside the gate
    field = FixedVelocity(eps - a + 0.5 * torch.randn(a.shape, generator=gen, dtype=F64))
    module.avfe.model = field

    def loss_geo() -> torch.Tensor:
        return module.avfe_loss(dummy_frames(2, 6, F64), tokens, eps, sigma)["loss_geo"]

    (grad,) = torch.autograd.grad(loss_geo(), field.v)
    assert torch.count_nonzero(grad[1]) == 0, "a gated-out sequence must get no L_geo gradient"
    h = 1e-6
    # forward translation, lateral translation and the rotation's 6D entries: Phi_h composes all of them
    for token, dim in [(0, 0), (2, 1), (4, 0), (1, 4), (3, 6), (5, 3), (0, 2)]:
        with torch.no_grad():
            field.v[0, token, dim] += h
            up = loss_geo().item()
            field.v[0, token, dim] -= 2 * h
            down = loss_geo().item()
            field.v[0, token, dim] += h
        assert grad[0, token, dim].item() == pytest.approx((up - down) / (2 * h), rel=1e-5, abs=1e-9)
    assert torch.count_nonzero(grad[0, :, 3:]) > 0, "the rotation entries must get gradient through Phi_h"


def test_geo_term_reaches_the_network_parameters():
    torch.manual_seed(0)
    module = AVFEModule(InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[8, 8]), horizons_s=[0.25])
    module.avfe.normalizer.set_statistics(torch.tensor([0.5, *IDENTITY_TOKEN[1:]]), torch.full((9,), 0.1))
    frames = torch.rand(2, 4, 3, 8, 16)
    tokens = straight_tokens(2, 3, 0.5)
    eps = torch.randn(2, 3, 9)
    head = module.avfe.model.head[-1].weight
    inside = module.avfe_loss(frames, tokens, eps, torch.tensor([0.3, 0.6]))["loss_geo"]
    (grad,) = torch.autograd.grad(inside, head)
    assert torch.isfinite(grad).all() and grad.abs().sum() > 0
    outside = module.avfe_loss(frames, tokens, eps, torch.tensor([0.1, 0.9]))["loss_geo"]
    (grad,) = torch.autograd.grad(outside, head, allow_unused=True)
    assert grad is None or torch.count_nonzero(grad) == 0


def test_gate_fraction_under_the_shifted_schedule():
    """P(0.2 <= sigma <= 0.7) for shift 10 (the share of sequences that get L_geo), against the CDF."""
    n = 40_000
    sigma = sample_sigma(n, shift=10.0, generator=torch.Generator().manual_seed(3), dtype=F64)

    def cdf(x: float) -> float:  # P(sigma <= x) = Phi(logit(x / (shift - (shift - 1) x)))
        s = x / (10.0 - 9.0 * x)
        return 0.5 * (1 + math.erf(math.log(s / (1 - s)) / math.sqrt(2)))

    p = cdf(0.7) - cdf(0.2)
    assert p == pytest.approx(0.0728, abs=5e-4)
    fraction = geo_gate(sigma).mean().item()
    assert abs(fraction - p) < 4 * math.sqrt(p * (1 - p) / n)


# -------------------------------------------------------------------------------------------- inference
def fitted_avfe(tokens: torch.Tensor, **kwargs) -> AVFE:
    norm = TokenNormalizer()
    norm.set_statistics(tokens.flatten(0, 1).mean(0), tokens.flatten(0, 1).std(0))
    return AVFE(OracleField(norm.normalize(tokens)), norm, **kwargs)


def test_estimate_recovers_the_tokens_with_the_true_straight_line_velocity():
    gen = torch.Generator().manual_seed(4)
    traj = torch.cumsum(torch.tensor([0.6, 0.0, 0.01]) + 0.05 * torch.randn(3, 9, 3, generator=gen), dim=-2)
    tokens = xyyaw_to_tokens(traj)  # (3, 8, 9)
    avfe = fitted_avfe(tokens)
    for steps in (1, 10):
        out = avfe.estimate(dummy_frames(3, 8), steps=steps, generator=torch.Generator().manual_seed(0))
        torch.testing.assert_close(out, tokens, atol=1e-5, rtol=0)
    positions, headings = compose_tokens(tokens)
    expected = torch.cat([positions, headings[..., None]], dim=-1)
    torch.testing.assert_close(avfe.estimate_trajectory(dummy_frames(3, 8)), expected, atol=1e-5, rtol=0)


def test_estimate_trajectory_suppresses_low_speed_jitter():
    # 0.04 m per frame at 12 Hz = 0.48 m/s <= 0.6 m/s: held at the origin; 0.1 m per frame = 1.2 m/s moves
    tokens = torch.cat([straight_tokens(1, 4, 0.04), straight_tokens(1, 4, 0.1)], dim=1)
    avfe = fitted_avfe(tokens)
    traj = avfe.estimate_trajectory(dummy_frames(1, 8))[0]
    torch.testing.assert_close(traj[:4], torch.zeros(4, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(traj[4:, 0], torch.tensor([0.1, 0.2, 0.3, 0.4]), atol=1e-5, rtol=0)
    raw = avfe.estimate_trajectory(dummy_frames(1, 8), suppress=False)[0]
    assert raw[3, 0].item() == pytest.approx(0.16, abs=1e-5)


def test_estimate_is_seeded_and_resizes_frames_to_the_training_size():
    torch.manual_seed(0)
    field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[8, 8])
    avfe = AVFE(field, image_size=(8, 16)).freeze()
    large = torch.rand(2, 5, 3, 16, 32)
    small = torch.nn.functional.avg_pool2d(large.flatten(0, 1), 2).view(2, 5, 3, 8, 16)
    first = avfe.estimate(large, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(first, avfe.estimate(small, generator=torch.Generator().manual_seed(7)))
    assert not torch.equal(first, avfe.estimate(small, generator=torch.Generator().manual_seed(8)))


def test_packed_clips_encode_as_each_clip_alone():
    """``encode_packed`` of clips of different lengths = the context formula run on each clip alone (frame features,
    the motion CNN on [I_{l-1}, I_l - I_{l-1}], fuse), zeros past each clip; and ``block_mean`` is area resampling."""
    torch.manual_seed(0)
    field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[8, 8]).eval()
    clips = [torch.rand(t, 3, 8, 16) for t in (4, 2, 6)]
    with torch.no_grad():
        packed = field.encode_packed(torch.cat(clips), torch.tensor([3, 1, 5]))  # (3, 5, 16)
        for b, clip in enumerate(clips):
            f = field.frame_encoder(clip)  # (T_b, d)
            m = field.motion_encoder(torch.cat([clip[:-1], clip[1:] - clip[:-1]], dim=1))  # (T_b - 1, d)
            alone = field.fuse(torch.cat([f[:-1], f[1:], f[1:] - f[:-1], m], dim=-1))
            torch.testing.assert_close(packed[b, : len(clip) - 1], alone, rtol=1e-5, atol=1e-6)
            assert not packed[b, len(clip) - 1 :].any()
    images = torch.rand(2, 3, 12, 20, dtype=F64)
    for fh, fw in ((2, 2), (3, 4), (1, 5)):
        area = torch.nn.functional.interpolate(images, size=(12 // fh, 20 // fw), mode="area")
        torch.testing.assert_close(block_mean(images, fh, fw), area, rtol=0, atol=1e-12)


def test_correlation_volume_is_the_brute_force_shifted_mean_and_differentiable():
    """Channel (2r+1) i + j at pixel (y, x) = mean_c a[c, y, x] b[c, y + i - r, x + j - r], 0 off the map: a loop over
    every pixel and displacement; the gradient by finite differences (gradcheck)."""
    torch.manual_seed(0)
    a, b, r = torch.randn(2, 3, 4, 5, dtype=F64), torch.randn(2, 3, 4, 5, dtype=F64), 2
    volume = correlation_volume(a, b, r)
    assert volume.shape == (2, 25, 4, 5)
    expected = torch.zeros_like(volume)
    for n in range(2):
        for i in range(2 * r + 1):
            for j in range(2 * r + 1):
                for y in range(4):
                    for x in range(5):
                        yy, xx = y + i - r, x + j - r
                        if 0 <= yy < 4 and 0 <= xx < 5:
                            expected[n, i * (2 * r + 1) + j, y, x] = (a[n, :, y, x] * b[n, :, yy, xx]).mean()
    torch.testing.assert_close(volume, expected, rtol=0, atol=1e-12)
    # a map shifted by one column right: its best match sits at displacement (0, +1)
    shifted = torch.zeros_like(a)
    shifted[..., 1:] = a[..., :-1]
    best = correlation_volume(a, shifted, 1)[:, :, :, :-1].mean((-1, -2)).argmax(1)
    assert best.tolist() == [5, 5]  # (i, j) = (1, 2): dy = 0, dx = +1
    assert torch.autograd.gradcheck(lambda u, v: correlation_volume(u, v, 1),
                                    (a[:1, :, :3, :3].clone().requires_grad_(), b[:1, :, :3, :3].clone().requires_grad_()))
    with pytest.raises(ValueError, match="one shape"):
        correlation_volume(a, b[..., :4], 1)


def test_correlation_field_shapes_gradients_and_packing():
    """``motion="correlation"``: [B, T, 3, H, W] -> [B, T-1, 9], every parameter gets a gradient, packed clips encode
    as each clip alone (each frame's feature map once, its pairs' cost volumes), and bad settings are errors."""
    torch.manual_seed(0)
    field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[4, 8, 8], motion="correlation",
                                         corr_radius=2)
    assert isinstance(field.motion_encoder, CorrelationMotionEncoder)
    frames = torch.rand(2, 5, 3, 16, 32)
    assert field.motion_encoder.frame_features(frames[0]).shape == (5, 8, 4, 8)
    out = field(frames, torch.randn(2, 4, 9), torch.rand(2))
    assert out.shape == (2, 4, 9)
    out.square().sum().backward()
    missing = [n for n, p in field.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not missing, f"parameters without gradient: {missing}"
    field.eval()
    clips = [torch.rand(t, 3, 16, 32) for t in (4, 2, 6)]
    with torch.no_grad():
        packed = field.encode_packed(torch.cat(clips), torch.tensor([3, 1, 5]))
        for b, clip in enumerate(clips):
            f = field.frame_encoder(clip)
            alone = field.fuse(torch.cat([f[:-1], f[1:], f[1:] - f[:-1], field.motion_encoder(clip)], dim=-1))
            torch.testing.assert_close(packed[b, : len(clip) - 1], alone, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="motion must be one of"):
        InverseDynamicsVelocityField(motion="flow")
    with pytest.raises(ValueError, match=">= 3 conv widths"):
        InverseDynamicsVelocityField(channels=[8, 8], motion="correlation")


def test_ground_grid_is_the_pinhole_projection_of_ground_points_and_the_ground_field_trains():
    """``ground_grid``: cell (r, c) samples the pixel where ground point (x_r, y_c, 0) projects, by hand: u = W/2 - f y
    / (x - mount_x), v = H/2 + f mount_z / (x - mount_x) (level camera), normalised as (u / W, v / H) * 2 - 1; points
    out of view sample zeros. ``motion="ground"`` gives [B, T-1, 9] with a gradient in every parameter."""
    from roxdrive.render import CameraConfig

    camera = CameraConfig(height=64, width=128)
    grid = ground_grid(camera, (4.0, 12.0), 4.0, (8, 4)).double()
    assert grid.shape == (8, 4, 2)
    f = 64 / math.tan(math.radians(50))
    for r, c in ((0, 0), (7, 3), (3, 1)):
        x, y = 12.0 - (r + 0.5), 4.0 - (c + 0.5) * 2
        u, v = 64 - f * y / (x - 1.5), 32 + f * 1.6 / (x - 1.5)
        torch.testing.assert_close(grid[r, c], torch.tensor([u / 128 * 2 - 1, v / 64 * 2 - 1], dtype=F64),
                                   atol=1e-5, rtol=0)
    torch.manual_seed(0)
    field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[4, 8], motion="ground")
    frames = torch.rand(2, 4, 3, 32, 64)
    view = field.motion_encoder.ground_view(frames[0])
    assert view.shape == (4, 3, 32, 32) and view[:, :, -1, 0].eq(0).all()  # the near corners are out of view
    out = field(frames, torch.randn(2, 3, 9), torch.rand(2))
    assert out.shape == (2, 3, 9)
    out.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in field.parameters())


def test_motion_norm_false_keeps_the_frame_difference_amplitude():
    """Without GroupNorm the motion CNN's output changes when the frame difference is scaled (its amplitude is the
    speed); with today's one-channel groups, a first layer that sees only the difference is blind to its scale."""
    torch.manual_seed(0)
    for norm, changes in ((False, True), (True, False)):
        field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[8, 8], motion_norm=norm)
        assert any(isinstance(m, nn.GroupNorm) for m in field.motion_encoder.modules()) == norm
        conv = field.motion_encoder.convs[0]
        with torch.no_grad():
            conv.weight[:, :3] = 0.0  # the first block reads the difference only
            conv.bias.zero_()
            diff = torch.rand(1, 3, 8, 16) - 0.5
            x1 = torch.cat([torch.zeros(1, 3, 8, 16), diff], 1)
            x2 = torch.cat([torch.zeros(1, 3, 8, 16), 2 * diff], 1)
            moved = not torch.allclose(field.motion_encoder(x1), field.motion_encoder(x2), atol=1e-4)
        assert moved == changes


# ------------------------------------------------------------------------------------- stage, end to end
@pytest.fixture(scope="module")
def arc_dataset(tmp_path_factory):
    """Constant-speed arcs: train at 3, 6, 9, 12 m/s; validation at 4.5 and 10.5 m/s (read from the frames)."""
    root = tmp_path_factory.mktemp("arcs")
    speeds = [("train", 3.0), ("train", 6.0), ("train", 9.0), ("train", 12.0), ("val", 4.5), ("val", 10.5),
              ("test", 7.5)]
    for i, (split, speed) in enumerate(speeds):
        write_scene(arc_scene(f"arc{i}", split, T=60, speed=speed, yaw_rate=0.05 * (-1) ** i),
                    root / f"arc{i}.npz")
    write_index(root)
    return root


def arc_data(root: Path, **kw) -> DrivingDataModule:
    kw = {"source": "scenes", "root": str(root), "task": "inverse_dynamics", "window_frames": 37, "image_height": 16,
          "image_width": 32, "batch_size": 8, "num_workers": 0, "window_stride": 2, "cache_frames": True, **kw}
    return DrivingDataModule(**kw)


def test_cached_frames_equal_rendered_frames(arc_dataset):
    """``cache_frames`` (each frame rendered once for all overlapping windows) changes no pixel."""
    cached, plain = arc_data(arc_dataset).train_dataset, arc_data(arc_dataset, cache_frames=False).train_dataset
    for i in (0, 1, 5):  # windows 0 and 1 overlap in 35 of 37 frames
        torch.testing.assert_close(cached[i]["frames"], plain[i]["frames"], atol=0, rtol=0)
    (slot,) = [v for v in cached.store._cache.values() if "frames" in v]
    assert sorted(slot["frames"]) == list(range(5 * 2 + 37))


def test_short_training_beats_the_constant_velocity_baseline(arc_dataset):
    """3 s ADE on held-out speeds, against the constant-velocity baseline: the training set's mean token
    (its mean speed and yaw rate) repeated, the best guess that does not look at the frames."""
    pl.seed_everything(0)
    module = AVFEModule(InverseDynamicsVelocityField(d_model=32, num_heads=2, num_layers=1, channels=[8, 16, 16]),
                        lr=3e-3, warmup_steps=10, horizons_s=[0.5, 1.0, 2.0], plot_windows=0, cpu_threads=1)
    trainer = pl.Trainer(max_steps=200, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         check_val_every_n_epoch=1000)
    data = arc_data(arc_dataset)
    threads = torch.get_num_threads()
    try:
        trainer.fit(module, data)
        assert torch.get_num_threads() == 1  # the cpu_threads knob
        (metrics,) = trainer.validate(module, data, verbose=False)
    finally:
        torch.set_num_threads(threads)
    baseline = metrics["val/mean_token_ade_3s"]
    assert baseline > 1.5  # 3 m/s off the mean speed over 3 s
    assert metrics["val/ade_3s"] < 0.4 * baseline, metrics
    assert {"val/se2_ade_3s", "val/rot_mean_deg", "val/rot_final_deg"} <= metrics.keys()


def read_wandb_records(path: Path) -> list:
    """Records of an offline ``run-*.wandb`` file, parsed with wandb's own protobuf schema.

    The file is a 7-byte header (``:W&B``, magic, version) and 32 KiB blocks of chunks, each with a 7-byte
    header (crc32, length, type: 1 full, 2 first, 3 middle, 4 last), as in the LevelDB log format."""
    from wandb.proto import wandb_internal_pb2 as pb

    data, block = path.read_bytes(), 32768
    assert data[:4] == b":W&B"
    pos, pending, records = 7, b"", []
    while pos + 7 <= len(data):
        if block - pos % block < 7:
            pos += block - pos % block
            continue
        _, length, kind = struct.unpack("<IHB", data[pos : pos + 7])
        chunk, pos = data[pos + 7 : pos + 7 + length], pos + 7 + length
        if kind == 0 and length == 0:
            break
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):
            record = pb.Record()
            record.ParseFromString(pending)
            records.append(record)
    return records


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "WANDB_MODE": "offline", "WANDB_SILENT": "true"}
    res = subprocess.run([sys.executable, str(REPO / "train.py"), *args], cwd=cwd, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-4000:]
    return res


def test_cli_fit_with_offline_wandb_then_validate_from_the_checkpoint(arc_dataset, tmp_path):
    """The shipped config end to end: fit writes the stable checkpoint and an offline wandb run holding the
    resolved config and the metrics; ``validate --ckpt_path`` prints the metrics; the AVFE rebuilds from it."""
    tiny = ["--config", str(REPO / "configs/avfe.yaml"), "--data.init_args.source", "scenes",
            "--data.init_args.root", str(arc_dataset), "--data.init_args.image_height", "16",
            "--data.init_args.image_width", "32", "--data.init_args.num_workers", "0",
            "--data.init_args.window_frames", "37", "--model.init_args.velocity_field.init_args.d_model", "16",
            "--model.init_args.velocity_field.init_args.num_heads", "2",
            "--model.init_args.velocity_field.init_args.channels", "[8, 8]",
            "--model.init_args.lambda_geo", "0.002", "--trainer.limit_val_batches", "2",
            "--trainer.log_every_n_steps", "1"]
    fit = run_cli(["fit", *tiny, "--trainer.max_steps", "3", "--trainer.limit_train_batches", "3",
                   "--trainer.num_sanity_val_steps", "0"], tmp_path)
    ckpt = tmp_path / "runs/avfe/checkpoints/last.ckpt"
    assert [p.name for p in ckpt.parent.iterdir()] == ["last.ckpt"]  # one checkpoint file
    # the run says what it produced: metrics beside their baseline, the checkpoint, the next command
    summary = fit.stdout[fit.stdout.index("avfe fit summary:"):].splitlines()
    assert re.fullmatch(r"  val/ade_3s [\d.e+-]+ m \(mean-token baseline [\d.e+-]+ m\)", summary[1]), summary
    assert f"  checkpoint: {ckpt}" in summary and "  seed: 0" in summary
    assert "  next: python train.py fit --config configs/pretrain.yaml" in summary
    for noise in ("anonymous setting", "git root", "Seed set"):  # a fresh run's start is quiet
        assert noise not in fit.stdout + fit.stderr
    (run_file,) = tmp_path.glob("runs/avfe/wandb/offline-run-*/run-*.wandb")
    records = read_wandb_records(run_file)
    config = {u.key: json.loads(u.value_json) for r in records if r.HasField("config") for u in r.config.update}
    assert config["cli"]["model"]["class_path"] == "roxdrive.stages.avfe.AVFEModule"
    assert config["cli"]["model"]["init_args"]["lambda_geo"] == 0.002
    assert config["cli"]["data"]["init_args"]["task"] == "inverse_dynamics"
    assert config["lambda_geo"] == 0.002 and config["gate"] == [0.2, 0.7]  # the module's saved hyperparameters
    logged = {}
    for r in records:
        if r.HasField("history"):
            for item in r.history.item:
                logged.setdefault(item.key or "/".join(item.nested_key), []).append(item.value_json)
    for key in ("train/loss", "train/loss_rf", "train/loss_geo", "val/ade_3s", "val/se2_ade_3s",
                "val/rot_mean_deg", "val/rot_final_deg", "val/mean_token_ade_3s"):
        assert key in logged, f"{key} missing from the wandb run; logged: {sorted(logged)}"
        assert math.isfinite(float(json.loads(logged[key][-1])))
    assert any(k.startswith("val/trajectories") for k in logged)
    run_summary = {u.key: json.loads(u.value_json) for r in records if r.HasField("summary") for u in r.summary.update}
    assert run_summary["summary/text"].splitlines() == summary[: len(run_summary["summary/text"].splitlines())]
    assert run_summary["summary/checkpoint"] == str(ckpt)
    assert math.isfinite(run_summary["summary/val/mean_token_ade_3s"])

    out = run_cli(["validate", *tiny, "--ckpt_path", str(ckpt)], tmp_path).stdout  # weights_only=True load
    for key in ("val/ade_3s", "val/se2_ade_3s", "val/rot_mean_deg", "val/rot_final_deg"):
        assert key in out, out
    assert "avfe validate summary:" in out and f"  checkpoint: {ckpt}" in out and "next:" not in out

    avfe = AVFE.from_checkpoint(ckpt)
    assert avfe.image_size == (16, 32) and bool(avfe.normalizer.fitted)
    assert not any(p.requires_grad for p in avfe.parameters())
    traj = avfe.estimate_trajectory(torch.rand(2, 13, 3, 32, 64), generator=torch.Generator().manual_seed(0))
    assert traj.shape == (2, 12, 3) and torch.isfinite(traj).all()


def test_wrong_stage_checkpoint_is_a_clear_error(tmp_path):
    module = AVFEModule(InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=1, channels=[8]))
    planner = tmp_path / "planner.ckpt"
    torch.save({STAGE_KEY: "pretrain", "state_dict": {}}, planner)
    with pytest.raises(CheckpointError, match=r"stage 'pretrain'.*python train.py fit --config configs/avfe.yaml"):
        AVFE.from_checkpoint(planner)
    with pytest.raises(CheckpointError, match="does not exist.*configs/avfe.yaml"):
        AVFE.from_checkpoint(tmp_path / "missing.ckpt")
    with pytest.raises(CheckpointError, match="stage 'pretrain'"):
        module.on_load_checkpoint(load_checkpoint_file(planner))
    unstamped = tmp_path / "plain.ckpt"
    torch.save({"state_dict": {}}, unstamped)
    with pytest.raises(CheckpointError, match="stage None"):
        AVFE.from_checkpoint(unstamped)


def test_metric_horizons_follow_the_window_without_a_warning(recwarn):
    # the embedded default validates on 48-token (4 s) windows: ADE at 3 and 4 s, FDE at 4 s, nothing uncovered
    field = InverseDynamicsVelocityField(d_model=8, num_layers=1, num_heads=2, ff_mult=1, channels=(4,))
    module = AVFEModule(field, metric_horizons_s=[3.0, 4.0])
    metric = module.val_metrics["se3"]
    assert metric.horizons == {"ade": (3.0, 4.0), "fde": (4.0,)}
    tokens = torch.zeros(2, 48, 9)
    tokens[..., 0], tokens[..., 3], tokens[..., 7] = 0.5, 1.0, 1.0  # 0.5 m per token straight ahead
    predicted = tokens.clone()
    predicted[..., 0] = 0.25  # half the distance: error 0.25 m per token
    metric.update(predicted, tokens)
    out = {k: v.item() for k, v in metric.compute().items()}
    # error after k tokens = 0.25 k m: ADE over 36 tokens = 0.25 * 37 / 2, over 48 = 0.25 * 49 / 2; FDE = 0.25 * 48
    assert out["ade_3s"] == pytest.approx(0.25 * 37 / 2) and out["ade_4s"] == pytest.approx(0.25 * 49 / 2)
    assert out["fde_4s"] == pytest.approx(12.0) and "fde_6s" not in out
    assert not [w for w in recwarn if "do not cover horizons" in str(w.message)]
    paper = AVFEModule(field).val_metrics["se3"]
    assert paper.horizons == {"ade": (3.0, 6.0), "fde": (6.0,)}  # the paper's, which 4 s windows do not cover:
    paper.update(predicted, tokens)
    assert [w for w in recwarn if "do not cover horizons [6.0] s" in str(w.message)]  # ... and say so
    with pytest.raises(ValueError, match="metric_horizons_s"):
        AVFEModule(field, metric_horizons_s=[])
