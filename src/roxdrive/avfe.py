"""The Action-Vision Faithfulness Evaluator (AVFE): an inverse-dynamics Rectified-Flow velocity field over
front-view frame windows (paper Sec. 4.2, Eq. 5; Algorithm 2).

Shapes (legend in :mod:`roxdrive`): ``frames [B, T, 3, H, W]`` in [0, 1]; ``L = T - 1`` action tokens of 9
numbers (3D translation + 6D rotation between frames ``k-1`` and ``k``, previous ego frame, see
:mod:`roxdrive.geometry`). The velocity field works in *normalised* token space (:class:`TokenNormalizer`);
:class:`AVFE` converts back to metres before anything is composed.

The paper's backbone is Cosmos3-Nano; here the per-frame encoder is pluggable (a small built-in CNN by
default, or a torchvision / timm image model by name) and a built-in motion encoder always looks at each pair of
adjacent frames, which carries the ego motion: a CNN over their pixel difference (``motion="difference"``) or a
PWC-Net-style local correlation (cost) volume of their feature maps (``motion="correlation"``).
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from roxdrive.checkpoints import CheckpointError, load_stage_checkpoint
from roxdrive.faithfulness import suppress_low_speed
from roxdrive.flow import euler_sample
from roxdrive.geometry import compose_tokens
from roxdrive.render import CameraConfig, project_points

TOKEN_DIM = 9
#: the pair encoders of ``InverseDynamicsVelocityField(motion=...)``.
MOTION_ENCODERS = ("difference", "correlation", "ground")
#: frames per batch of the frame and motion CNNs on a CPU: a chunk's activations stay in cache (1.3-1.6x faster
#: than one batch of 1,000 frames of 32 x 64 on one core, results identical); on a GPU every frame goes at once.
ENCODE_CHUNK = 256
#: ImageNet statistics applied in front of named (torchvision / timm) backbones.
_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


def block_mean(images: Tensor, fh: int, fw: int) -> Tensor:
    """Area downsampling by integer factors, ``[N, C, h fh, w fw] -> [N, C, h, w]``: the mean of each ``fh x fw``
    block (``F.interpolate(mode="area")`` up to float rounding), as sums of strided slices: 3-5x faster on a CPU
    than the pooling kernels (``avg_pool2d``, ``adaptive_avg_pool2d``) for 64 x 128 -> 32 x 64."""
    n, c, height, width = images.shape
    rows = images.reshape(n, c, height // fh, fh, width)  # (N, C, h, fh, W)
    summed = rows[:, :, :, 0]
    for i in range(1, fh):
        summed = summed + rows[:, :, :, i]
    cols = summed.reshape(n, c, height // fh, width // fw, fw)  # (N, C, h, w, fw)
    out = cols[..., 0]
    for j in range(1, fw):
        out = out + cols[..., j]
    return out / (fh * fw)


def motion_input(frames: Tensor) -> Tensor:
    """The motion CNN's input ``[I_{l-1}, I_l - I_{l-1}]`` of adjacent frames: ``[n, 3, H, W] -> [n - 1, 6, H, W]``."""
    prev, nxt = frames[:-1], frames[1:]
    out = frames.new_empty(len(prev), 6, *frames.shape[2:])
    out[:, :3] = prev
    torch.sub(nxt, prev, out=out[:, 3:])  # written in place: no intermediate difference image
    return out


def correlation_volume(a: Tensor, b: Tensor, radius: int) -> Tensor:
    """Local correlation (cost volume, PWC-Net style) of feature maps ``a, b [N, C, h, w] -> [N, (2r+1)^2, h, w]``:
    channel ``(2r+1) i + j`` at pixel ``x`` is ``mean_c a[c, x] b[c, x + (i - r, j - r)]`` (rows, columns), 0 where
    ``x + d`` leaves the map."""
    if a.shape != b.shape or a.dim() != 4:
        raise ValueError(f"a and b must be feature maps of one shape [N, C, h, w], got {tuple(a.shape)}, "
                         f"{tuple(b.shape)}")
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    h, w = a.shape[-2:]
    padded = F.pad(b, (radius, radius, radius, radius))
    side = 2 * radius + 1
    return torch.stack([(a * padded[:, :, i : i + h, j : j + w]).mean(1) for i in range(side) for j in range(side)],
                       dim=1)


def ground_grid(camera: CameraConfig, x_range: tuple[float, float], half_width: float, cells: tuple[int, int]) -> Tensor:
    """``F.grid_sample`` grid ``[rows, cols, 2]`` (align_corners=False) of a metric top-down view of the ground
    plane z = 0 in front of the ego (inverse perspective mapping through the known camera, ``project_points``): cell
    (r, c) is the ground point x = x_far - (r + 1/2) dx (forward up), y = half_width - (c + 1/2) dy (left left);
    a point the camera cannot see gets a coordinate outside [-1, 1] (sampled as zeros)."""
    rows, cols = cells
    x_near, x_far = x_range
    x = x_far - (torch.arange(rows, dtype=torch.float64) + 0.5) * (x_far - x_near) / rows
    y = half_width - (torch.arange(cols, dtype=torch.float64) + 0.5) * 2 * half_width / cols
    xx, yy = torch.meshgrid(x, y, indexing="ij")
    uv, _ = project_points(torch.stack([xx, yy, torch.zeros_like(xx)], -1).view(-1, 3), camera)
    grid = uv / torch.tensor([camera.width, camera.height], dtype=torch.float64) * 2 - 1
    return torch.nan_to_num(grid, nan=2.0).view(rows, cols, 2).float()


class GroundMotionEncoder(nn.Module):
    """Pair encoder ``(I_{k-1}, I_k) -> [n, out_dim]`` that uses the known camera (ours): the difference CNN over
    the image pair, plus the same CNN over the pair's metric top-down ground views (``ground_grid`` of the embedded
    camera ``CameraConfig`` at the frames' size, ``x_range`` metres ahead of the ego origin, ``half_width`` either
    side, ``cells`` rows x columns), where an ego translation moves the whole picture by the same number of cells."""

    def __init__(self, channels: Sequence[int], out_dim: int, x_range: tuple[float, float] = (4.5, 12.5),
                 half_width: float = 4.0, cells: tuple[int, int] = (32, 32)):
        super().__init__()
        if not 0 < x_range[0] < x_range[1] or not half_width > 0 or min(cells) < 1:
            raise ValueError(f"ground view: need 0 < x_near < x_far, half_width > 0 and cells >= 1, got x_range="
                             f"{list(x_range)}, half_width={half_width}, cells={list(cells)}")
        self.x_range, self.half_width, self.cells = (float(x_range[0]), float(x_range[1])), float(half_width), tuple(cells)
        self.image = ConvEncoder(6, channels, out_dim // 2)
        self.ground = ConvEncoder(6, channels, out_dim - out_dim // 2)
        self._grids: dict[tuple[int, int], Tensor] = {}

    def ground_view(self, frames: Tensor) -> Tensor:
        """``[n, 3, H, W] -> [n, 3, rows, cols]`` the top-down ground views of the frames (bilinear)."""
        size = tuple(frames.shape[-2:])
        if size not in self._grids:
            self._grids[size] = ground_grid(CameraConfig(height=size[0], width=size[1]), self.x_range,
                                            self.half_width, self.cells)
        grid = self._grids[size].to(frames.device, frames.dtype)
        return F.grid_sample(frames, grid.expand(len(frames), *grid.shape), align_corners=False)

    def forward(self, frames: Tensor) -> Tensor:
        """Adjacent pairs of ``frames [n, 3, H, W] -> [n - 1, out_dim]``."""
        return torch.cat([self.image(motion_input(frames)), self.ground(motion_input(self.ground_view(frames)))], -1)


class CorrelationMotionEncoder(nn.Module):
    """Pair encoder ``(I_{k-1}, I_k) -> [n, out_dim]`` from a correlation (cost) volume (PWC-Net / TartanVO-style
    pose regression from frame pairs; our lever for the AVFE's precision, not the paper's Cosmos3 backbone).

    Every frame is mapped once to a feature map at a quarter of its resolution (two stride-2 3x3 conv blocks, widths
    ``channels[0]``, ``channels[1]``, and a 3x3 conv), unit-normalised over channels; each adjacent pair's
    ``correlation_volume`` of radius ``radius`` (displacements up to ``radius`` quarter-resolution pixels) is stacked
    with the earlier frame's features and read by stride-2 conv blocks of the remaining widths (a ``ConvEncoder``).
    """

    def __init__(self, channels: Sequence[int], out_dim: int, radius: int = 3):
        super().__init__()
        if len(channels) < 3:
            raise ValueError(f"the correlation motion encoder needs >= 3 conv widths (2 before, >= 1 after the "
                             f"correlation), got channels={list(channels)}")
        if radius < 1:
            raise ValueError(f"radius must be >= 1, got {radius}")
        c0, c1 = channels[0], channels[1]
        self.radius = radius
        self.features = nn.Sequential(
            nn.Conv2d(3, c0, 3, stride=2, padding=1), nn.GroupNorm(math.gcd(8, c0), c0), nn.SiLU(inplace=True),
            nn.Conv2d(c0, c1, 3, stride=2, padding=1), nn.GroupNorm(math.gcd(8, c1), c1), nn.SiLU(inplace=True),
            nn.Conv2d(c1, c1, 3, padding=1),
        )
        self.head = ConvEncoder((2 * radius + 1) ** 2 + c1, channels[2:], out_dim)

    def frame_features(self, frames: Tensor) -> Tensor:
        """``[n, 3, H, W] -> [n, channels[1], ceil(H / 4), ceil(W / 4)]`` unit-norm feature maps."""
        return F.normalize(self.features(frames), dim=1)

    def pairs(self, feats: Tensor) -> Tensor:
        """Adjacent pairs of ``frame_features [n, C, h, w] -> [n - 1, out_dim]``."""
        volume = correlation_volume(feats[:-1], feats[1:], self.radius) * feats.shape[1]  # cosine similarity
        return self.head(torch.cat([volume, feats[:-1]], dim=1))

    def forward(self, frames: Tensor) -> Tensor:
        """Adjacent pairs of ``frames [n, 3, H, W] -> [n - 1, out_dim]``."""
        return self.pairs(self.frame_features(frames))


def sinusoidal_embedding(x: Tensor, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> Tensor:
    """Transformer-style sinusoidal features of a scalar: ``[...] -> [..., dim]`` (``dim`` even).

    ``x`` is multiplied by ``scale`` first so that sigma in [0, 1] spans the usual diffusion-timestep range.
    """
    if dim < 2 or dim % 2:
        raise ValueError(f"dim must be an even integer >= 2, got {dim}")
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device, dtype=torch.float32) / half)
    angles = (x.float() * scale).unsqueeze(-1) * freqs  # (..., half)
    return torch.cat([torch.cos(angles), torch.sin(angles)], dim=-1).to(x.dtype if x.is_floating_point() else torch.float32)


class TokenNormalizer(nn.Module):
    """Per-dimension affine normalisation of action tokens by dataset statistics, with a guarded std.

    ``normalize(a) = (a - mean) / scale`` and ``denormalize(z) = z * scale + mean`` with
    ``scale = max(std, std_floor)``: near-constant dimensions (z, roll and pitch on planar data, the
    ``cos`` entries of the 6D rotation) get ``scale = std_floor`` instead of a division by ~0, which also
    shrinks the velocity field's errors in those dimensions by ``std_floor`` when mapped back to metres.
    Statistics live in buffers, so they are saved in (and restored from) checkpoints.
    """

    def __init__(self, dim: int = TOKEN_DIM, std_floor: float = 1e-3):
        super().__init__()
        if dim < 1:
            raise ValueError(f"dim must be >= 1, got {dim}")
        if not std_floor > 0:
            raise ValueError(f"std_floor must be > 0, got {std_floor}")
        self.dim = dim
        self.std_floor = float(std_floor)
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("fitted", torch.tensor(False))

    def set_statistics(self, mean: Tensor, std: Tensor) -> None:
        """Install dataset ``mean [dim]`` and ``std [dim]`` (token units); ``std`` is floored at ``std_floor``."""
        mean = torch.as_tensor(mean, dtype=torch.float32)
        std = torch.as_tensor(std, dtype=torch.float32)
        problems = []
        for name, value in (("mean", mean), ("std", std)):
            if value.shape != (self.dim,):
                problems.append(f"{name} must have shape ({self.dim},), got {tuple(value.shape)}")
            elif not torch.isfinite(value).all():
                problems.append(f"{name} contains NaN or infinite values")
        if not problems and (std < 0).any():
            problems.append(f"std must be >= 0, got {std.tolist()}")
        if problems:
            raise ValueError("token statistics are invalid: " + "; ".join(problems))
        self.mean.copy_(mean)
        self.scale.copy_(std.clamp(min=self.std_floor))
        self.fitted.fill_(True)

    @property
    def floored(self) -> Tensor:
        """Bool ``[dim]``: dimensions whose std was below the floor (scaled by ``std_floor``)."""
        return self.scale <= self.std_floor

    def normalize(self, tokens: Tensor) -> Tensor:
        """``[..., dim]`` token units -> normalised units."""
        return (tokens - self.mean.to(tokens.dtype)) / self.scale.to(tokens.dtype)

    def denormalize(self, z: Tensor) -> Tensor:
        """``[..., dim]`` normalised units -> token units (metres, 6D rotation entries); differentiable."""
        return z * self.scale.to(z.dtype) + self.mean.to(z.dtype)


class ConvEncoder(nn.Module):
    """Small CNN ``[N, C, H, W] -> [N, out_dim]``: stride-2 3x3 conv blocks (GroupNorm, SiLU), an adaptive
    average pool to a fixed ``grid`` that keeps coarse spatial layout (where things moved), and a linear map.
    Works for any ``H, W >= 2 ** len(channels)``. ``norm=False`` drops the GroupNorm, which (with one channel per
    group at widths <= 8) rescales every map of every sample to unit variance: the amplitude of a frame
    difference, which carries the speed, is then lost."""

    def __init__(self, in_channels: int, channels: Sequence[int], out_dim: int, grid: tuple[int, int] = (2, 4),
                 norm: bool = True):
        super().__init__()
        if not channels:
            raise ValueError("channels must list at least one conv width")
        layers: list[nn.Module] = []
        width = in_channels
        for c in channels:
            layers += [nn.Conv2d(width, c, 3, stride=2, padding=1),
                       nn.GroupNorm(math.gcd(8, c), c) if norm else nn.Identity(),
                       nn.SiLU(inplace=True)]  # in place: no new activation buffer per block
            width = c
        self.convs = nn.Sequential(*layers)
        self.pool = nn.AdaptiveAvgPool2d(tuple(grid))
        self.proj = nn.Linear(width * grid[0] * grid[1], out_dim)

    def forward(self, x: Tensor) -> Tensor:
        h = self.convs(x)  # (N, C', h, w)
        if h.shape[-2:] != self.pool.output_size:  # at the grid already (e.g. 32 x 64 after 4 blocks): an identity
            h = self.pool(h)
        return self.proj(h.flatten(1))


class _NamedBackbone(nn.Module):
    """A torchvision (``torchvision:<name>``) or timm (``timm:<name>``) image model as a feature extractor."""

    def __init__(self, spec: str, pretrained: bool):
        super().__init__()
        library, _, name = spec.partition(":")
        if library not in ("torchvision", "timm") or not name:
            raise ValueError(f"backbone must be None or 'torchvision:<model>' / 'timm:<model>', got {spec!r}")
        try:
            if library == "timm":
                import timm

                self.net = timm.create_model(name, pretrained=pretrained, num_classes=0)
            else:
                import torchvision

                self.net = torchvision.models.get_model(name, weights="DEFAULT" if pretrained else None)
                for head in ("fc", "classifier", "heads", "head"):
                    if hasattr(self.net, head):
                        setattr(self.net, head, nn.Identity())
                        break
        except ImportError as err:
            raise ImportError(
                f"backbone {spec!r} needs the {library} package, which is not installed; "
                f"install it with `pip install roxdrive[vision]` (or `pip install {library}`), or use backbone: null"
            ) from err
        self.register_buffer("mean", torch.tensor(_IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(_IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, x: Tensor) -> Tensor:
        return self.net((x - self.mean) / self.std).flatten(1)


def _feature_dim(module: nn.Module, size: tuple[int, int] = (224, 224)) -> int:
    """Output width of an image backbone, from one dummy ``[1, 3, *size]`` forward pass."""
    was_training = module.training
    module.eval()
    with torch.no_grad():
        out = module(torch.zeros(1, 3, *size))
    module.train(was_training)
    if out.dim() != 2:
        raise ValueError(f"backbone must map [N, 3, H, W] to [N, F] features, got output shape {tuple(out.shape)}")
    return int(out.shape[1])


class InverseDynamicsVelocityField(nn.Module):
    """RF velocity field ``v_phi(a_sigma, sigma | I)`` of the AVFE (paper Eq. 5), in normalised token space.

    Per token ``l`` (frames ``l-1 -> l``) the context is ``fuse([f_{l-1}, f_l, f_l - f_{l-1}, m_l])`` with
    ``f`` the per-frame encoder features and ``m_l`` the pair's motion features: a motion CNN over
    ``[I_{l-1}, I_l - I_{l-1}]`` (``motion="difference"``) or a ``CorrelationMotionEncoder``. A
    bidirectional Transformer encoder mixes the context of all frames with the embedded noisy tokens, a
    sinusoidal sigma embedding and sinusoidal positions; a linear head returns the velocity of every token.

    Args:
        d_model: width of token features and the temporal Transformer (default 128).
        num_layers: temporal Transformer layers (default 2).
        num_heads: attention heads (default 4; must divide ``d_model``).
        ff_mult: Transformer feed-forward width as a multiple of ``d_model`` (default 2).
        channels: conv widths of the built-in CNNs (one stride-2 block each, default ``(16, 32, 64, 64)``).
        backbone: per-frame encoder: ``None`` = built-in CNN; ``"torchvision:<model>"`` or
            ``"timm:<model>"`` = a named image model (resolved lazily; needs ``pip install roxdrive[vision]``);
            or any ``nn.Module`` mapping ``[N, 3, H, W] -> [N, F]``.
        pretrained: load ImageNet weights for a named backbone (ignored otherwise).
        dropout: Transformer dropout (default 0).
        motion: the pair encoder: ``"difference"`` (a CNN over ``[I_{l-1}, I_l - I_{l-1}]``, the default) or
            ``"correlation"`` (a local cost volume of feature maps, ``CorrelationMotionEncoder``; needs >= 3
            ``channels``) or ``"ground"`` (the difference CNN over the image pair and over its metric top-down ground
            views through the embedded camera, ``GroundMotionEncoder``; frames of the embedded camera, uncropped).
        corr_radius: ``motion="correlation"`` only: the largest displacement of the cost volume, in
            pixels at a quarter of the frame's resolution (default 3).
        motion_norm: GroupNorm in the ``"difference"`` motion CNN (default True); see ``ConvEncoder``.
    """

    def __init__(
        self,
        d_model: int = 128,
        num_layers: int = 2,
        num_heads: int = 4,
        ff_mult: int = 2,
        channels: Sequence[int] = (16, 32, 64, 64),
        backbone: nn.Module | str | None = None,
        pretrained: bool = False,
        dropout: float = 0.0,
        motion: str = "difference",
        corr_radius: int = 3,
        motion_norm: bool = True,
    ):
        super().__init__()
        if motion not in MOTION_ENCODERS:
            raise ValueError(f"motion must be one of {MOTION_ENCODERS}, got {motion!r}")
        if d_model % num_heads or d_model % 2:
            raise ValueError(f"d_model ({d_model}) must be even and divisible by num_heads ({num_heads})")
        self.config: dict[str, Any] = {
            "d_model": d_model,
            "num_layers": num_layers,
            "num_heads": num_heads,
            "ff_mult": ff_mult,
            "channels": list(channels),
            "backbone": backbone if isinstance(backbone, str) or backbone is None else None,
            "custom_backbone": isinstance(backbone, nn.Module),
            "pretrained": pretrained,
            "dropout": dropout,
            "motion": motion,
            "corr_radius": corr_radius,
            "motion_norm": motion_norm,
        }
        if backbone is None:
            self.frame_encoder: nn.Module = ConvEncoder(3, channels, d_model)
            frame_dim = d_model
        else:
            self.frame_encoder = _NamedBackbone(backbone, pretrained) if isinstance(backbone, str) else backbone
            frame_dim = _feature_dim(self.frame_encoder)
        self.motion_encoder: nn.Module = (ConvEncoder(6, channels, d_model, norm=motion_norm) if motion == "difference"
                                          else CorrelationMotionEncoder(channels, d_model, corr_radius)
                                          if motion == "correlation" else GroundMotionEncoder(channels, d_model))
        self.fuse = nn.Sequential(nn.Linear(3 * frame_dim + d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        self.token_embed = nn.Linear(TOKEN_DIM, d_model)
        self.sigma_embed = nn.Sequential(nn.Linear(d_model, d_model), nn.SiLU(), nn.Linear(d_model, d_model))
        layer = nn.TransformerEncoderLayer(
            d_model, num_heads, ff_mult * d_model, dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.temporal = nn.TransformerEncoder(layer, num_layers, enable_nested_tensor=False)
        self.head = nn.Sequential(nn.LayerNorm(d_model), nn.Linear(d_model, TOKEN_DIM))

    def encode(self, frames: Tensor) -> Tensor:
        """Frame context ``[B, T, 3, H, W] -> [B, T-1, d_model]`` (independent of sigma: computed once per sample)."""
        _check_frames(frames)
        b, t = frames.shape[:2]
        return self.encode_packed(frames.flatten(0, 1), torch.full((b,), t - 1, device=frames.device))

    def encode_packed(self, frames: Tensor, lengths: Tensor) -> Tensor:
        """Context ``[B, max(lengths), d_model]`` of B clips packed one after the other in ``frames [sum(1 + lengths),
        3, H, W]`` (clip b: its ``1 + lengths[b]`` frames, ``lengths >= 1``), zeros past each clip's length; every
        frame and every adjacent pair is encoded once (the pairs that span two clips are dropped), on a CPU in
        batches of ``ENCODE_CHUNK``."""
        lengths = lengths.to(frames.device)
        if frames.dim() != 4 or frames.shape[1] != 3 or lengths.dim() != 1 or len(frames) != int((1 + lengths).sum()):
            raise ValueError(f"frames must have shape [sum(1 + lengths) = {int((1 + lengths).sum())}, 3, H, W], got "
                             f"{tuple(frames.shape)}")
        chunk = ENCODE_CHUNK if frames.device.type == "cpu" else len(frames)
        feats = torch.cat([self.frame_encoder(x) for x in frames.split(chunk)])  # (M, F)
        motion = self._pair_motion(frames, chunk)  # (M - 1, d) every adjacent pair
        pair = torch.cat([feats[:-1], feats[1:], feats[1:] - feats[:-1], motion], dim=-1)  # (M - 1, .)
        is_pair = torch.ones(len(pair), dtype=torch.bool, device=frames.device)
        is_pair[torch.cumsum(1 + lengths, 0)[:-1] - 1] = False  # (M - 1,) the pairs (last of b, first of b + 1)
        context = self.fuse(pair[is_pair])  # (sum(lengths), d) the clips' tokens in order
        is_token = torch.arange(int(lengths.max()), device=frames.device) < lengths[:, None]  # (B, L)
        return context.new_zeros(*is_token.shape, context.shape[-1]).masked_scatter(is_token[..., None], context)

    def _pair_motion(self, frames: Tensor, chunk: int) -> Tensor:
        """Motion features ``[M - 1, d_model]`` of every adjacent pair of ``frames [M, 3, H, W]``, in chunks."""
        if isinstance(self.motion_encoder, CorrelationMotionEncoder):  # each frame's feature map once
            maps = torch.cat([self.motion_encoder.frame_features(x) for x in frames.split(chunk)])
            return torch.cat([self.motion_encoder.pairs(maps[i : i + chunk + 1]) for i in range(0, len(maps) - 1, chunk)])
        if isinstance(self.motion_encoder, GroundMotionEncoder):
            return torch.cat([self.motion_encoder(frames[i : i + chunk + 1]) for i in range(0, len(frames) - 1, chunk)])
        return torch.cat([self.motion_encoder(motion_input(frames[i : i + chunk + 1]))
                          for i in range(0, len(frames) - 1, chunk)])

    def velocity(self, context: Tensor, a_sigma: Tensor, sigma: Tensor, is_padding: Tensor | None = None) -> Tensor:
        """Velocity ``[B, L, 9]`` from ``context [B, L, d_model]``, noisy tokens ``a_sigma [B, L, 9]`` and
        ``sigma [B]``; ``is_padding [B, L]`` bool marks tokens no token attends to (their own velocity is meaningless)."""
        if a_sigma.shape[:2] != context.shape[:2] or a_sigma.shape[-1] != TOKEN_DIM:
            raise ValueError(f"a_sigma must have shape {(*context.shape[:2], TOKEN_DIM)}, got {tuple(a_sigma.shape)}")
        if sigma.shape != (context.shape[0],):
            raise ValueError(f"sigma must have shape ({context.shape[0]},), got {tuple(sigma.shape)}")
        d = context.shape[-1]
        position = sinusoidal_embedding(torch.arange(context.shape[1], device=context.device), d, scale=1.0)
        h = context + self.token_embed(a_sigma) + position.to(context.dtype)  # (B, L, d)
        h = h + self.sigma_embed(sinusoidal_embedding(sigma, d).to(context.dtype)).unsqueeze(1)
        return self.head(self.temporal(h, src_key_padding_mask=is_padding))

    def forward(self, frames: Tensor, a_sigma: Tensor, sigma: Tensor) -> Tensor:
        """``v_phi(a_sigma, sigma | frames)``: ``[B, T, 3, H, W], [B, T-1, 9], [B] -> [B, T-1, 9]``."""
        return self.velocity(self.encode(frames), a_sigma, sigma)


def length_grouped_noise(lengths: Tensor, max_length: int, generator: torch.Generator | None = None,
                         device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> Tensor:
    """Starting noise ``[B, max_length, 9]`` of clips with ``lengths [B]`` tokens (Algorithm 2's sigma = 1 draw):
    one ``randn [n_t, t, 9]`` block per distinct length t, shortest first, rows in batch order, zeros past each
    clip's length; the stream one ``AVFE.estimate`` call per length would draw from ``generator``."""
    noise = torch.zeros(len(lengths), max_length, TOKEN_DIM, device=device, dtype=dtype)
    for t in torch.unique(lengths).tolist():
        rows = torch.nonzero(lengths == t).flatten()
        noise[rows.to(noise.device), :t] = torch.randn((len(rows), t, TOKEN_DIM), generator=generator,
                                                       device=device, dtype=dtype)
    return noise


def _check_frames(frames: Tensor) -> None:
    if not isinstance(frames, Tensor) or not frames.is_floating_point():
        raise ValueError("frames must be a floating-point torch.Tensor of shape [B, T, 3, H, W]")
    if frames.dim() != 5 or frames.shape[2] != 3 or frames.shape[1] < 2:
        raise ValueError(f"frames must have shape [B, T, 3, H, W] with T >= 2, got {tuple(frames.shape)}")


class AVFE(nn.Module):
    """The evaluator ``E_phi``: velocity field + token normaliser + the Euler sampler (paper Algorithm 2, line 3).

    Args:
        model: the velocity field (normalised token space).
        normalizer: token statistics; a fresh (identity) one when ``None``.
        frame_rate: frame rate of the windows (Hz), for low-speed suppression (default 12).
        min_speed: ego speeds at or below this (m/s) are zeroed by :meth:`estimate_trajectory` (paper 0.6).
        image_size: ``(H, W)`` of the training frames; frames of another size are resized to it (area /
            antialiased bilinear) before encoding, so a world model rendering at a larger size can be judged
            by an AVFE trained on smaller frames. ``None`` = use frames as given.
        crop_top: share of the (resized) frame's rows cut from its top before encoding (default 0; ours, not the
            paper's): 0.5 keeps the ground below the horizon of the level embedded camera, where the ego motion
            shows, and drops the sky, which shows none.
    """

    def __init__(
        self,
        model: InverseDynamicsVelocityField,
        normalizer: TokenNormalizer | None = None,
        frame_rate: float = 12.0,
        min_speed: float = 0.6,
        image_size: tuple[int, int] | None = None,
        crop_top: float = 0.0,
    ):
        super().__init__()
        if not 0.0 <= crop_top < 1.0:
            raise ValueError(f"crop_top must be in [0, 1), got {crop_top}")
        if not frame_rate > 0:
            raise ValueError(f"frame_rate must be > 0, got {frame_rate}")
        if min_speed < 0:
            raise ValueError(f"min_speed must be >= 0, got {min_speed}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"image_size must be None or (H, W) with H, W >= 1, got {image_size}")
        self.model = model
        self.normalizer = normalizer if normalizer is not None else TokenNormalizer()
        self.frame_rate = float(frame_rate)
        self.min_speed = float(min_speed)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.crop_top = float(crop_top)

    def fit_frames(self, frames: Tensor) -> Tensor:
        """``frames [B, T, 3, H, W]`` resized to ``image_size`` (unchanged when it matches or is ``None``), then the top
        ``crop_top`` share of the rows cut (``[B, T, 3, H - floor(crop_top H), W]``)."""
        _check_frames(frames)
        frames = self._resize(frames)
        return frames[..., int(self.crop_top * frames.shape[-2]):, :] if self.crop_top else frames

    def _resize(self, frames: Tensor) -> Tensor:
        if self.image_size is None or tuple(frames.shape[-2:]) == self.image_size:
            return frames
        b, t = frames.shape[:2]
        flat = frames.flatten(0, 1)  # (B T, 3, H, W)
        h, w = self.image_size
        if flat.shape[-2] % h == 0 and flat.shape[-1] % w == 0:  # "area" resampling: the mean of each block
            out = block_mean(flat, flat.shape[-2] // h, flat.shape[-1] // w)
        else:
            out = F.interpolate(flat, size=self.image_size, mode="bilinear", antialias=True, align_corners=False)
        return out.clamp(0.0, 1.0).view(b, t, 3, h, w)

    def forward(self, frames: Tensor, a_sigma: Tensor, sigma: Tensor) -> Tensor:
        """Velocity in normalised token space, see :meth:`InverseDynamicsVelocityField.forward`."""
        return self.model(self.fit_frames(frames), a_sigma, sigma)

    @torch.no_grad()
    def estimate(self, frames: Tensor | Sequence[Tensor], steps: int = 10,
                 generator: torch.Generator | None = None) -> Tensor:
        """Action tokens ``[B, T-1, 9]`` (token units) of ``frames [B, T, 3, H, W]``: Euler integration of the
        velocity field from sigma = 1 to 0 with ``steps`` uniform steps; the frames are encoded once.

        ``generator`` seeds the starting noise (drawn on the generator's device, then moved to the frames').
        ``frames`` may also be B clips ``[T_b, 3, H, W]`` of different lengths (``T_b >= 2``), sampled in ONE batch
        (Algorithm 2 over every clip at once; ``encode_packed``): the result is ``[B, max T_b - 1, 9]`` with
        padding past each clip's ``T_b - 1`` tokens (masked in the Transformer, meaningless), and the noise is
        ``length_grouped_noise``'s, what one call per clip length would draw, shortest first.
        """
        if isinstance(frames, Tensor):
            context = self.model.encode(self.fit_frames(frames))  # (B, L, d)
            device, lengths = frames.device, None
        else:
            device = frames[0].device
            lengths = torch.tensor([len(clip) - 1 for clip in frames])  # (B,)
            packed = torch.cat([self.fit_frames(clip[None])[0] for clip in frames])  # (sum T_b, 3, h, w)
            context = self.model.encode_packed(packed, lengths)  # (B, L_max, d)
        shape = (*context.shape[:2], TOKEN_DIM)
        noise_device = generator.device if generator is not None else device
        if lengths is None:
            noise = torch.randn(shape, generator=generator, device=noise_device, dtype=context.dtype)
            field = lambda a, s: self.model.velocity(context, a, s)  # noqa: E731
        else:
            noise = length_grouped_noise(lengths, shape[1], generator, noise_device, context.dtype)
            is_padding = torch.arange(shape[1], device=device) >= lengths.to(device)[:, None]  # (B, L_max)
            field = lambda a, s: self.model.velocity(context, a, s, is_padding)  # noqa: E731
        z = euler_sample(field, shape, steps=steps, noise=noise.to(device))
        return self.normalizer.denormalize(z)

    @torch.no_grad()
    def estimate_trajectory(self, frames: Tensor | Sequence[Tensor], steps: int = 10,
                            generator: torch.Generator | None = None, suppress: bool = True) -> Tensor:
        """Ego poses ``[B, T-1, 3]`` (x, y, yaw; m, rad) of frames ``1..T-1`` in the first frame's ego frame.

        Tokens from :meth:`estimate` are composed in SE(3) (Phi_h) and read as planar poses; with ``suppress``
        the steps at or below ``min_speed`` are zeroed (App. F). For B clips of different lengths (see
        :meth:`estimate`): ``[B, max T_b - 1, 3]``, pose h of clip b exact for ``h < T_b - 1`` (composition and
        suppression are causal), padding after.
        """
        positions, headings = compose_tokens(self.estimate(frames, steps, generator))
        traj = torch.cat([positions, headings.unsqueeze(-1)], dim=-1)  # (B, L, 3)
        if suppress:
            traj = suppress_low_speed(traj, frame_rate=self.frame_rate, min_speed=self.min_speed)
        return traj

    def freeze(self) -> AVFE:
        """Eval mode and ``requires_grad = False`` on every parameter; returns ``self``."""
        self.eval()
        for p in self.parameters():
            p.requires_grad_(False)
        return self

    @classmethod
    def from_checkpoint(
        cls, path: str | os.PathLike, backbone: nn.Module | None = None, map_location: str | torch.device = "cpu"
    ) -> AVFE:
        """Rebuild a frozen AVFE from an ``avfe`` stage checkpoint (``python train.py fit --config configs/avfe.yaml``).

        The architecture comes from the hyperparameters the stage saved (``roxdrive_meta["avfe"]``); a custom
        ``nn.Module`` backbone cannot be saved by name and must be passed as ``backbone``.

        Raises:
            CheckpointError: the file is missing, unreadable, from another stage, or lacks the AVFE config.
        """
        ckpt = load_stage_checkpoint(path, "avfe")
        meta = ckpt.get("roxdrive_meta", {}).get("avfe")
        if not isinstance(meta, dict) or "model" not in meta:
            raise CheckpointError(f"checkpoint {path} has no roxdrive_meta['avfe'] model config to rebuild from")
        config = dict(meta["model"])
        if config.pop("custom_backbone", False):
            if backbone is None:
                raise CheckpointError(
                    f"checkpoint {path} was trained with a custom backbone module; pass it as backbone="
                )
            config["backbone"] = backbone
        model = InverseDynamicsVelocityField(**config)
        avfe = cls(model, TokenNormalizer(), frame_rate=meta["frame_rate"], min_speed=meta["min_speed"],
                   image_size=meta.get("image_size"), crop_top=meta.get("crop_top", 0.0))
        prefix = "avfe."
        state = {k[len(prefix) :]: v for k, v in ckpt["state_dict"].items() if k.startswith(prefix)}
        avfe.load_state_dict(state)
        return avfe.to(map_location).freeze()
