"""Scene renderer: a front-view pinhole image and a BEV raster of a canonical ``Scene`` from any ego pose.

Stands in for the camera observations X of the world model (Sec. 3) wherever a scene has no images,
and yields the front-view sequences I from which the AVFE estimates ego motion (Sec. 4.2).

Design. At construction the scene map is rasterized once, in the global frame, into two uint8 rasters
at ``raster_resolution`` m/px covering the ego path's bounding box plus a margin of the camera's
``far`` distance, exactly at pixel centres (``fill_polygons``; painted lines are their shapely
buffers, so a marking sits within half a raster pixel of its polyline): a colour raster (asphalt and
off-road ground with a world-anchored value-noise texture seeded from the scene id, curbs, DASHED lane
dividers) and a semantic raster (drivable, boundary, solid divider). The texture and the dashes anchor the image to the world, so forward motion
on a straight road changes the frames (without them inverse dynamics would be unobservable).

* ``front`` (``front_views`` for the images of several scenes in one call): the ground is flat in the ego
  frame, so each ground pixel has a fixed ego-frame ground point, footprint and mip level; the ground of
  an image is one rigid transform of those points and one gather of four 32-bit RGB0 texels per mip
  level, sampled trilinearly from a mip-map at the pixel's ground footprint (so distant markings do not
  alias into flicker). Agents are 3D boxes intersected exactly (slab method) with the rays of the
  pixels inside each box's projected bounding rectangle (of its part beyond ``NEAR_CLIP``,
  ``_box_rectangles``), all boxes of all images of all scenes in one pass: on CPU one numba-compiled
  loop over each rectangle's pixels (``_box_hits_kernel``, images split among the intra-op threads), on
  other devices batched tensor ops over (pair, pixel) triples (``_box_hits_tensor``); the two give
  bit-identical hits. The nearest hit wins against other boxes and against the ground; faces are shaded by
  category colour and face normal. Rays above the horizon or beyond ``far`` see a sky gradient over the ray's elevation
  (horizon colour at 0, zenith colour from ``SKY_ZENITH_SIN``; fixed to the camera, so it never moves
  with the ego), and surfaces fade into it over the far half of the range (fog), so nothing pops at
  ``far``. ``roxdrive.render_reference`` keeps the unfused path this replaced, as the reference the
  tests and benchmarks compare against (they agree to float32 rounding).
* ``bev``: the semantic raster is resampled into the ego frame from the mip level of the BEV pixel
  size (map channels are area coverages) and agents are rasterized as oriented boxes by point-in-box
  tests at pixel centres.

Every per-pixel computation depends only on its own frame's inputs, so a batch renders exactly
(bit-identically) the images its frames render one at a time, and the same inputs always give the
same pixels. Rendering is not differentiable (it runs under ``torch.no_grad``).

Every trigonometric function is evaluated in float64 (or once, at construction), and every blend is one
elementwise op (``lerp``), so SIMD and scalar code paths round identically. A renderer can live on any
device (``SceneRenderer.to``); rendering then allocates only there.

Memory: the rasters with their mip-maps hold about 9.3 bytes per raster pixel (4 colour, 3 semantic,
times 4/3 for the mip-maps): a 250 m curved path at 0.2 m/px takes ~23 MB. They are sampled by gathering from the uint8 arrays (``sample_raster``,
``MipChain``; no float copy of a raster is made, which ``grid_sample`` would need). Poses that see beyond the raster
see its edge pixels stretched outward (border padding).
"""

from __future__ import annotations

import math
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import astuple, dataclass

import numba
import numpy as np
import shapely
import torch
from torch import Tensor

from roxdrive.scenes import CATEGORIES, Polylines, Scene

#: BEV channels, in order. ``vehicle``: car, truck, bus; ``vulnerable``: pedestrian, cyclist,
#: motorcycle; ``static``: barrier, cone, other. Map channels are area coverages in [0, 1], agent
#: channels binary masks.
BEV_CHANNELS = ("drivable", "boundary", "divider", "vehicle", "vulnerable", "static")
AGENT_GROUPS = {
    "vehicle": ("car", "truck", "bus"),
    "vulnerable": ("pedestrian", "cyclist", "motorcycle"),
    "static": ("barrier", "cone", "other"),
}
#: base RGB in [0, 1] of each agent category in ``front`` (before face shading and fog).
CATEGORY_COLORS = {
    "car": (0.85, 0.12, 0.12),
    "truck": (0.95, 0.55, 0.08),
    "bus": (0.95, 0.85, 0.10),
    "pedestrian": (0.10, 0.85, 0.90),
    "cyclist": (0.15, 0.30, 0.95),
    "motorcycle": (0.60, 0.20, 0.90),
    "barrier": (0.55, 0.33, 0.18),
    "cone": (1.00, 0.40, 0.70),
    "other": (0.75, 0.75, 0.45),
}
#: unit direction towards the light, global frame; shade = AMBIENT + (1 - AMBIENT) (1 + n.L) / 2
#: (half-Lambert: all six box faces get distinct shades, so box edges read).
LIGHT_DIR = (0.35, 0.6, 0.72)
AMBIENT = 0.35
GROUND_Z_EPS = 1e-3  # m; |box centre height above ego ground| below this means "z not given": box on ground
LANE_HALF_WIDTH = 1.75  # m; drivable area buffered around lane centerlines when ``drivable`` is empty
DASH_LENGTH, DASH_GAP = 3.0, 6.0  # m along arc length, from each divider's first point
BOUNDARY_WIDTH, DIVIDER_WIDTH = 0.5, 0.4  # m, painted widths
NOISE_SPACING = (0.6, 5.0)  # m; value-noise lattice spacing of the fine and coarse octaves
NOISE_WEIGHTS = (0.65, 0.35)
FOG_START = 0.5  # fraction of ``far`` where the fade into the sky begins
SKY_HORIZON, SKY_ZENITH = (0.78, 0.84, 0.90), (0.35, 0.55, 0.85)
SKY_ZENITH_SIN = 0.5  # sine of the ray elevation (30 deg) from which the sky has the zenith colour
ASPHALT, OFFROAD = (0.34, 0.34, 0.36), (0.36, 0.43, 0.26)
CURB, PAINT = (0.78, 0.76, 0.70), (0.96, 0.96, 0.92)
_CHUNK_TRIPLES = 1 << 20  # (frame, agent, pixel) triples evaluated at once in the BEV agent pass
_CHUNK_BOX_TRIPLES = 1 << 16  # (pair, pixel) triples ray-cast at once by ``front_views``, per intra-op thread
_CHUNK_FRAMES = 12  # images whose ground ``front_views`` samples at once, per intra-op thread (fits the cache)
_NO_HIT = torch.iinfo(torch.int64).max
NEAR_CLIP = 0.1  # m; depth of the plane agent boxes are clipped at to bound their pixels (``_box_rectangles``)
MIP_LEVELS = 8  # mip-map levels of the rasters (0.2 m .. 25.6 m texels at the default resolution)
_EMPTY = Polylines()


def _check_config(obj, checks: dict[str, bool], hint: str) -> None:
    bad = [f"{name}={getattr(obj, name)!r}" for name, ok in checks.items() if not ok]
    if bad:
        raise ValueError(f"{type(obj).__name__}: invalid {', '.join(bad)}; {hint}")


@dataclass
class CameraConfig:
    """Front-view pinhole camera rigidly mounted on the ego, looking along ego +x.

    height, width: image size (pixels). hfov_deg: horizontal field of view (degrees, in (0, 180));
    square pixels, so the focal length is f = (width / 2) / tan(hfov / 2) pixels in both axes.
    mount_x: optical centre, metres forward of the ego pose origin (on the ego's x axis, y = 0).
    mount_z: optical centre, metres above the ground (> 0). pitch_deg: degrees, positive tilts the
    optical axis down. far: metres of range (along the ray) beyond which everything is sky; surfaces
    fade into the sky from ``FOG_START * far``.
    """

    height: int = 64
    width: int = 128
    hfov_deg: float = 100.0
    mount_x: float = 1.5
    mount_z: float = 1.6
    pitch_deg: float = 0.0
    far: float = 80.0

    def __post_init__(self) -> None:
        _check_config(self, {
            "height": self.height >= 1, "width": self.width >= 1, "hfov_deg": 0.0 < self.hfov_deg < 180.0,
            "mount_x": math.isfinite(self.mount_x), "mount_z": 0.0 < self.mount_z < math.inf,
            "pitch_deg": -90.0 < self.pitch_deg < 90.0, "far": 0.0 < self.far < math.inf,
        }, "need height, width >= 1, 0 < hfov_deg < 180, finite mount_x, mount_z > 0 (above the ground), "
           "|pitch_deg| < 90 and far > 0")

    @property
    def focal(self) -> float:
        """Focal length f = (W / 2) / tan(hfov / 2) in pixels."""
        return (self.width / 2) / math.tan(math.radians(self.hfov_deg) / 2)

    def intrinsics(self) -> Tensor:
        """Pinhole ``K [3, 3]`` float64 (pixels), principal point at the image centre (W / 2, H / 2)."""
        f = self.focal
        return torch.tensor([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]],
                            dtype=torch.float64)


@dataclass
class BEVConfig:
    """Ego-centred bird's-eye-view raster: ``size`` x ``size`` pixels of ``resolution`` metres.

    The ego origin sits at the image centre, ego +x (forward) points up (decreasing row) and ego +y
    (left) points left (decreasing column): pixel (r, c) has its centre at ego
    x = (size / 2 - r - 0.5) * resolution, y = (size / 2 - c - 0.5) * resolution.
    """

    size: int = 64
    resolution: float = 0.5

    def __post_init__(self) -> None:
        _check_config(self, {"size": self.size >= 1, "resolution": 0.0 < self.resolution < math.inf},
                      "need size >= 1 and resolution > 0 (metres per pixel)")


def camera_from_ego(camera: CameraConfig) -> Tensor:
    """Rotation ``[3, 3]`` float64 taking ego-frame vectors to OpenCV camera axes.

    Rows are the camera axes in the ego frame (x forward, y left, z up), with p = pitch (down > 0):
    x_cam (right) = (0, -1, 0), y_cam (down) = (-sin p, 0, -cos p), z_cam (forward) = (cos p, 0, -sin p).
    A point maps as p_cam = R (p_ego - (mount_x, 0, mount_z)).
    """
    p = math.radians(camera.pitch_deg)
    s, c = math.sin(p), math.cos(p)
    return torch.tensor([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]], dtype=torch.float64)


def project_points(points_ego: Tensor, camera: CameraConfig) -> tuple[Tensor, Tensor]:
    """Pinhole projection of ego-frame points into the front camera (Sec. 4.2 front view).

    ``points_ego [..., P, 3]`` metres, ego frame. Returns ``uv [..., P, 2]`` pixels (u right along the
    width, v down along the height; pixel (r, c) has its centre at (c + 0.5, r + 0.5)) and
    ``depth [..., P]`` metres along the optical axis (camera z). Camera axes are OpenCV's, rotated by
    ``camera_from_ego``. uv is NaN where depth <= 0 (behind the camera): such points have no image.
    """
    if points_ego.ndim < 2 or points_ego.shape[-1] != 3:
        raise ValueError(f"points_ego must have shape [..., P, 3], got {list(points_ego.shape)}")
    dtype = points_ego.dtype if points_ego.is_floating_point() else torch.float32
    pts = points_ego.to(dtype)
    rot = camera_from_ego(camera).to(pts.device, dtype)
    mount = torch.tensor([camera.mount_x, 0.0, camera.mount_z], dtype=dtype, device=pts.device)
    cam = (pts - mount) @ rot.T  # [..., P, 3]
    depth = cam[..., 2]
    in_front = depth > 0
    xy = cam[..., :2] / torch.where(in_front, depth, torch.ones_like(depth)).unsqueeze(-1)
    centre = torch.tensor([camera.width / 2, camera.height / 2], dtype=dtype, device=pts.device)
    uv = camera.focal * xy + centre
    return torch.where(in_front.unsqueeze(-1), uv, torch.full_like(uv, math.nan)), depth


def pixel_rays(camera: CameraConfig) -> Tensor:
    """Unit ray directions ``[H, W, 3]`` float64 through each pixel centre, ego frame.

    The ray of pixel (r, c) is R^T K^-1 (c + 0.5, r + 0.5, 1), normalized (R = ``camera_from_ego``), so a
    distance t along it is the metric range from the optical centre.
    """
    f = camera.focal
    v, u = torch.meshgrid(torch.arange(camera.height, dtype=torch.float64) + 0.5,
                          torch.arange(camera.width, dtype=torch.float64) + 0.5, indexing="ij")
    cam = torch.stack([(u - camera.width / 2) / f, (v - camera.height / 2) / f, torch.ones_like(u)], -1)
    rays = cam @ camera_from_ego(camera)  # R^T applied to row vectors
    return rays / rays.norm(dim=-1, keepdim=True)


def ray_box_intersection(origins: Tensor, dirs: Tensor, centres: Tensor, heading: Tensor,
                         half_extents: Tensor) -> tuple[Tensor, Tensor]:
    """Entry distance and face of rays hitting yaw-rotated boxes (slab method), any common frame.

    ``origins [..., 3]``, ``dirs [..., 3]`` (any length; t is in units of it), box ``centres [..., 3]``,
    ``heading [..., 2]`` (cos, sin of the box yaw about +z) and ``half_extents [..., 3]`` (half length,
    width, height) broadcast together. Returns ``t [...]`` (inf where the ray misses, starts inside the
    box or passes behind its origin) and ``face [...]`` long, the face entered: 0 -x, 1 +x, 2 -y, 3 +y,
    4 -z, 5 +z in box axes.
    """
    cos, sin = heading[..., 0], heading[..., 1]
    rel = origins - centres
    o = torch.stack([cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1],
                     rel[..., 2]], -1)
    d = torch.stack(torch.broadcast_tensors(cos * dirs[..., 0] + sin * dirs[..., 1],
                                            -sin * dirs[..., 0] + cos * dirs[..., 1], dirs[..., 2]), -1)
    tiny = torch.finfo(d.dtype).tiny ** 0.5
    d = torch.where(d.abs() < tiny, torch.full_like(d, tiny), d)  # parallel rays: planes at +-huge t
    signed = torch.copysign(half_extents.expand_as(d), d)  # the plane entered on each axis is at -signed
    t_near = -(signed + o) / d  # [..., 3]
    t_far = (signed - o) / d
    t_enter, axis = t_near.max(dim=-1)
    t_exit = t_far.min(dim=-1).values
    hit = (t_enter <= t_exit) & (t_enter > 0)
    entered_positive = torch.gather(d, -1, axis.unsqueeze(-1)).squeeze(-1) < 0
    face = 2 * axis + entered_positive.long()
    return torch.where(hit, t_enter, torch.full_like(t_enter, math.inf)), face


def sample_raster(raster: Tensor, pix: Tensor) -> Tensor:
    """Bilinear sample of a channels-last ``raster [Hr, Wr, C]`` (any dtype) at ``pix [..., 2]``.

    ``pix`` = (column, row) continuous pixel coordinates with pixel centres at +0.5; samples outside
    repeat the edge pixels. Same values as ``grid_sample(align_corners=False, padding_mode="border")``
    but gathers from the raster's own dtype (uint8 here), so no float copy of the raster is made.
    Returns ``[..., C]`` float32 in raster units.
    """
    h, w, c = raster.shape
    x = (pix[..., 0] - 0.5).clamp(0, w - 1)
    y = (pix[..., 1] - 0.5).clamp(0, h - 1)
    x0 = x.floor().clamp(max=max(w - 2, 0))
    y0 = y.floor().clamp(max=max(h - 2, 0))
    fx, fy = (x - x0).unsqueeze(-1), (y - y0).unsqueeze(-1)
    x0, y0 = x0.long(), y0.long()
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    flat = raster.reshape(h * w, c)

    def at(yy: Tensor, xx: Tensor) -> Tensor:
        return flat[(yy * w + xx).reshape(-1)].reshape(*x.shape, c).float()

    top = at(y0, x0) * (1 - fx) + at(y0, x1) * fx
    bottom = at(y1, x0) * (1 - fx) + at(y1, x1) * fx
    return top * (1 - fy) + bottom * fy


def build_mipmaps(raster: Tensor, levels: int) -> list[Tensor]:
    """Mip chain of a uint8 ``raster [Hr, Wr, C]``: level l is the 2^l x 2^l box average (rounded half up).

    Level l pixel (i, j) covers level-(l-1) pixels [2i, 2i + 2) x [2j, 2j + 2); windows cut by an odd
    edge average their in-raster pixels (edge padding repeats them, which leaves the mean unchanged).
    At most ``levels`` levels, fewer when the raster shrinks to one pixel.
    """
    chain = [raster]
    while len(chain) < levels and min(chain[-1].shape[:2]) > 1:
        chain.append(torch.from_numpy(_mip_level(np.ascontiguousarray(chain[-1].numpy()))))
    return chain


@numba.njit(cache=True, nogil=True)
def _mip_level(prev):
    """The next mip level of ``prev [H, W, C]`` uint8: (the sum of each 2 x 2 window, edge-padded, + 2) // 4."""
    height, width, channels = prev.shape
    out = np.empty(((height + 1) // 2, (width + 1) // 2, channels), dtype=np.uint8)
    for i in range(out.shape[0]):
        r0, r1 = 2 * i, min(2 * i + 1, height - 1)
        for j in range(out.shape[1]):
            c0, c1 = 2 * j, min(2 * j + 1, width - 1)
            for c in range(channels):
                total = (np.int32(prev[r0, c0, c]) + np.int32(prev[r1, c0, c]) + np.int32(prev[r0, c1, c])
                         + np.int32(prev[r1, c1, c]))
                out[i, j, c] = (total + 2) // 4
    return out


@numba.njit(cache=True, nogil=True)
def _colour_raster(tex, drivable, curb, dash, palette, rgb):
    """RGB of every raster pixel into ``rgb [H, W, 4]``: paint on dashes, else curb, else asphalt (drivable) or
    off-road, the ground ones modulated by the texture ``tex [H, W]`` (asphalt 0.8 + 0.4 tex, off-road
    0.7 + 0.6 tex), rounded half to even; ``palette [4, 3]``: off-road, asphalt, curb, paint, 0-255 float32."""
    ground0, ground1 = np.float32(0.7), np.float32(0.6)
    road0, road1 = np.float32(0.8), np.float32(0.4)
    low, high = np.float32(0.0), np.float32(255.0)
    for r in range(tex.shape[0]):
        for c in range(tex.shape[1]):
            ground, road = ground0 + ground1 * tex[r, c], road0 + road1 * tex[r, c]
            for i in range(3):
                if dash[r, c]:
                    value = palette[3, i]
                elif curb[r, c]:
                    value = palette[2, i]
                elif drivable[r, c]:
                    value = palette[1, i] * road
                else:
                    value = palette[0, i] * ground
                rgb[r, c, i] = np.uint8(min(max(np.rint(value), low), high))


class MipChain:
    """A mip chain (``build_mipmaps``) in one flat ``[sum_l Hl Wl, C]`` uint8 buffer, sampled trilinearly.

    ``sample`` reads the eight taps of every point (2 levels x 2 x 2 pixels) with one gather, for any
    mix of per-point levels, with the arithmetic of ``sample_raster`` on each level.
    """

    def __init__(self, levels: list[Tensor]):
        self.shapes = [tuple(level.shape[:2]) for level in levels]
        self.channels = levels[0].shape[-1]
        self.flat = torch.cat([level.reshape(-1, self.channels) for level in levels])
        sizes = torch.tensor([h * w for h, w in self.shapes])
        self._offset = torch.cumsum(sizes, 0) - sizes  # [L] first flat row of each level
        self._height = torch.tensor([h for h, _ in self.shapes])
        self._width = torch.tensor([w for _, w in self.shapes])

    @property
    def nbytes(self) -> int:
        return self.flat.numel() * self.flat.element_size()

    def to(self, device: torch.device | str) -> MipChain:
        """Move the buffer and its level tables to ``device``, in place; returns self."""
        for name in ("flat", "_offset", "_height", "_width"):
            setattr(self, name, getattr(self, name).to(device))
        return self

    def level(self, lvl: int) -> Tensor:
        """Level ``lvl`` as a ``[Hl, Wl, C]`` view."""
        h, w = self.shapes[lvl]
        return self.flat[int(self._offset[lvl]) : int(self._offset[lvl]) + h * w].view(h, w, self.channels)

    def sample(self, pix: Tensor, level: Tensor) -> Tensor:
        """Trilinear sample at level-0 pixel coordinates ``pix [..., 2]`` (centres at +0.5).

        ``level [...]`` (broadcast with pix's batch dims) is the fractional mip level log2(footprint /
        resolution), clamped to the chain; levels floor(level) and floor(level) + 1 are blended, each
        sampled bilinearly with border padding as ``sample_raster``. Returns ``[..., C]`` float32.
        """
        top = len(self.shapes) - 1
        level = torch.as_tensor(level, dtype=torch.float32).clamp(0, top)
        low = level.floor().clamp(max=max(top - 1, 0))
        weight = (level - low).unsqueeze(-1)
        lv = torch.stack([low, (low + 1).clamp(max=top)]).long()  # fine and coarse level
        lv = lv.reshape(2, *[1] * (pix.ndim - 1 - level.ndim), *level.shape)  # [2, ...] broadcast with pix
        w, h, offset = self._width[lv], self._height[lv], self._offset[lv]
        scale = torch.exp2(-lv.float())  # exact powers of two
        x = (pix[..., 0] * scale - 0.5).clamp(min=0).minimum(w - 1)
        y = (pix[..., 1] * scale - 0.5).clamp(min=0).minimum(h - 1)
        x0 = x.floor().minimum((w - 2).clamp(min=0))
        y0 = y.floor().minimum((h - 2).clamp(min=0))
        fx, fy = (x - x0).unsqueeze(-1), (y - y0).unsqueeze(-1)
        x0, y0 = x0.long(), y0.long()
        x1, y1 = (x0 + 1).minimum(w - 1), (y0 + 1).minimum(h - 1)
        taps = torch.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1]) + offset  # [4, 2, ...]
        v = self.flat[taps.reshape(-1)].reshape(*taps.shape, self.channels).float()
        top_row = v[0] * (1 - fx) + v[1] * fx
        bottom_row = v[2] * (1 - fx) + v[3] * fx
        both = top_row * (1 - fy) + bottom_row * fy  # [2, ..., C]
        return both[0] + weight * (both[1] - both[0])


def _hash_unit(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic hash of integer lattice coordinates to [0, 1) (splitmix64 finalizer), float32."""
    with np.errstate(over="ignore"):
        h = (ix.astype(np.int64).view(np.uint64) * np.uint64(0x9E3779B97F4A7C15)
             ^ iy.astype(np.int64).view(np.uint64) * np.uint64(0xC2B2AE3D27D4EB4F)
             ^ np.uint64(seed) * np.uint64(0x165667B19E3779F9))
        h ^= h >> np.uint64(30)
        h *= np.uint64(0xBF58476D1CE4E5B9)
        h ^= h >> np.uint64(27)
        h *= np.uint64(0x94D049BB133111EB)
        h ^= h >> np.uint64(31)
    return ((h >> np.uint64(40)).astype(np.float64) / float(1 << 24)).astype(np.float32)


def value_noise(xs: np.ndarray, ys: np.ndarray, spacing: float, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] on the grid ``xs [W] x ys [H]`` (global metres), ``[H, W]`` float32.

    Lattice values hash the integer global lattice coordinates (spacing metres) with ``seed``, and are
    interpolated with a smoothstep; separable, so a world point gets the same value in any raster.
    """
    def axis(coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        u = coords / spacing
        i0 = np.floor(u).astype(np.int64)
        f = (u - i0).astype(np.float32)
        return i0, i0 - i0.min(), f * f * (3 - 2 * f)

    ix, jx, fx = axis(xs)
    iy, jy, fy = axis(ys)
    gx = np.arange(ix.min(), ix.max() + 2)
    gy = np.arange(iy.min(), iy.max() + 2)
    lattice = _hash_unit(gx[None, :], gy[:, None], seed)  # [Ly, Lx]
    out = np.empty((len(ys), len(xs)), dtype=np.float32)
    _value_noise_kernel(lattice, jx, fx, jy, fy, out)
    return out


@numba.njit(cache=True, nogil=True)
def _value_noise_kernel(lattice, jx, fx, jy, fy, out):
    """``out[r, c]``: the lattice blended along x at rows ``jy[r]``, ``jy[r] + 1``, then along y (float32, in the
    order ``a * (1 - f) + b * f`` of every blend)."""
    one = np.float32(1.0)
    for r in range(out.shape[0]):
        a, wa, wb = jy[r], one - fy[r], fy[r]
        for c in range(out.shape[1]):
            x, f, g = jx[c], fx[c], one - fx[c]
            out[r, c] = (lattice[a, x] * g + lattice[a, x + 1] * f) * wa + (
                lattice[a + 1, x] * g + lattice[a + 1, x + 1] * f) * wb


def dash_pieces(line: np.ndarray, dash: float = DASH_LENGTH, gap: float = DASH_GAP,
                step: float = 0.5) -> list[np.ndarray]:
    """Split a polyline ``[P, 2]`` into dashes ``[k, 2]`` of ``dash`` metres every ``dash + gap`` metres.

    Dashes start at arc length 0, dash + gap, ...; each is resampled every <= ``step`` metres along the
    polyline (so curves keep their shape); a last dash shorter than the line's end is cut there.
    """
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    starts = np.arange(0.0, arc[-1], dash + gap)
    if len(starts) == 0:
        return []
    s = starts[:, None] + np.linspace(0.0, dash, int(math.ceil(dash / step)) + 1)[None, :]
    s = np.minimum(s, arc[-1])
    xy = np.stack([np.interp(s, arc, line[:, 0]), np.interp(s, arc, line[:, 1])], -1)  # [D, k, 2]
    return [piece for piece, length in zip(xy, s[:, -1] - s[:, 0], strict=True) if length > 0]


def fill_polygons(polygons: list[list[np.ndarray]], height: int, width: int) -> np.ndarray:
    """Exact pixel-centre rasterization of the union of ``polygons`` into a ``[height, width]`` bool mask.

    Each polygon is a list of rings ``[P, 2]`` (x = column axis, y = row axis, in pixels; pixel (r, c)
    spans [c, c + 1) x [r, r + 1), centre (c + 0.5, r + 0.5)); rings are closed implicitly. A pixel is
    inside a polygon when its centre is, by the even-odd rule over that polygon's rings (so holes are
    interior rings); the mask is the union over polygons. Scanline: every edge is intersected with the
    row centres it spans (half-open in y), crossings are paired per (polygon, row) in x order and the
    spans x_a <= c + 0.5 < x_b are summed into a difference array.
    """
    starts, ends, owner = [], [], []
    for k, rings in enumerate(polygons):
        for ring in rings:
            ring = np.asarray(ring, dtype=np.float64).reshape(-1, 2)
            if len(ring) >= 3:
                starts.append(ring)
                ends.append(np.roll(ring, -1, axis=0))
                owner.append(np.full(len(ring), k))
    if not starts:
        return np.zeros((height, width), dtype=bool)
    (x0, y0), (x1, y1) = np.concatenate(starts).T, np.concatenate(ends).T
    poly = np.concatenate(owner)
    first = np.clip(np.ceil(np.minimum(y0, y1) - 0.5), 0, height).astype(np.int64)  # rows r: y_lo <= r + 0.5
    stop = np.clip(np.ceil(np.maximum(y0, y1) - 0.5), 0, height).astype(np.int64)  # ... and r + 0.5 < y_hi
    count = stop - first
    edge = np.repeat(np.arange(len(count)), count)
    row = first[edge] + np.arange(len(edge)) - np.repeat(np.cumsum(count) - count, count)
    x = x0[edge] + (row + 0.5 - y0[edge]) * (x1[edge] - x0[edge]) / (y1[edge] - y0[edge])
    order = np.lexsort((x, row, poly[edge]))
    x, row, poly = x[order], row[order], poly[edge][order]
    group_start = np.r_[True, (row[1:] != row[:-1]) | (poly[1:] != poly[:-1])]
    rank = np.arange(len(x)) - np.maximum.accumulate(np.where(group_start, np.arange(len(x)), 0))
    a, b = np.nonzero(rank % 2 == 0)[0], np.nonzero(rank % 2 == 1)[0]  # each group has an even count
    return _span_mask(row[a], np.clip(np.ceil(x[a] - 0.5), 0, width).astype(np.int64), row[b],
                      np.clip(np.ceil(x[b] - 0.5), 0, width).astype(np.int64), height, width)


@numba.njit(cache=True, nogil=True)
def _span_mask(row_a, col_a, row_b, col_b, height, width):
    """``[height, width]`` bool: the pixels of the spans ``[col_a, col_b)`` on rows ``row_a`` / ``row_b`` (the
    overlap count of each pixel, from a difference array's running sum along each row, is positive)."""
    diff = np.zeros((height, width + 1), dtype=np.int64)
    for i in range(len(row_a)):
        diff[row_a[i], col_a[i]] += 1
    for i in range(len(row_b)):
        diff[row_b[i], col_b[i]] -= 1
    out = np.empty((height, width), dtype=np.bool_)
    for r in range(height):
        count = 0
        for c in range(width):
            count += diff[r, c]
            out[r, c] = count > 0
    return out


def line_polygons(lines: list[np.ndarray], width: float) -> list[list[np.ndarray]]:
    """Polylines ``[P, 2]`` painted ``width`` wide (flat ends, round joints) as polygons for ``fill_polygons``."""
    lines = [np.asarray(line, dtype=np.float64) for line in lines if len(line) >= 2]
    if not lines:
        return []
    owner = np.repeat(np.arange(len(lines)), [len(line) for line in lines])
    strings = shapely.linestrings(np.concatenate(lines), indices=owner)
    return _polygon_rings(shapely.buffer(strings, width / 2, cap_style="flat", join_style="round"))


def _polygon_rings(geoms) -> list[list[np.ndarray]]:
    """Polygon parts of shapely geometries as lists of rings ``[P, 2]`` (exterior first, then holes)."""
    parts = shapely.get_parts(np.asarray(geoms, dtype=object).ravel())
    parts = parts[shapely.get_type_id(parts) == shapely.GeometryType.POLYGON]
    rings, owner = shapely.get_rings(parts, return_index=True)
    coords, ring_index = shapely.get_coordinates(rings, return_index=True)
    out: list[list[np.ndarray]] = [[] for _ in parts]
    for k, ring in zip(owner, np.split(coords, np.cumsum(np.bincount(ring_index, minlength=len(rings)))[:-1]),
                       strict=True):
        out[k].append(ring)
    return out


def _scene_seed(scene_id: str) -> int:
    return zlib.crc32(scene_id.encode("utf-8"))


class SceneRenderer:
    """Renders front-view images and BEV rasters of one scene from arbitrary ego poses.

    Args:
        scene: the canonical scene; its map is rasterized once and its agents are drawn at the frame
            each render asks for.
        camera: the front camera (``CameraConfig``); ``far`` also sets the raster margin.
        bev: the BEV raster (``BEVConfig``).
        raster_resolution: metres per pixel of the global map raster (default 0.2). Smaller is
            sharper and costs memory quadratically (``raster_nbytes``).

    Agents: ``agent_pose`` (x, y, z, yaw) is the box centre. The centre height above the ego's ground
    is z minus the ego pose's z at that frame; where that is within ``GROUND_Z_EPS`` of 0 the source
    gave no height, and the box stands on the ground (centre height = height / 2).
    """

    def __init__(self, scene: Scene, camera: CameraConfig = CameraConfig(), bev: BEVConfig = BEVConfig(),
                 raster_resolution: float = 0.2):
        if not 0.0 < raster_resolution < math.inf:
            raise ValueError(f"raster_resolution must be a positive number of metres per pixel, "
                             f"got {raster_resolution!r}")
        self.scene, self.camera, self.bev_config = scene, camera, bev
        self.resolution = float(raster_resolution)
        rgb, semantic = self._build_rasters(scene)
        self._rgb = MipChain(build_mipmaps(rgb, MIP_LEVELS))  # [Hr / 2^l, Wr / 2^l, 4] uint8 per level
        self._semantic = MipChain(build_mipmaps(semantic, MIP_LEVELS))
        self._build_agents(scene)
        self._build_camera(camera)
        self._build_ground_taps()
        self._bev_pixels = self._bev_grid()  # [size^2, 2] ego x, y of the BEV pixel centres
        self._bev_level = torch.tensor(math.log2(bev.resolution / self.resolution), dtype=torch.float32)

    @property
    def raster_nbytes(self) -> int:
        """Bytes held by the colour and semantic rasters and their mip-maps."""
        return self._rgb.nbytes + self._semantic.nbytes

    # ------------------------------------------------------------------ construction
    def _build_rasters(self, scene: Scene) -> tuple[Tensor, Tensor]:
        """Colour ``[Hr, Wr, 4]`` (RGB, 0) and semantic (drivable, boundary, divider) ``[Hr, Wr, 3]`` uint8 rasters."""
        res = self.resolution
        path = scene.ego_xyyaw()[:, :2]
        margin = max(self.camera.far, self.bev_config.size * self.bev_config.resolution / math.sqrt(2)) + 5.0
        lo = np.floor((path.min(axis=0) - margin) / res) * res  # snapped: pixels sit on a global grid
        hi = path.max(axis=0) + margin
        self.origin = lo.astype(np.float64)  # global x, y of the raster's corner (pixel (0, 0)'s edge)
        width, height = (int(v) for v in np.ceil((hi - lo) / res))
        self.raster_hw = (height, width)

        def fill(polygons: list[list[np.ndarray]]) -> np.ndarray:  # global metres -> raster pixels
            return fill_polygons([[(ring - lo) / res for ring in rings] for rings in polygons], height, width)

        dividers = scene.map.get("divider", _EMPTY).lines()
        drv = fill(self._drivable_polygons(scene))
        curb = fill(line_polygons(scene.map.get("boundary", _EMPTY).lines(), BOUNDARY_WIDTH))
        divider = fill(line_polygons(dividers, DIVIDER_WIDTH))
        dash = fill(line_polygons([piece for line in dividers for piece in dash_pieces(line)], DIVIDER_WIDTH))
        xs = lo[0] + (np.arange(width) + 0.5) * res
        ys = lo[1] + (np.arange(height) + 0.5) * res
        seed = _scene_seed(scene.scene_id)
        tex = sum(w * value_noise(xs, ys, s, seed + k)
                  for k, (s, w) in enumerate(zip(NOISE_SPACING, NOISE_WEIGHTS, strict=True)))  # [Hr, Wr]
        rgb = np.zeros((height, width, 4), dtype=np.uint8)  # RGB + a zero pad byte: one 32-bit word a texel
        palette = np.array([[255 * c for c in colours] for colours in (OFFROAD, ASPHALT, CURB, PAINT)], np.float32)
        _colour_raster(tex, drv, curb, dash, palette, rgb)
        semantic = np.stack([drv, curb, divider], -1).astype(np.uint8) * np.uint8(255)
        return torch.from_numpy(rgb), torch.from_numpy(semantic)

    @staticmethod
    def _drivable_polygons(scene: Scene) -> list[list[np.ndarray]]:
        """Drivable area as polygons (lists of rings, global metres): each ``map["drivable"]`` ring filled
        (holes are not represented in that layer), else the lane centerlines buffered by ``LANE_HALF_WIDTH``."""
        rings = [ring for ring in scene.map.get("drivable", _EMPTY).lines() if len(ring) >= 3]
        if rings:
            return [[ring] for ring in rings]
        lanes = [line for line in scene.map.get("lane_centerline", _EMPTY).lines() if len(line) >= 2]
        return line_polygons(lanes, 2 * LANE_HALF_WIDTH)

    def _build_agents(self, scene: Scene) -> None:
        unknown = sorted(set(np.asarray(scene.agent_category).tolist()) - set(CATEGORIES))
        if unknown:
            raise ValueError(f"scene.agent_category: unknown categories {unknown}; expected {CATEGORIES}")
        pose = np.asarray(scene.agent_pose, dtype=np.float64).reshape(scene.num_agents, scene.num_frames, 4)
        size = np.asarray(scene.agent_size, dtype=np.float64).reshape(scene.num_agents, 3)
        height = pose[..., 2] - np.asarray(scene.ego_pose)[None, :, 2, 3]  # [A, T] centre above ego ground
        height = np.where(np.abs(height) < GROUND_Z_EPS, size[:, 2:3] / 2, height)
        valid = np.asarray(scene.agent_valid, dtype=bool) & np.isfinite(pose).all(-1)
        yaw = np.nan_to_num(pose[..., 3])
        self._agent_xy = torch.from_numpy(np.nan_to_num(pose[..., :2] - self.origin)).float()  # [A, T, 2]
        self._agent_z = torch.from_numpy(np.nan_to_num(height)).float()  # [A, T]
        self._agent_heading = torch.from_numpy(np.stack([np.cos(yaw), np.sin(yaw)], -1)).float()  # [A, T, 2]
        self._agent_valid = torch.from_numpy(valid)  # [A, T]
        self._agent_half = torch.from_numpy(size / 2).float()  # [A, 3]
        category = np.asarray(scene.agent_category).tolist()
        self._agent_color = torch.tensor([CATEGORY_COLORS[c] for c in category], dtype=torch.float32).reshape(-1, 3)
        group = {c: k for k, name in enumerate(BEV_CHANNELS[3:]) for c in AGENT_GROUPS[name]}
        self._agent_group = torch.tensor([group[c] for c in category], dtype=torch.long)  # [A]

    def _build_camera(self, camera: CameraConfig) -> None:
        """Per-pixel constants of ``front``: rays, sky, ground hits and their mip levels (``camera_constants``,
        computed once per camera and raster resolution and shared, read-only, by every renderer)."""
        vars(self).update(camera_constants(camera, self.resolution))

    def _build_ground_taps(self) -> None:
        """Per-pixel constants of the fused ground sample of ``front_views``.

        The ground pixels fill the flat pixel range [``_span[0]``, ``_span[1]``) but for a few holes (pixels
        beyond ``far``, ``_span_holes``, drawn as sky). Each pixel of the range has one bilinear "slot" at its
        lower mip level, and the pixels before ``_span_blend`` (all that blend two levels lie there) a second
        slot at the upper level; each slot has its ego-frame ground point, scale, clamp bounds, row stride,
        buffer offset and tap offsets, so a frame's ground is one rigid transform and one gather.
        """
        chain, camera, hw = self._rgb, self.camera, self._rays.shape[0]
        pixels = self._ground_pixels
        lo, hi = int(pixels.min()) if len(pixels) else 0, int(pixels.max()) + 1 if len(pixels) else 0
        top = len(chain.shapes) - 1
        level = torch.zeros(hw)
        level[pixels] = self._ground_level.clamp(0, top)
        local = torch.zeros(hw, 2)
        local[pixels] = self._ground_local
        fog = torch.ones(hw)
        fog[pixels] = ((self._ground_range - FOG_START * camera.far) / ((1 - FOG_START) * camera.far)).clamp(0, 1)
        is_ground = torch.zeros(hw, dtype=torch.bool)
        is_ground[pixels] = True
        blended = (level[lo:hi] > 0).nonzero()
        mid = lo + int(blended.max()) + 1 if len(blended) else lo
        self._span, self._span_blend = (lo, hi), mid
        self._span_holes = (~is_ground[lo:hi]).nonzero().squeeze(1) + lo  # [holes] sky pixels inside the span
        self._span_fog = fog[lo:hi]  # [R] fixed fog of each ground pixel (its range is fixed)
        level = level[lo:hi]
        low = level.floor().clamp(max=max(top - 1, 0))
        self._span_weight = (level - low)[: mid - lo]  # [Rb] weight of the upper level
        lv = torch.cat([low, (low[: mid - lo] + 1).clamp(max=top)]).long()  # [S] slot levels, S = R + Rb
        self._slot_local = torch.cat([local[lo:hi], local[lo:mid]]).T.contiguous()  # [2, S] ego x, y
        self._slot_scale = torch.exp2(-lv.float())  # exact powers of two
        w, h = chain._width[lv], chain._height[lv]
        self._slot_max = torch.stack([w - 1, h - 1]).float()[:, None]  # [2, 1, S] clamp of (x, y)
        self._slot_max0 = torch.stack([(w - 2).clamp(min=0), (h - 2).clamp(min=0)]).float()[:, None]
        self._slot_stride = w.int()
        self._slot_offset = chain._offset[lv].int()
        dx, dy = (w - 1).clamp(max=1), (h - 1).clamp(max=1) * w
        self._slot_taps = torch.stack([torch.zeros_like(dx), dx, dy, dx + dy]).int()[:, None]  # [4, 1, S]
        self._sky_planes = self._sky.T.contiguous()  # [3, HW]

    def _bev_grid(self) -> Tensor:
        """Ego x, y ``[size^2, 2]`` of the BEV pixel centres, row-major."""
        size, res = self.bev_config.size, self.bev_config.resolution
        offset = (size / 2 - (torch.arange(size, dtype=torch.float64) + 0.5)) * res
        x, y = torch.meshgrid(offset, offset, indexing="ij")
        return torch.stack([x, y], -1).reshape(-1, 2).float()

    # ------------------------------------------------------------------ per-call helpers
    def _check_inputs(self, ego_xyyaw: Tensor, frame: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Validated poses as raster-relative x, y ``[N, 2]``, heading (cos, sin) ``[N, 2]``, ``frame [N]``."""
        ego = torch.as_tensor(ego_xyyaw).detach()
        frame = torch.as_tensor(frame).detach()
        if ego.ndim != 2 or ego.shape[-1] != 3:
            raise ValueError(f"ego_xyyaw must have shape [N, 3] (global x, y, yaw), got {list(ego.shape)}")
        if not torch.isfinite(ego.double()).all():
            raise ValueError("ego_xyyaw contains NaN or inf")
        if frame.shape != (ego.shape[0],) or frame.is_floating_point() or frame.dtype == torch.bool:
            raise ValueError(f"frame must be an integer tensor of shape [{ego.shape[0]}] (one scene frame per "
                             f"pose), got {frame.dtype} {list(frame.shape)}")
        T = self.scene.num_frames
        if frame.numel() and (frame.min() < 0 or frame.max() >= T):
            raise ValueError(f"frame values must lie in [0, {T}) (the scene's frames), got "
                             f"[{int(frame.min())}, {int(frame.max())}]")
        ego = ego.double().to(self.device)
        xy = (ego[:, :2] - torch.from_numpy(self.origin).to(self.device)).float()
        heading = torch.stack([torch.cos(ego[:, 2]), torch.sin(ego[:, 2])], -1).float()
        return xy, heading, frame.long().to(self.device)

    def _agents_in_ego(self, xy: Tensor, heading: Tensor, frame: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Agents at each pose's frame in its ego frame: centre [N, A, 3], heading (cos, sin) [N, A, 2], valid."""
        cos, sin = heading[:, None, 0], heading[:, None, 1]  # [N, 1]
        delta = self._agent_xy[:, frame].transpose(0, 1) - xy[:, None]  # [N, A, 2]
        x = cos * delta[..., 0] + sin * delta[..., 1]
        y = -sin * delta[..., 0] + cos * delta[..., 1]
        z = self._agent_z[:, frame].transpose(0, 1)
        g = self._agent_heading[:, frame].transpose(0, 1)  # [N, A, 2] global heading
        rel = torch.stack([g[..., 0] * cos + g[..., 1] * sin, g[..., 1] * cos - g[..., 0] * sin], -1)
        return torch.stack([x, y, z], -1), rel, self._agent_valid[:, frame].transpose(0, 1)

    def _to_raster(self, xy: Tensor, heading: Tensor, local: Tensor) -> Tensor:
        """Level-0 raster pixel coordinates ``[N, P, 2]`` of ego-frame points ``local [P, 2]`` per pose."""
        cos, sin = heading[:, :1], heading[:, 1:]
        gx = xy[:, :1] + cos * local[:, 0] - sin * local[:, 1]  # [N, P] global, raster-relative
        gy = xy[:, 1:] + sin * local[:, 0] + cos * local[:, 1]
        return torch.stack([gx, gy], -1) / self.resolution

    # ------------------------------------------------------------------ rendering
    @torch.no_grad()
    def front(self, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
        """Front-view images ``[N, 3, H, W]`` float32 RGB in [0, 1] (Sec. 4.2 front-view sequences I).

        ``ego_xyyaw [N, 3]`` global x, y (m), yaw (rad) of the ego pose of each image; ``frame [N]`` long,
        the scene frame whose agents are drawn. The ego stands on the ground plane z = 0. Same as
        ``front_views([self], zeros(N), ego_xyyaw, frame)``.
        """
        ego = torch.as_tensor(ego_xyyaw)
        return front_views([self], torch.zeros(len(ego), dtype=torch.long, device=ego.device), ego, frame)

    def to(self, device: torch.device | str) -> SceneRenderer:
        """Move every tensor ``front`` and ``bev`` read to ``device``, in place; returns self."""
        for name, value in vars(self).items():
            if isinstance(value, Tensor):
                setattr(self, name, value.to(device))
        self._rgb.to(device)
        self._semantic.to(device)
        return self

    @property
    def device(self) -> torch.device:
        return self._rays.device

    @property
    def _rgb_words(self) -> Tensor:
        """The colour mip chain as one int32 word per texel ``[sum_l Hl Wl]`` (a view: bytes R, G, B, 0)."""
        return self._rgb.flat.view(torch.int32).view(-1)

    def _ground_colours(self, xy: Tensor, heading: Tensor, out: Tensor) -> None:
        """Write the fogged colours of the pixel span [``_span[0]``, ``_span[1]``) for N poses into ``out [N, 3, R]``
        (holes: anything), in chunks of ``_CHUNK_FRAMES`` poses per thread (the working set stays in cache).

        The trilinear mip sample of ``MipChain.sample``, fused: one rigid transform of the fixed ground points of
        every slot (``_build_ground_taps``), one gather of four 32-bit texels per slot, bilinear weights, the
        blend of the two levels, and the pixel's fixed fog, each blend one ``lerp``.
        """
        (lo, hi), rb = self._span, self._span_blend - self._span[0]
        lx, ly = self._slot_local[0], self._slot_local[1]  # [S]
        step = _CHUNK_FRAMES * torch.get_num_threads()
        for start in range(0, len(xy), step):
            part = slice(start, start + step)
            cos, sin, x, y = heading[part, :1], heading[part, 1:], xy[part, :1], xy[part, 1:]  # [n, 1]
            gx = (x + cos * lx - sin * ly) / self.resolution  # [n, S] level-0 raster pixels
            gy = (y + sin * lx + cos * ly) / self.resolution
            p = (torch.stack([gx, gy]) * self._slot_scale - 0.5).clamp_(min=0)
            p = torch.minimum(p, self._slot_max, out=p)  # [2, n, S]
            p0 = torch.minimum(p.floor(), self._slot_max0)
            f = p - p0  # [2, n, S] bilinear weights of x and y
            p0 = p0.int()
            base = p0[1] * self._slot_stride + p0[0] + self._slot_offset  # [n, S] first tap
            words = torch.index_select(self._rgb_words, 0, (base + self._slot_taps).reshape(-1))  # [4 n S]
            v = torch.empty(3, words.numel(), device=words.device)  # channel planes: a 2-D transpose is fast
            v.copy_(words.view(torch.uint8).view(-1, 4).T[:3])
            v = v.view(3, 4, *base.shape)  # [3, tap, n, S]
            both = torch.lerp(torch.lerp(v[:, 0], v[:, 1], f[0]), torch.lerp(v[:, 2], v[:, 3], f[0]), f[1])
            colour = torch.cat([torch.lerp(both[..., :rb], both[..., hi - lo:], self._span_weight),
                                both[..., rb: hi - lo]], -1).div_(255)  # [3, n, R]
            colour = torch.lerp(colour, self._sky_planes[:, None, lo:hi], self._span_fog).clamp_(0, 1)
            out[part] = colour.permute(1, 0, 2)

    def _box_pairs(self, xy: Tensor, heading: Tensor, frame: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The (frame, agent) pairs of N poses that can be seen: ``frame index [Q]``, ``table [Q, 8]`` (cos, sin
        of the box yaw in the ego frame; the optical centre in box axes; half extents; the box centre in the ego
        frame) and the colour of each
        face ``[Q, 6, 3]`` (category colour, half-Lambert shade of ``LIGHT_DIR``; before fog)."""
        centre, rel, valid = self._agents_in_ego(xy, heading, frame)
        radius = self._agent_half.norm(dim=-1)  # [A] bounding sphere
        keep = valid & ((centre - self._camera_origin).norm(dim=-1) < self.camera.far + radius)  # beyond: sky
        pair_frame, pair_agent = keep.nonzero(as_tuple=True)  # [Q] frame-major, agent-ordered
        c, hd, half = centre[pair_frame, pair_agent], rel[pair_frame, pair_agent], self._agent_half[pair_agent]
        cos, sin = hd[:, 0], hd[:, 1]
        o = self._camera_origin - c
        o = torch.stack([cos * o[:, 0] + sin * o[:, 1], -sin * o[:, 0] + cos * o[:, 1], o[:, 2]], -1)
        light = torch.tensor(LIGHT_DIR, dtype=torch.float64)
        light = (light / light.norm()).float().tolist()
        g = self._agent_heading[pair_agent, frame[pair_frame]]  # [Q, 2] global heading of the box
        lx = g[:, 0] * light[0] + g[:, 1] * light[1]  # light in box axes
        ly = g[:, 0] * light[1] - g[:, 1] * light[0]
        n_dot_l = torch.stack([-lx, lx, -ly, ly, torch.full_like(lx, -light[2]), torch.full_like(lx, light[2])], -1)
        shade = AMBIENT + (1 - AMBIENT) * (1 + n_dot_l) / 2  # [Q, 6]
        table = torch.cat([hd, o, half, c], -1)  # [Q, 11]
        return pair_frame, table, self._agent_color[pair_agent, None] * shade[..., None]


    @torch.no_grad()
    def bev(self, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
        """Ego-centred BEV rasters ``[N, 6, size, size]`` float32 in [0, 1], channels ``BEV_CHANNELS``.

        ``ego_xyyaw [N, 3]`` global x, y (m), yaw (rad); ``frame [N]`` long, the scene frame whose agents
        are drawn. Layout: ``BEVConfig``. Map channels are area coverages over the BEV pixel (sampled
        from the mip level of the BEV resolution); agents are drawn where a pixel centre lies in the
        box, boxes thinner than sqrt(2) pixels widened to sqrt(2) pixels so every agent covers at least
        one pixel.
        """
        xy, heading, frame = self._check_inputs(ego_xyyaw, frame)
        size, n = self.bev_config.size, len(frame)
        pix = self._to_raster(xy, heading, self._bev_pixels)
        maps = self._semantic.sample(pix, self._bev_level) / 255  # [N, size^2, 3]
        agents = torch.zeros(n, size * size, 3)
        if self.scene.num_agents:
            self._draw_bev_agents(agents, xy, heading, frame)
        return torch.cat([maps, agents], -1).clamp(0, 1).transpose(1, 2).reshape(n, 6, size, size).contiguous()

    def _draw_bev_agents(self, out: Tensor, xy: Tensor, heading: Tensor, frame: Tensor) -> None:
        """Set ``out [N, size^2, 3]`` to 1 at pixel centres inside an agent box of that group, in place."""
        res = self.bev_config.resolution
        centre, rel, valid = self._agents_in_ego(xy, heading, frame)
        radius = self._agent_half[:, :2].norm(dim=-1)
        keep = valid & (centre[..., :2].norm(dim=-1) < self.bev_config.size * res / math.sqrt(2) + radius + res)
        pair_frame, pair_agent = keep.nonzero(as_tuple=True)  # [Q]
        if len(pair_frame) == 0:
            return
        c = centre[pair_frame, pair_agent, None, :2]  # [Q, 1, 2]
        cos, sin = rel[pair_frame, pair_agent, None, 0], rel[pair_frame, pair_agent, None, 1]  # [Q, 1]
        half = self._agent_half[pair_agent, None, :2].clamp(min=res / math.sqrt(2))  # [Q, 1, 2]
        p = self._bev_pixels
        chunk = max(1, _CHUNK_TRIPLES // p.shape[0])
        for lo in range(0, len(pair_frame), chunk):
            sl = slice(lo, lo + chunk)
            dx, dy = p[:, 0] - c[sl, :, 0], p[:, 1] - c[sl, :, 1]  # [q, size^2]
            inside = (((cos[sl] * dx + sin[sl] * dy).abs() <= half[sl, :, 0])
                      & ((cos[sl] * dy - sin[sl] * dx).abs() <= half[sl, :, 1]))
            q, pixel = inside.nonzero(as_tuple=True)
            out[pair_frame[sl][q], pixel, self._agent_group[pair_agent[sl][q]]] = 1.0


def _ground_hits(uv: Tensor, camera: CameraConfig) -> tuple[Tensor, Tensor]:
    """Ego x, y ``[..., 2]`` and range ``[...]`` (m) where the rays through pixel coordinates ``uv [..., 2]``
    meet the ground z = 0; inf for rays at or above the horizon. float64."""
    f = camera.focal
    cam = torch.stack([(uv[..., 0] - camera.width / 2) / f, (uv[..., 1] - camera.height / 2) / f,
                       torch.ones_like(uv[..., 0])], -1)
    rays = cam @ camera_from_ego(camera)
    rays = rays / rays.norm(dim=-1, keepdim=True)
    down = rays[..., 2] < -1e-9
    t = torch.where(down, camera.mount_z / -rays[..., 2].clamp(max=-1e-9), torch.full_like(rays[..., 2], math.inf))
    hit = torch.tensor([camera.mount_x, 0.0]) + t.unsqueeze(-1) * rays[..., :2]
    return hit, t


_CAMERA_CONSTANTS: OrderedDict[tuple, dict[str, Tensor | int]] = OrderedDict()  # camera_constants, newest last


def camera_constants(camera: CameraConfig, resolution: float) -> dict[str, Tensor | int]:
    """The scene-independent per-pixel constants of ``SceneRenderer.front`` for ``camera`` at raster
    ``resolution`` (m/px), as ``SceneRenderer`` attributes: rays, sky, ground pixels with their ego-frame ground
    points, ranges and mip levels, the box range limit. Kept for the last 8 (camera, resolution) pairs, so a
    renderer of a new scene does not recompute them; the tensors are shared and never written after this."""
    key = (*astuple(camera), float(resolution))
    if key in _CAMERA_CONSTANTS:
        _CAMERA_CONSTANTS.move_to_end(key)
        return _CAMERA_CONSTANTS[key]
    rays = pixel_rays(camera).reshape(-1, 3)  # [HW, 3] float64, ego frame
    up = (rays[:, 2:] / SKY_ZENITH_SIN).clamp(0, 1).float()  # sky colour: a function of ray elevation
    horizon, zenith = torch.tensor(SKY_HORIZON), torch.tensor(SKY_ZENITH)
    v, u = torch.meshgrid(torch.arange(camera.height, dtype=torch.float64) + 0.5,
                          torch.arange(camera.width, dtype=torch.float64) + 0.5, indexing="ij")
    uv = torch.stack([u, v], -1).reshape(-1, 2)
    hit, t = _ground_hits(uv, camera)
    ground = ((t <= camera.far) & torch.isfinite(t)).nonzero().squeeze(-1)  # [P]
    half = torch.tensor([[0.5, 0.0], [0.0, 0.5]], dtype=torch.float64)
    uvg = uv[ground]
    du = (_ground_hits(uvg + half[0], camera)[0] - _ground_hits(uvg - half[0], camera)[0]).norm(dim=-1)
    dv = (_ground_hits(uvg + half[1], camera)[0] - _ground_hits(uvg - half[1], camera)[0]).norm(dim=-1)
    footprint = (du * dv).sqrt().nan_to_num(math.inf, math.inf)  # m; inf where a neighbour is sky
    level = torch.log2(footprint / resolution).clamp(0, MIP_LEVELS - 1).float()  # [P]
    order = torch.argsort(level, stable=True)  # level-0 pixels first: they need one bilinear sample
    ground, ground_range = ground[order], t[ground].float()[order]
    box_limit = torch.full((len(rays),), float(camera.far))  # [HW] a box hit counts nearer than this (m)
    box_limit[ground] = ground_range.clamp(max=camera.far)
    constants = {"_rays": rays.float(), "_camera_origin": torch.tensor([camera.mount_x, 0.0, camera.mount_z]),
                 "_sky": horizon + up * (zenith - horizon),  # [HW, 3]
                 "_ground_pixels": ground, "_ground_local": hit[ground].float(),  # [P, 2] ego x, y of the ground
                 "_ground_range": ground_range, "_ground_level": level[order],  # [P] m, [P]
                 "_ground_sharp": int((level == 0).sum()),  # the first ones sample level 0 alone
                 "_box_limit": box_limit}
    _CAMERA_CONSTANTS[key] = constants
    while len(_CAMERA_CONSTANTS) > 8:
        _CAMERA_CONSTANTS.popitem(last=False)
    return constants


_CORNER_SIGNS = torch.tensor([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=torch.float32)
_BOX_EDGES = torch.tensor([[i, i | bit] for i in range(8) for bit in (1, 2, 4) if not i & bit])  # [12, 2] corners


def _box_rectangles(centres: Tensor, heading: Tensor, half: Tensor,
                    camera: CameraConfig) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Image rectangles that may see boxes (ego frame, ``[Q, 3]`` centres, ``[Q, 2]`` heading, ``[Q, 3]``
    half extents): first row, first column, row count and column count ``[Q]`` long.

    The rectangle holds the pixels whose centres lie within one pixel of the bounding box of the box's
    part in front of the plane ``depth = NEAR_CLIP`` (its projection is the hull of the corners in front
    and of the edges' crossings of that plane). The part nearer than ``NEAR_CLIP`` is visible only if
    the box comes within ``NEAR_CLIP * |(1, W / 2f, H / 2f)|`` of the optical centre (a frustum point at
    depth d lies within d times that norm), and such boxes get the whole image.
    """
    dev = centres.device
    edges = _BOX_EDGES.to(dev)
    off = _CORNER_SIGNS.to(dev) * half[:, None]  # [Q, 8, 3] box axes
    cos, sin = heading[:, None, 0], heading[:, None, 1]
    corners = centres[:, None] + torch.stack([cos * off[..., 0] - sin * off[..., 1],
                                              sin * off[..., 0] + cos * off[..., 1], off[..., 2]], -1)
    depth = project_points(corners, camera)[1]  # [Q, 8]
    a, b = corners[:, edges[:, 0]], corners[:, edges[:, 1]]  # [Q, 12, 3] edge ends
    da, db = depth[:, edges[:, 0]], depth[:, edges[:, 1]]
    crosses = (da - NEAR_CLIP) * (db - NEAR_CLIP) < 0
    s = ((NEAR_CLIP - da) / torch.where(crosses, db - da, torch.ones_like(da))).unsqueeze(-1)
    points = torch.cat([corners, a + s * (b - a)], 1)  # [Q, 20, 3]
    use = torch.cat([depth >= NEAR_CLIP, crosses], 1)  # [Q, 20]
    uv = project_points(torch.where(use.unsqueeze(-1), points, centres.new_tensor([1e6, 0.0, 0.0])), camera)[0]
    lo = torch.where(use.unsqueeze(-1), uv, math.inf).amin(1)  # [Q, 2] (u, v); inf: nothing in front
    hi = torch.where(use.unsqueeze(-1), uv, -math.inf).amax(1)
    rel = torch.tensor([camera.mount_x, 0.0, camera.mount_z], device=dev) - centres  # optical centre, box axes
    local = torch.stack([cos[:, 0] * rel[:, 0] + sin[:, 0] * rel[:, 1], -sin[:, 0] * rel[:, 0] + cos[:, 0] * rel[:, 1],
                         rel[:, 2]], -1)
    gap = (local.abs() - half).clamp(min=0).norm(dim=-1, keepdim=True)  # [Q, 1] distance to the box
    reach = NEAR_CLIP * math.sqrt(1 + (camera.width / (2 * camera.focal)) ** 2
                                  + (camera.height / (2 * camera.focal)) ** 2)
    lo, hi = torch.where(gap < reach, -math.inf, lo), torch.where(gap < reach, math.inf, hi)
    size = torch.tensor([camera.width, camera.height], device=dev)
    # pixel i (centre i + 0.5) is in when lo - 1 <= i + 0.5 <= hi + 1
    first = torch.minimum((lo - 1.5).clamp(-1, 1 << 20).ceil().long().clamp(min=0), size)
    stop = torch.minimum((hi + 0.5).clamp(-1, 1 << 20).floor().long() + 1, size)
    count = (stop - first).clamp(min=0)
    return first[:, 1], first[:, 0], count[:, 1], count[:, 0]


@torch.no_grad()
def front_views(renderers: Sequence[SceneRenderer], scene_index: Tensor, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
    """Front-view images ``[N, 3, H, W]`` float32 of N poses in several scenes at once (Sec. 4.2 sequences I).

    ``renderers`` share one ``CameraConfig`` and device; ``scene_index [N]`` long picks each image's renderer,
    ``ego_xyyaw [N, 3]`` and ``frame [N]`` are as in ``SceneRenderer.front``. The ground is flat, so each ground
    pixel has a fixed ego-frame ground point, footprint and mip level: the ground of every image of a scene is
    one rigid transform of those points and one gather (``SceneRenderer._ground_colours``). The boxes of all
    images of all scenes are then ray-cast in one pass over the pixels of their projected rectangles
    (``_draw_boxes``). The arithmetic is the reference renderer's (``roxdrive.render_reference``), so the images
    agree with it to float32 rounding.
    """
    first = renderers[0]
    cam, device = first.camera, first.device
    for r in renderers[1:]:
        if r.camera != cam or r.device != device:
            raise ValueError(f"front_views: every renderer needs the same camera and device; {r.scene.scene_id} has "
                             f"{r.camera} on {r.device}, {first.scene.scene_id} has {cam} on {device}")
    scene_index = torch.as_tensor(scene_index, device=device).long()
    ego, frame = torch.as_tensor(ego_xyyaw, device=device), torch.as_tensor(frame, device=device)
    n, hw = len(scene_index), cam.height * cam.width
    if scene_index.shape != (ego.shape[0],) or (n and not 0 <= int(scene_index.min()) <= int(scene_index.max())
                                                    < len(renderers)):
        raise ValueError(f"scene_index must have shape [{ego.shape[0]}] with values in [0, {len(renderers)}), "
                         f"got {list(scene_index.shape)}")
    (lo, hi), holes = first._span, first._span_holes
    out = torch.empty(n, 3, hw, device=device)
    out[..., :lo], out[..., hi:] = first._sky_planes[:, :lo], first._sky_planes[:, hi:]
    ground = out[..., lo:hi]  # [N, 3, R] view
    pairs = []
    for b in torch.unique(scene_index).tolist():
        idx = (scene_index == b).nonzero().squeeze(1)
        r = renderers[b]
        xy, heading, f = r._check_inputs(ego[idx], frame[idx])
        if len(idx) == n:
            r._ground_colours(xy, heading, ground)
        else:
            part = torch.empty(len(idx), *ground.shape[1:], device=device)
            r._ground_colours(xy, heading, part)
            ground[idx] = part
        if r.scene.num_agents:
            pair_frame, table, colour = r._box_pairs(xy, heading, f)
            pairs.append((idx[pair_frame], table, colour))
    out[..., holes] = first._sky_planes[:, holes]
    if pairs:
        _draw_boxes(first, out, *(torch.cat(x) for x in zip(*pairs, strict=True)))
    return out.view(n, 3, cam.height, cam.width)


def _draw_boxes(r: SceneRenderer, out: Tensor, pair_frame: Tensor, table: Tensor, face_colour: Tensor) -> None:
    """Overwrite ``out [N, 3, HW]``, in place, with the fogged colour of the nearest box hit wherever one is nearer
    than the ground and ``far`` (``_box_limit``), for the pairs ``SceneRenderer._box_pairs`` returns.

    The pixels of each pair's rectangle (``_box_rectangles``) are ray-cast by the slab method of
    ``ray_box_intersection`` (rays rotated into box axes; entry = the largest near-plane distance, a hit when it
    is positive and below the smallest far-plane distance), and each pixel keeps its nearest hit, ties broken by
    the lower pair (agent) index, whatever the batch: on CPU by one compiled loop (``_box_hits_cpu``), elsewhere
    by batched tensor ops (``_box_hits_tensor``); both give the same hits.
    """
    cam, hw, device = r.camera, r.camera.height * r.camera.width, out.device
    if len(pair_frame) == 0:
        return
    r0, c0, n_rows, n_cols = _box_rectangles(table[:, 8:11], table[:, :2], table[:, 5:8], cam)  # [Q]
    hits = _box_hits_cpu if device.type == "cpu" else _box_hits_tensor
    pixel, t, slot = hits(r, out.shape[0], pair_frame, table[:, :8].float(), r0, c0, n_rows, n_cols)
    colour = torch.index_select(face_colour.reshape(-1, 3), 0, slot)
    fog = ((t - FOG_START * cam.far) / ((1 - FOG_START) * cam.far)).clamp(0, 1).unsqueeze(-1)
    colour = torch.lerp(colour, torch.index_select(r._sky, 0, pixel % hw), fog)
    flat = (pixel + 2 * hw * (pixel // hw))[:, None] + torch.arange(3, device=device) * hw  # [H, 3] in out
    out.view(-1).index_copy_(0, flat.reshape(-1), colour.clamp_(0, 1).reshape(-1))


def _box_hits_tensor(r: SceneRenderer, n: int, pair_frame: Tensor, box: Tensor, r0: Tensor, c0: Tensor,
                     n_rows: Tensor, n_cols: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The nearest box hit of every box pixel: flat (image, pixel) index ``[H]``, range ``[H]`` (m) and face slot
    (pair * 6 + face) ``[H]``, by batched tensor ops over (pair, pixel) triples in chunks of about
    ``_CHUNK_BOX_TRIPLES`` per thread. ``best[n HW + p]`` packs (range bits, pair, face), so one amin picks the
    nearest hit and breaks ties by the lower pair. ``box [Q, 8]``: cos, sin of the box yaw in the ego frame, the
    optical centre in box axes, the half extents (``SceneRenderer._box_pairs``)."""
    cam, hw, device = r.camera, r.camera.height * r.camera.width, box.device
    area = n_rows * n_cols
    first = torch.cumsum(area, 0) - area  # [Q] first triple of each pair
    ints = torch.stack([first, r0 * cam.width + c0, cam.width - n_cols, pair_frame * hw], -1)  # [Q, 4]
    floats = torch.cat([box, 1 / n_cols.clamp(min=1).float()[:, None]], -1)  # [Q, 9]
    pixels = torch.cat([r._rays, r._box_limit[:, None]], -1)  # [HW, 4] ray, range limit
    tiny = torch.finfo(torch.float32).tiny ** 0.5
    best = torch.full((n * hw,), _NO_HIT, dtype=torch.int64, device=device)
    chunk = torch.div(first, _CHUNK_BOX_TRIPLES * torch.get_num_threads(), rounding_mode="floor")
    bounds = torch.unique_consecutive(chunk, return_counts=True)[1].cumsum(0).tolist()
    for lo, hi in zip([0, *bounds[:-1]], bounds, strict=True):
        q = torch.repeat_interleave(area[lo:hi]) + lo  # [M] pair of each triple
        pi, pf = torch.index_select(ints, 0, q), torch.index_select(floats, 0, q)  # [M, 4], [M, 9]
        k = torch.arange(int(first[lo]), int(first[lo]) + len(q), device=device) - pi[:, 0]  # triple in its pair
        row = ((k + 0.5) * pf[:, 8]).long()  # k // n_cols (exact: k < 2^24)
        p = pi[:, 1] + k + row * pi[:, 2]  # [M] pixel
        ray = torch.index_select(pixels, 0, p)  # [M, 4]
        cos, sin, rx, ry = pf[:, 0], pf[:, 1], ray[:, 0], ray[:, 1]
        enter, leave, face = None, None, None
        for axis, d in enumerate((cos * rx + sin * ry, cos * ry - sin * rx, ray[:, 2])):
            d = torch.where(d.abs() < tiny, tiny, d)  # parallel rays: planes at +-huge t
            inv, o, half = 1 / d, pf[:, 2 + axis], pf[:, 5 + axis]
            signed = torch.copysign(half, d)  # the plane entered is at -signed
            near, far = -(signed + o) * inv, (signed - o) * inv
            axis_face = 2 * axis + (d < 0).long()
            if enter is None:
                enter, leave, face = near, far, axis_face
            else:
                face = torch.where(near > enter, axis_face, face)
                enter, leave = torch.maximum(enter, near), torch.minimum(leave, far)
        seen = (enter <= leave) & (enter > 0) & (enter < ray[:, 3])
        key = (enter.view(torch.int32).long() << 32) | (q << 3) | face
        best.scatter_reduce_(0, pi[:, 3] + p, torch.where(seen, key, _NO_HIT), reduce="amin")
    pixel = (best != _NO_HIT).nonzero().squeeze(1)  # [H] flat (image, pixel) of every box pixel
    key = torch.index_select(best, 0, pixel)
    t = (key >> 32).to(torch.int32).view(torch.float32)
    return pixel, t, ((key >> 3) & ((1 << 29) - 1)) * 6 + (key & 7)


def _box_hits_cpu(r: SceneRenderer, n: int, pair_frame: Tensor, box: Tensor, r0: Tensor, c0: Tensor,
                  n_rows: Tensor, n_cols: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``_box_hits_tensor`` on CPU by ``_box_hits_kernel``: one pass over each pair's rectangle, no triples; the
    images are split among the intra-op threads (``in_threads``), each writing its own part of the output."""
    c = lambda x, dtype: np.ascontiguousarray(x.numpy(), dtype=dtype)  # noqa: E731
    order = torch.argsort(pair_frame, stable=True)
    first = c(torch.searchsorted(pair_frame[order], torch.arange(n + 1)), np.int64)  # [n + 1] pairs of each image
    room = np.zeros(len(order) + 1, dtype=np.int64)  # hits of pairs order[:j] fit in room[j] (their total area)
    np.cumsum(c((n_rows * n_cols)[order], np.int64), out=room[1:])
    pixel, t, key = (np.empty(int(room[-1]), dtype=dtype) for dtype in (np.int64, np.float32, np.int64))
    args = (first, room, c(order, np.int64), c(r0, np.int64), c(c0, np.int64),
            c(n_rows, np.int64), c(n_cols, np.int64), c(box, np.float32), c(r._rays, np.float32),
            c(r._box_limit, np.float32), r.camera.width, pixel, t, key)
    parts: dict[int, slice] = {}

    def work(a: int, b: int) -> None:
        parts[a] = slice(int(room[first[a]]), int(room[first[a]]) + _box_hits_kernel(a, b, *args))

    in_threads(n, work)
    keep = [parts[a] for a in sorted(parts)]
    pixel, t, key = (np.concatenate([x[part] for part in keep]) for x in (pixel, t, key))
    return torch.from_numpy(pixel), torch.from_numpy(t), torch.from_numpy((key >> 3) * 6 + (key & 7))


@numba.njit(cache=True, nogil=True)
def _box_hits_kernel(start, stop, first, room, order, r0, c0, n_rows, n_cols, box, rays, limit, width, out_pixel,
                     out_t, out_key):
    """Images ``start:stop``: for each of their pairs ``order[first[i]:first[i + 1]]`` (a box in image i) and each
    pixel of its rectangle, the slab test of ``_box_hits_tensor`` in float32, the same operations in the same
    order; each pixel keeps the smallest (range, key), key = pair * 8 + face. Writes the hits in flat (image,
    pixel) order from ``room[first[start]]`` on and returns their count."""
    tiny = np.float32(np.finfo(np.float32).tiny ** 0.5)
    one, zero, inf = np.float32(1.0), np.float32(0.0), np.float32(np.inf)
    hw = rays.shape[0]
    best_t, best_key = np.full(hw, inf, dtype=np.float32), np.zeros(hw, dtype=np.int64)
    m = m0 = room[first[start]]
    for image in range(start, stop):
        if first[image] == first[image + 1]:
            continue
        row_lo, row_hi = hw, -1
        for j in range(first[image], first[image + 1]):
            q = order[j]
            if n_rows[q] > 0 and n_cols[q] > 0:
                row_lo, row_hi = min(row_lo, r0[q]), max(row_hi, r0[q] + n_rows[q])
            cos, sin = box[q, 0], box[q, 1]
            for row in range(r0[q], r0[q] + n_rows[q]):
                for p in range(row * width + c0[q], row * width + c0[q] + n_cols[q]):
                    rx, ry, rz = rays[p, 0], rays[p, 1], rays[p, 2]
                    enter, leave, face = zero, zero, 0
                    for axis in range(3):
                        d = cos * rx + sin * ry if axis == 0 else (cos * ry - sin * rx if axis == 1 else rz)
                        if abs(d) < tiny:
                            d = tiny
                        inv = one / d
                        o, half = box[q, 2 + axis], box[q, 5 + axis]
                        signed = half if d >= zero else -half
                        near, far = -(signed + o) * inv, (signed - o) * inv
                        axis_face = 2 * axis + (1 if d < zero else 0)
                        if axis == 0:
                            enter, leave, face = near, far, axis_face
                        else:
                            if near > enter:
                                face = axis_face
                            enter, leave = max(enter, near), min(leave, far)
                    if enter <= leave and enter > zero and enter < limit[p]:
                        key = q * 8 + face
                        if enter < best_t[p] or (enter == best_t[p] and key < best_key[p]):
                            best_t[p], best_key[p] = enter, key
        for p in range(max(row_lo, 0) * width, max(row_hi, 0) * width):  # the rows any rectangle covers
            if best_t[p] < inf:
                out_pixel[m], out_t[m], out_key[m] = image * hw + p, best_t[p], best_key[p]
                m += 1
                best_t[p] = inf
    return m - m0


def in_threads(n: int, work) -> None:
    """Run ``work(start, stop)`` over [0, n) split into contiguous parts, one per intra-op thread
    (``torch.get_num_threads``), each part in a thread of its own (the compiled loops release the GIL); an error in
    any part is raised here."""
    parts = max(1, min(torch.get_num_threads(), n))
    bounds = [n * i // parts for i in range(parts + 1)]
    if parts == 1:
        work(0, n)
        return
    with ThreadPoolExecutor(parts) as pool:
        list(pool.map(work, bounds[:-1], bounds[1:]))
