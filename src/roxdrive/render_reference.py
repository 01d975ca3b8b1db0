"""The front-view renderer as it was before the fused path of ``roxdrive.render.front_views`` (issue 14).

Kept only as the reference that tests and benchmarks compare the production renderer against
(``tests/test_render.py``, ``benchmarks/bench_render.py``); nothing else calls it. It draws the image
of Sec. 4.2 from a ``SceneRenderer``'s rasters and agents: the ground by ``sample_raster`` /
``MipChain.sample`` of every ground pixel, boxes by ``ray_box_intersection`` of the (frame, agent,
pixel) triples inside the rectangles of ``_box_rectangles``, fog and sky after both.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from roxdrive.render import (
    _CHUNK_TRIPLES,
    _NO_HIT,
    AMBIENT,
    FOG_START,
    LIGHT_DIR,
    SceneRenderer,
    _box_rectangles,
    ray_box_intersection,
    sample_raster,
)


@torch.no_grad()
def reference_front(renderer: SceneRenderer, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
    """Front-view images ``[N, 3, H, W]`` float32 of ``renderer`` by the pre-issue-14 path (CPU only).

    Same arguments and meaning as ``SceneRenderer.front``.
    """
    self = renderer
    xy, heading, frame = self._check_inputs(ego_xyyaw, frame)
    cam, n, ground = self.camera, len(frame), self._ground_pixels
    hw = self._rays.shape[0]
    colour = self._sky.expand(n, hw, 3).clone()  # [N, HW, 3]
    depth = torch.full((n, hw), math.inf)  # range of the visible surface, m
    pix = self._to_raster(xy, heading, self._ground_local)
    k = self._ground_sharp  # identical to the trilinear sample at level 0, at half the cost
    colour[:, ground[:k]] = sample_raster(self._rgb.level(0), pix[:, :k])[..., :3] / 255
    colour[:, ground[k:]] = self._rgb.sample(pix[:, k:], self._ground_level[k:])[..., :3] / 255
    depth[:, ground] = self._ground_range
    if self.scene.num_agents:
        _draw_boxes(self, colour, depth, xy, heading, frame)
    fog = ((depth - FOG_START * cam.far) / ((1 - FOG_START) * cam.far)).clamp(0, 1).unsqueeze(-1)
    colour = colour + fog * (self._sky - colour)
    colour = torch.where((depth < cam.far).unsqueeze(-1), colour, self._sky)
    return colour.clamp(0, 1).transpose(1, 2).reshape(n, 3, cam.height, cam.width).contiguous()


def _draw_boxes(self: SceneRenderer, colour: Tensor, depth: Tensor, xy: Tensor, heading: Tensor,
                frame: Tensor) -> None:
    """Overwrite ``colour [N, HW, 3]`` and ``depth [N, HW]`` where an agent box is nearer, in place."""
    cam, origin, hw = self.camera, self._camera_origin, self._rays.shape[0]
    centre, rel, valid = self._agents_in_ego(xy, heading, frame)
    radius = self._agent_half.norm(dim=-1)  # [A] bounding sphere
    keep = valid & ((centre - origin).norm(dim=-1) < cam.far + radius)  # beyond far: all sky anyway
    pair_frame, pair_agent = keep.nonzero(as_tuple=True)  # [Q] (frame, agent) pairs, agent-ordered
    if len(pair_frame) == 0:
        return
    c, hd, half = centre[pair_frame, pair_agent], rel[pair_frame, pair_agent], self._agent_half[pair_agent]
    r0, c0, n_rows, n_cols = _box_rectangles(c, hd, half, cam)  # [Q] first row, column and counts
    area = n_rows * n_cols
    # best[n * HW + p] packs (range bits, pair, face) so one amin picks the nearest hit and breaks
    # ties by the lower agent index, independently of how frames are batched
    best = torch.full((len(frame) * hw,), _NO_HIT, dtype=torch.int64)
    chunk = torch.div(torch.cumsum(area, 0) - area, _CHUNK_TRIPLES, rounding_mode="floor")
    for pairs in torch.split(torch.arange(len(area)), torch.unique_consecutive(chunk, return_counts=True)[1].tolist()):
        counts = area[pairs]
        q = pairs[torch.repeat_interleave(torch.arange(len(pairs)), counts)]
        k = torch.arange(len(q)) - torch.repeat_interleave(torch.cumsum(counts, 0) - counts, counts)
        p = (r0[q] + k // n_cols[q]) * cam.width + c0[q] + k % n_cols[q]  # [M] pixel of each triple
        t, face = ray_box_intersection(origin, self._rays[p], c[q], hd[q], half[q])
        key = (t.view(torch.int32).long() << 32) | (q << 3) | face
        key = torch.where(torch.isfinite(t), key, torch.full_like(key, _NO_HIT))
        best.scatter_reduce_(0, pair_frame[q] * hw + p, key, reduce="amin")
    hit = (best != _NO_HIT).nonzero().squeeze(-1)
    key = best[hit]
    t = (key >> 32).to(torch.int32).view(torch.float32)
    q, face = (key >> 3) & ((1 << 29) - 1), key & 7
    n_idx, p_idx = hit // hw, hit % hw
    nearer = t < depth[n_idx, p_idx]
    q, face, n_idx, p_idx, t = q[nearer], face[nearer], n_idx[nearer], p_idx[nearer], t[nearer]
    light = torch.tensor(LIGHT_DIR, dtype=torch.float64)
    light = (light / light.norm()).float()
    g = self._agent_heading[pair_agent[q], frame[pair_frame[q]]]  # [M', 2] global heading of the box
    lx = g[:, 0] * light[0] + g[:, 1] * light[1]  # light in box axes
    ly = g[:, 0] * light[1] - g[:, 1] * light[0]
    n_dot_l = torch.stack([-lx, lx, -ly, ly, torch.full_like(lx, -light[2]), torch.full_like(lx, light[2])], -1)
    n_dot_l = torch.gather(n_dot_l, 1, face[:, None])  # [M', 1]
    shade = AMBIENT + (1 - AMBIENT) * (1 + n_dot_l) / 2
    colour[n_idx, p_idx] = self._agent_color[pair_agent[q]] * shade
    depth[n_idx, p_idx] = t
