"""Tests of roxdrive.render against hand-worked pinhole numbers, brute-force twins and scene geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import torch

import roxdrive.render as rendering
from roxdrive.render import (
    ASPHALT,
    BEV_CHANNELS,
    CATEGORY_COLORS,
    CURB,
    OFFROAD,
    PAINT,
    SKY_HORIZON,
    SKY_ZENITH,
    SKY_ZENITH_SIN,
    BEVConfig,
    CameraConfig,
    MipChain,
    SceneRenderer,
    build_mipmaps,
    camera_from_ego,
    dash_pieces,
    fill_polygons,
    front_views,
    line_polygons,
    pixel_rays,
    project_points,
    ray_box_intersection,
    sample_raster,
    value_noise,
)
from roxdrive.render_reference import reference_front
from roxdrive.scenes import Polylines, Scene
from roxdrive.scenes.synthetic import generate_scene

EGO_Y = -1.75  # the ego drives the right lane of the fixture road
BIG = CameraConfig(height=128, width=256)  # f = 128 / tan(50 deg) = 107.4 px


def road_scene(agents=(), frames: int = 3, dividers: bool = True, drivable: bool = True,
               scene_id: str = "road") -> Scene:
    """Straight two-lane road along global +x (lanes y in [-3.5, 0] and [0, 3.5]), boundaries at
    y = +-3.5, one divider at y = 0 from x = -50 (dashes start at x = -50 + 9 k), a drivable ring.
    ``agents``: (category, (length, width, height), (x, y, z, yaw)) held at every frame."""
    ts = np.arange(frames) / 12.0
    ego = np.tile(np.eye(4), (frames, 1, 1))
    ego[:, 0, 3], ego[:, 1, 3] = np.arange(frames), EGO_Y
    xs = [-60.0, 260.0]
    road = {
        "boundary": Polylines.from_list([[[xs[0], -3.5], [xs[1], -3.5]], [[xs[0], 3.5], [xs[1], 3.5]]]),
        "divider": Polylines.from_list([[[-50.0, 0.0], [250.0, 0.0]]] if dividers else []),
        "lane_centerline": Polylines.from_list([[[xs[0], -1.75], [xs[1], -1.75]], [[xs[1], 1.75], [xs[0], 1.75]]]),
        "drivable": Polylines.from_list([[[-60, -3.5], [260, -3.5], [260, 3.5], [-60, 3.5], [-60, -3.5]]]
                                        if drivable else []),
    }
    n = len(agents)
    pose = np.zeros((n, frames, 4))
    for i, (_, _, xyzyaw) in enumerate(agents):
        pose[i] = xyzyaw
    valid = np.ones((n, frames), bool)
    return Scene(scene_id=scene_id, split="train", source="test", frame_rate=12.0, timestamps=ts, ego_pose=ego,
                 ego_size=np.array([4.5, 1.9, 1.6], np.float32), command=np.ones(frames, np.int8),
                 agent_id=np.array([f"a{i}" for i in range(n)], dtype="<U4"),
                 agent_category=np.array([a[0] for a in agents], dtype="<U10"),
                 agent_size=np.array([a[1] for a in agents], np.float32).reshape(n, 3), agent_pose=pose,
                 agent_valid=valid, agent_keyframe=valid.copy(), map=road)


def poses(*xyyaw) -> torch.Tensor:
    return torch.tensor(xyyaw, dtype=torch.float64).reshape(-1, 3)


CAR = ("car", (4.5, 1.9, 1.5), (10.0, EGO_Y, 0.0, 0.0))  # 10 m ahead in the ego lane, on the ground


@pytest.fixture(scope="module")
def empty_road() -> SceneRenderer:
    return SceneRenderer(road_scene())


@pytest.fixture(scope="module")
def car_road() -> SceneRenderer:
    return SceneRenderer(road_scene([CAR]))


# ---------------------------------------------------------------- pinhole model
def test_project_points_by_hand():
    cam = CameraConfig()
    f = 64 / math.tan(math.radians(50))  # (W / 2) / tan(hfov / 2) = 53.70
    assert torch.allclose(cam.intrinsics(), torch.tensor([[f, 0, 64], [0, f, 32], [0, 0, 1]], dtype=torch.float64))
    pts = torch.tensor([[1.5 + 10, 0.0, 1.6],  # 10 m ahead of the camera on the optical axis
                        [1.5 + 10, 1.0, 0.0],  # 10 m ahead, 1 m left, 1.6 m down
                        [1.5 - 2, 0.0, 1.6]], dtype=torch.float64)  # 2 m behind the camera
    uv, depth = project_points(pts, cam)
    assert torch.allclose(uv[0], torch.tensor([64.0, 32.0], dtype=torch.float64))
    assert torch.allclose(uv[1], torch.tensor([64 - f * 0.1, 32 + f * 0.16], dtype=torch.float64))
    assert abs(uv[1, 0].item() - 58.630) < 1e-3 and abs(uv[1, 1].item() - 40.592) < 1e-3
    assert torch.allclose(depth, torch.tensor([10.0, 10.0, -2.0], dtype=torch.float64))
    assert torch.isnan(uv[2]).all()


def test_pitch_moves_horizon_up_and_keeps_axis_at_centre():
    cam = CameraConfig(pitch_deg=10.0)
    p = math.radians(10)
    axis_point = torch.tensor([[1.5 + 10 * math.cos(p), 0.0, 1.6 - 10 * math.sin(p)]], dtype=torch.float64)
    far_level = torch.tensor([[1.5 + 1e6, 0.0, 1.6]], dtype=torch.float64)  # a point on the horizon
    assert torch.allclose(project_points(axis_point, cam)[0], torch.tensor([[64.0, 32.0]], dtype=torch.float64))
    v_horizon = project_points(far_level, cam)[0][0, 1].item()
    assert abs(v_horizon - (32 - cam.focal * math.tan(p))) < 1e-4
    rot = camera_from_ego(cam)
    assert torch.allclose(rot @ rot.T, torch.eye(3, dtype=torch.float64)) and abs(torch.det(rot) - 1) < 1e-12


def test_pixel_rays_pass_through_pixel_centres():
    cam = CameraConfig(height=5, width=7, pitch_deg=-7.0)
    rays = pixel_rays(cam)
    points = torch.tensor([cam.mount_x, 0.0, cam.mount_z], dtype=torch.float64) + 9.0 * rays
    uv, _ = project_points(points.reshape(-1, 3), cam)
    v, u = np.mgrid[0:5, 0:7] + 0.5
    assert torch.allclose(uv, torch.from_numpy(np.stack([u, v], -1).reshape(-1, 2)), atol=1e-9)
    assert torch.allclose(rays.norm(dim=-1), torch.ones(5, 7, dtype=torch.float64))


# ---------------------------------------------------------------- pure helpers vs brute force
def test_ray_box_intersection_matches_ray_marching():
    gen = torch.Generator().manual_seed(0)
    n = 200
    origins = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 4 - 2 + torch.tensor([-6.0, 0, 1])
    targets = torch.rand(n, 3, generator=gen, dtype=torch.float64) * 3 - 1.5
    dirs = targets - origins
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    yaw = torch.rand(n, generator=gen, dtype=torch.float64) * 6 - 3
    heading = torch.stack([torch.cos(yaw), torch.sin(yaw)], -1)
    half = torch.tensor([2.0, 0.9, 0.8], dtype=torch.float64).expand(n, 3)
    centres = torch.zeros(n, 3, dtype=torch.float64)
    t, face = ray_box_intersection(origins, dirs, centres, heading, half)
    step = 1e-3
    s = torch.arange(0, 12, step, dtype=torch.float64)
    hits = 0
    for i in range(n):  # brute force: march along the ray, first sample inside the box
        p = origins[i] + s[:, None] * dirs[i]
        c, sn = math.cos(yaw[i]), math.sin(yaw[i])
        local = torch.stack([c * p[:, 0] + sn * p[:, 1], -sn * p[:, 0] + c * p[:, 1], p[:, 2]], -1)
        inside = (local.abs() <= half[i]).all(-1)
        if not inside.any():
            assert math.isinf(t[i])
            continue
        hits += 1
        first = int(inside.nonzero()[0])
        assert abs(t[i].item() - s[first].item()) <= step + 1e-9
        entry = local[first] / half[i]  # the entered face is the coordinate at its bound
        axis = int(entry.abs().argmax())
        assert face[i].item() == 2 * axis + int(entry[axis] > 0)
    assert hits > 50


def test_ray_box_starting_inside_or_pointing_away_misses():
    half = torch.tensor([1.0, 1.0, 1.0], dtype=torch.float64)
    heading = torch.tensor([1.0, 0.0], dtype=torch.float64)
    zero = torch.zeros(3, dtype=torch.float64)
    inside, _ = ray_box_intersection(zero, torch.tensor([1.0, 0, 0], dtype=torch.float64), zero, heading, half)
    away, _ = ray_box_intersection(torch.tensor([-5.0, 0, 0], dtype=torch.float64),
                                   torch.tensor([-1.0, 0, 0], dtype=torch.float64), zero, heading, half)
    axis_aligned, face = ray_box_intersection(torch.tensor([-5.0, 0.5, 0.2], dtype=torch.float64),
                                              torch.tensor([1.0, 0, 0], dtype=torch.float64), zero, heading, half)
    assert math.isinf(inside) and math.isinf(away)
    assert abs(axis_aligned.item() - 4.0) < 1e-12 and face.item() == 0  # entered the -x face


def test_sample_raster_matches_grid_sample():
    gen = torch.Generator().manual_seed(1)
    raster = torch.randint(0, 256, (9, 13, 3), generator=gen, dtype=torch.uint8)
    pix = torch.rand(500, 2, generator=gen) * torch.tensor([17.0, 13.0]) - 2  # includes points outside
    ours = sample_raster(raster, pix)
    grid = torch.stack([pix[:, 0] / 13 * 2 - 1, pix[:, 1] / 9 * 2 - 1], -1)
    ref = torch.nn.functional.grid_sample(raster.permute(2, 0, 1).float()[None], grid[None, None],
                                          align_corners=False, padding_mode="border")[0, :, 0].T
    assert torch.allclose(ours, ref, atol=1e-3)


def test_mipmap_levels_are_box_averages():
    raster = torch.arange(15, dtype=torch.uint8).reshape(3, 5, 1) * 10
    chain = build_mipmaps(raster, 8)
    assert [tuple(level.shape) for level in chain] == [(3, 5, 1), (2, 3, 1), (1, 2, 1)]
    # level 1 pixel (0, 0) averages rows 0-1, cols 0-1: (0 + 10 + 50 + 60) / 4 = 30; (1, 2) is pixel (2, 4) alone
    assert chain[1][0, 0, 0] == 30 and chain[1][1, 2, 0] == 140 and chain[1][0, 2, 0] == (40 + 90) // 2


@pytest.mark.parametrize("shape", [(37, 53, 4), (36, 1, 3), (1, 9, 2), (2, 2, 1)])
def test_mipmap_levels_equal_padded_box_sums_computed_by_numpy(shape):
    raster = torch.randint(0, 256, shape, generator=torch.Generator().manual_seed(3), dtype=torch.uint8)
    chain, level = build_mipmaps(raster, 8), raster.numpy()
    for got in chain[1:]:  # the twin: pad odd edges by repetition, sum 2 x 2 windows in uint16, round half up
        x = np.pad(level, ((0, level.shape[0] % 2), (0, level.shape[1] % 2), (0, 0)), mode="edge").astype(np.uint16)
        level = ((x[0::2, 0::2] + x[1::2, 0::2] + x[0::2, 1::2] + x[1::2, 1::2] + 2) // 4).astype(np.uint8)
        assert np.array_equal(got.numpy(), level)
    assert min(chain[-1].shape[:2]) == 1 or len(chain) == 8


def test_mip_chain_sample_blends_bilinear_samples_of_two_levels():
    gen = torch.Generator().manual_seed(2)
    raster = torch.randint(0, 256, (37, 53, 3), generator=gen, dtype=torch.uint8)
    levels = build_mipmaps(raster, 5)
    chain = MipChain(levels)
    assert chain.nbytes == sum(level.numel() for level in levels)
    assert all(torch.equal(chain.level(k), level) for k, level in enumerate(levels))
    pix = torch.rand(2, 300, 2, generator=gen) * torch.tensor([60.0, 44.0]) - 3  # includes points outside
    level = torch.rand(2, 300, generator=gen) * 6 - 0.5  # includes levels clamped to [0, 4]
    ours = chain.sample(pix, level)
    for n in range(2):  # reference: a loop of single-level bilinear samples
        for i in range(300):
            lv = min(max(level[n, i].item(), 0.0), 4.0)
            lo = min(math.floor(lv), 3)
            fine = sample_raster(levels[lo], pix[n, i] / 2**lo)
            coarse = sample_raster(levels[lo + 1], pix[n, i] / 2 ** (lo + 1))
            assert torch.allclose(ours[n, i], fine + (lv - lo) * (coarse - fine), atol=1e-4), (n, i)
    flat = chain.sample(pix, torch.tensor(0.0))  # a scalar level broadcasts: level 0 alone
    assert torch.allclose(flat, sample_raster(raster, pix), atol=1e-4)


def test_value_noise_is_world_anchored_and_seeded():
    xs, ys = np.arange(0.1, 20, 0.2), np.arange(-5.1, 5, 0.2)
    a = value_noise(xs, ys, 0.6, seed=7)
    b = value_noise(xs[40:], ys[10:], 0.6, seed=7)  # a smaller raster over the same world points
    assert a.shape == (len(ys), len(xs)) and a.min() >= 0 and a.max() <= 1 and a.std() > 0.1
    assert np.array_equal(a[10:, 40:], b)
    assert not np.allclose(a, value_noise(xs, ys, 0.6, seed=8))


def test_value_noise_equals_the_separable_numpy_blend():
    xs, ys, spacing, seed = np.arange(-3.1, 17, 0.2), np.arange(40.05, 52, 0.2), 0.6, 11
    u, v = xs / spacing, ys / spacing
    ix, iy = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fx, fy = (u - ix).astype(np.float32), (v - iy).astype(np.float32)
    fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    lattice = rendering._hash_unit(np.arange(ix.min(), ix.max() + 2)[None, :],
                                   np.arange(iy.min(), iy.max() + 2)[:, None], seed)
    jx, jy = ix - ix.min(), iy - iy.min()
    along_x = lattice[:, jx] * (1 - fx) + lattice[:, jx + 1] * fx
    twin = along_x[jy] * (1 - fy)[:, None] + along_x[jy + 1] * fy[:, None]
    assert np.array_equal(value_noise(xs, ys, spacing, seed), twin)


def test_colour_raster_equals_the_layered_numpy_composition():
    rng = np.random.default_rng(5)
    tex = rng.random((31, 45), dtype=np.float32)
    drv, curb, dash = (rng.random((31, 45)) < share for share in (0.6, 0.2, 0.1))
    palette = np.array([[255 * c for c in colours] for colours in (OFFROAD, ASPHALT, CURB, PAINT)], np.float32)
    rgb = np.zeros((31, 45, 4), dtype=np.uint8)
    rendering._colour_raster(tex, drv, curb, dash, palette, rgb)
    ground, road = np.float32(0.7) + np.float32(0.6) * tex, np.float32(0.8) + np.float32(0.4) * tex
    for i in range(3):  # the twin: ground by the drivable mask, then curbs over it, then paint over both
        value = np.where(drv, palette[1, i] * road, palette[0, i] * ground)
        value[curb], value[dash] = palette[2, i], palette[3, i]
        assert np.array_equal(rgb[..., i], np.clip(np.rint(value), 0, 255).astype(np.uint8))
    assert not rgb[..., 3].any()


def test_fill_polygons_matches_point_in_polygon_at_pixel_centres():
    square = np.array([[2.3, 1.7], [30.6, 1.7], [30.6, 20.2], [2.3, 20.2]])
    hole = np.array([[10.0, 5.0], [20.0, 6.0], [15.0, 15.0]])
    star = np.array([[40 + 12 * r * math.cos(a), 12 + 12 * r * math.sin(a)]  # concave, past the right edge
                     for a, r in zip(np.linspace(0, 2 * math.pi, 14, endpoint=False), [1, 0.4] * 7, strict=True)])
    blob = np.random.default_rng(3).uniform(-5, 25, (9, 2))  # self-intersecting, past the top and left edges
    polygons = [[square, hole], [star], [blob], [square[:2]]]  # a degenerate 2-point ring paints nothing
    height, width = 24, 45
    rows, cols = np.mgrid[0:height, 0:width] + 0.5
    centres = shapely.points(cols, rows)
    clear = np.min([shapely.distance(shapely.LinearRing(ring), centres) for rings in polygons[:3] for ring in rings],
                   axis=0) > 1e-9  # centres exactly on an edge may go either way

    def crossings(ring: np.ndarray) -> np.ndarray:  # brute force per pixel centre: edges crossed by a ray to +x
        count = np.zeros((height, width), int)
        for (px, py), (qx, qy) in zip(ring, np.roll(ring, -1, axis=0), strict=True):
            if py != qy:
                count += ((py > rows) != (qy > rows)) & (cols < px + (rows - py) * (qx - px) / (qy - py))
        return count

    expected = np.zeros((height, width), bool)
    for rings in polygons[:3]:
        expected |= sum(crossings(ring) for ring in rings) % 2 == 1  # even-odd within, union across
    mask = fill_polygons(polygons, height, width)
    assert mask.dtype == bool and mask.shape == (height, width) and mask[clear].sum() > 300
    assert np.array_equal(mask[clear], expected[clear])
    with_hole = fill_polygons(polygons[:1], height, width)  # a valid polygon: shapely agrees
    assert np.array_equal(with_hole[clear], shapely.contains_xy(shapely.Polygon(square, [hole]), cols, rows)[clear])
    # a painted line 2 px wide: the centres within 1 px of the segment, between its flat ends
    (x0, y0), (x1, y1) = (1.1, 3.05), (8.3, 6.1)
    mask = fill_polygons(line_polygons([np.array([[x0, y0], [x1, y1]])], 2.0), height, width)
    dist = shapely.distance(shapely.LineString([[x0, y0], [x1, y1]]), centres)
    along = ((cols - x0) * (x1 - x0) + (rows - y0) * (y1 - y0)) / ((x1 - x0) ** 2 + (y1 - y0) ** 2)
    assert mask.sum() > 10 and np.array_equal(mask, (dist < 1.0) & (along > 0) & (along < 1))


def test_dash_pieces_follow_arc_length():
    pieces = dash_pieces(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]]))  # 30 m with a corner at 10 m
    starts = [tuple(p[0]) for p in pieces]
    ends = [tuple(p[-1]) for p in pieces]
    assert starts == [(0.0, 0.0), (9.0, 0.0), (10.0, 8.0), (10.0, 17.0)]
    assert ends == [(3.0, 0.0), (10.0, 2.0), (10.0, 11.0), (10.0, 20.0)]
    assert all(np.isclose(np.linalg.norm(np.diff(p, axis=0), axis=1).sum(), 3.0) for p in pieces)


# ---------------------------------------------------------------- front view geometry
def dash_edge_row(image: torch.Tensor, column: int) -> int:
    """The lowest (nearest) row of a column showing white paint."""
    bright = image.mean(0)[:, column] > 0.65
    return int(bright.nonzero().max())


def test_dash_corner_appears_where_pinhole_predicts_and_flows_forward():
    renderer = SceneRenderer(road_scene(), camera=BIG)
    near_edge = torch.tensor([[4.0, 0.0, 0.0]], dtype=torch.float64)  # dash k = 6 starts at x = -50 + 54 = 4
    rows = []
    for ego_x in (-3.0, -2.0):  # two poses 1 m apart
        image = renderer.front(poses([ego_x, EGO_Y, 0.0]), torch.tensor([0]))[0]
        (u, v), = project_points(near_edge - torch.tensor([ego_x, EGO_Y, 0.0], dtype=torch.float64), BIG)[0]
        # hand check of the pinhole for the first pose: distance 4 - (-3 + 1.5) = 5.5 m ahead, 1.75 m left
        if ego_x == -3.0:
            assert abs(v - (64 + BIG.focal * 1.6 / 5.5)) < 1e-9 and abs(u - (128 - BIG.focal * 1.75 / 5.5)) < 1e-9
        row = dash_edge_row(image, int(u))
        assert abs(row + 0.5 - float(v)) <= 1.0, (ego_x, row, float(v))
        rows.append((row, float(v)))
    (r0, v0), (r1, v1) = rows
    assert v1 - v0 > 5 and abs((r1 - r0) - (v1 - v0)) <= 1.0  # the dash flows down as predicted


def test_frames_differ_driving_forward_on_a_plain_straight_road():
    renderer = SceneRenderer(road_scene(dividers=False))  # no dashes: only the ground texture moves
    images = renderer.front(poses([0.0, EGO_Y, 0.0], [1.0, EGO_Y, 0.0], [0.0, EGO_Y, 0.0]), torch.tensor([0, 0, 0]))
    ground = slice(40, 64)  # rows well below the horizon
    assert (images[0, :, ground] - images[1, :, ground]).abs().mean() > 0.01
    assert torch.equal(images[0], images[2])
    again = SceneRenderer(road_scene(dividers=False)).front(poses([0.0, EGO_Y, 0.0]), torch.tensor([0]))
    other = SceneRenderer(road_scene(dividers=False, scene_id="other")).front(poses([0.0, EGO_Y, 0.0]),
                                                                               torch.tensor([0]))
    assert torch.equal(again[0], images[0]) and not torch.equal(other[0], images[0])
    assert images.dtype == torch.float32 and images.min() >= 0 and images.max() <= 1
    sky = images[:, :, :20]  # above the horizon: fixed to the camera, so it does not move with the ego
    assert torch.equal(sky[0], sky[1]) and torch.equal(sky, sky.flip(-1))  # and mirror-symmetric
    f, horizon, zenith = CameraConfig().focal, torch.tensor(SKY_HORIZON), torch.tensor(SKY_ZENITH)
    for r, c in ((0, 0), (0, 64), (10, 5), (19, 100)):  # colour = lerp over the sine of the ray elevation
        ray = torch.tensor([f, 64 - (c + 0.5), 32 - (r + 0.5)], dtype=torch.float64)  # ego x, y, z; pitch 0
        up = min(float(ray[2] / ray.norm()) / SKY_ZENITH_SIN, 1.0)
        assert torch.allclose(images[0, :, r, c], horizon + up * (zenith - horizon), atol=1e-6), (r, c)
    assert images[0, :, 0, 64].sum() < images[0, :, 0, 0].sum() < images[0, :, 19, 0].sum()  # bluer higher up


def test_car_ahead_occludes_road_with_shaded_car_colour(car_road, empty_road):
    ego, frame = poses([0.0, EGO_Y, 0.0]), torch.tensor([0])
    with_car, without = car_road.front(ego, frame)[0], empty_road.front(ego, frame)[0]
    f = CameraConfig().focal
    distance = 10.0 - 2.25 - 1.5  # back face to camera
    u_lo, u_hi = 64 - f * 0.95 / distance, 64 + f * 0.95 / distance  # 55.84 .. 72.16
    v_top, v_bottom = 32 + f * 0.1 / distance, 32 + f * 1.6 / distance  # 32.86 .. 45.75
    # half-Lambert of the back face, normal (-1, 0, 0): 0.35 + 0.65 (1 - 0.35 / |L|) / 2
    shade = 0.35 + 0.65 * (1 - 0.35 / math.sqrt(0.35**2 + 0.6**2 + 0.72**2)) / 2
    car = torch.tensor(CATEGORY_COLORS["car"]) * shade
    inside_cols = [c for c in range(128) if u_lo < c + 0.5 < u_hi]
    assert inside_cols == list(range(56, 72))
    for row in (34, 40, 45):
        assert v_top < row + 0.5 < v_bottom
        assert torch.allclose(with_car[:, row, 56:72], car[:, None].expand(3, 16), atol=1e-6)
        assert not torch.allclose(with_car[:, row, 55], car, atol=0.05)
        assert not torch.allclose(with_car[:, row, 72], car, atol=0.05)
    assert (without[:, 40, 56:72] - car[:, None]).abs().max() > 0.1  # the road the car hides
    assert torch.equal(with_car[:, 46:], without[:, 46:])  # below the box: road, untouched


def test_boxes_behind_camera_or_below_ground_are_invisible(empty_road):
    hidden = [("truck", (8.0, 2.5, 3.5), (-10.0, EGO_Y, 0.0, 0.0)),  # behind the ego
              ("bus", (10.0, 2.5, 0.6), (15.0, EGO_Y, -0.5, 0.0))]  # z given: top at -0.2 m, under the road
    renderer = SceneRenderer(road_scene(hidden))
    ego, frame = poses([0.0, EGO_Y, 0.0]), torch.tensor([0])
    assert torch.equal(renderer.front(ego, frame), empty_road.front(ego, frame))


@pytest.mark.parametrize("agent", [
    ("bus", (11.0, 2.5, 3.2), (2.0, EGO_Y - 2.2, 0.0, 0.0)),  # alongside, from 4 m behind the lens to 7 m ahead
    ("truck", (8.0, 2.5, 3.5), (2.0, EGO_Y + 3.0, 0.0, 0.7)),  # crossing the camera plane at an angle
    ("cone", (0.05, 0.05, 0.05), (1.5 + 0.06, EGO_Y, 1.6, 0.0)),  # wholly nearer than NEAR_CLIP, at the lens
], ids=["alongside", "angled", "at-the-lens"])
def test_boxes_near_or_across_the_camera_plane_match_brute_force_ray_casting(agent, empty_road):
    ego, frame = poses([0.0, EGO_Y, 0.0], [-0.01, EGO_Y, 0.01]), torch.tensor([0, 0])
    changed = (SceneRenderer(road_scene([agent])).front(ego, frame) != empty_road.front(ego, frame)).any(1)
    cam = CameraConfig()
    rays = pixel_rays(cam).reshape(-1, 3)  # float64, ego frame
    origin = torch.tensor([cam.mount_x, 0.0, cam.mount_z], dtype=torch.float64)
    t_ground = torch.where(rays[:, 2] < 0, cam.mount_z / -rays[:, 2], torch.full_like(rays[:, 2], math.inf))
    _, (length, width, height), (x, y, z, yaw) = agent
    for n, (ex, ey, eyaw) in enumerate(ego.tolist()):  # every pixel's ray against the box, no culling
        dx, dy = x - ex, y - ey
        centre = torch.tensor([math.cos(eyaw) * dx + math.sin(eyaw) * dy, -math.sin(eyaw) * dx + math.cos(eyaw) * dy,
                               z if z else height / 2], dtype=torch.float64)  # z = 0: standing on the ground
        heading = torch.tensor([math.cos(yaw - eyaw), math.sin(yaw - eyaw)], dtype=torch.float64)
        half = torch.tensor([length, width, height], dtype=torch.float64) / 2
        t, _ = ray_box_intersection(origin, rays, centre, heading, half)
        seen = (t < t_ground) & (t < cam.far)
        assert seen.sum() > 200
        mismatch = (changed[n].reshape(-1) != seen).sum().item()
        assert mismatch <= 2, mismatch  # float32 rendering vs float64 here: grazing pixels may differ


def test_nearest_box_wins_and_taller_box_behind_shows_above():
    scene = road_scene([CAR, ("truck", (8.0, 2.5, 3.5), (25.0, EGO_Y, 0.0, 0.0))])
    image = SceneRenderer(scene).front(poses([0.0, EGO_Y, 0.0]), torch.tensor([0]))[0]
    f = CameraConfig().focal
    truck_top = 32 - f * (3.5 - 1.6) / (25 - 4 - 1.5)  # truck back face 19.5 m ahead: rows 26.77 ..
    chroma = image / image.sum(0, keepdim=True)

    def is_colour(pixel: torch.Tensor, name: str) -> bool:
        ref = torch.tensor(CATEGORY_COLORS[name])
        return torch.allclose(pixel, ref / ref.sum(), atol=1e-3)

    assert truck_top < 28.5 and is_colour(chroma[:, 28, 64], "truck") and is_colour(chroma[:, 31, 64], "truck")
    assert is_colour(chroma[:, 40, 64], "car")


def test_lane_centerline_fallback_fills_the_same_road(empty_road):
    fallback = SceneRenderer(road_scene(drivable=False))
    ego, frame = poses([0.0, EGO_Y, 0.0], [3.0, EGO_Y, 0.4]), torch.tensor([0, 1])
    a, b = empty_road.bev(ego, frame)[:, 0], fallback.bev(ego, frame)[:, 0]
    assert a.sum() > 500 and (a - b).abs().max() < 0.05


# ---------------------------------------------------------------- BEV
def test_bev_agent_ten_metres_ahead_and_yaw_rotation():
    ahead = ("car", (4.2, 1.9, 1.5), (10.0, EGO_Y, 0.0, 0.0))
    left = ("pedestrian", (0.5, 0.5, 1.8), (0.0, EGO_Y + 5.0, 0.0, 0.0))
    bev = SceneRenderer(road_scene([ahead, left])).bev(poses([0.0, EGO_Y, 0.0]), torch.tensor([0]))[0]
    res, size = BEVConfig().resolution, BEVConfig().size
    vehicle, vulnerable = bev[BEV_CHANNELS.index("vehicle")], bev[BEV_CHANNELS.index("vulnerable")]
    rows, cols = vehicle.nonzero(as_tuple=True)
    assert abs(rows.double().mean().item() + 0.5 - (size / 2 - 10 / res)) < 1e-9  # 20 px above the centre
    assert abs(cols.double().mean().item() + 0.5 - size / 2) < 1e-9
    assert rows.min() == 8 and rows.max() == 15 and cols.min() == 30 and cols.max() == 33
    prow, pcol = vulnerable.nonzero(as_tuple=True)  # small box still covers its pixel: 5 m left = 10 px
    assert len(prow) >= 1 and abs(prow.double().mean() + 0.5 - 32) <= 0.5 and abs(pcol.double().mean() + 0.5 - 22) <= 0.5
    assert bev[5].sum() == 0  # no static objects

    turned = road_scene([("car", (4.2, 1.9, 1.5), (0.0, EGO_Y + 10.0, 0.0, math.pi / 2))])
    bev_turned = SceneRenderer(turned).bev(poses([0.0, EGO_Y, math.pi / 2]), torch.tensor([0]))[0]
    assert torch.equal(bev_turned[3], vehicle)  # the same car, 10 m ahead of a ego turned to +y
    drivable = bev_turned[0]  # the road along global x now runs across the image: ego x in [-1.75, 5.25]
    assert (drivable[24:33] > 0.99).all() and (drivable[:18] < 0.01).all() and (drivable[39:] < 0.01).all()
    straight = SceneRenderer(turned).bev(poses([0.0, EGO_Y, 0.0]), torch.tensor([0]))[0, 0]
    assert (straight[:, 24:33] > 0.99).all() and (straight[:, :18] < 0.01).all()


def test_bev_boundary_and_divider_columns(empty_road):
    bev = empty_road.bev(poses([0.0, EGO_Y, 0.0]), torch.tensor([0]))[0]
    # ego y of the right boundary -1.75 -> column centre 32 + 3.5 = 35.5; divider +1.75 -> 28.5
    assert (bev[1, :, 32:].argmax(-1) + 32 == 35).all() and (bev[2].argmax(-1) == 28).all()
    assert bev[2].max() > 0.3 and bev[1].max() > 0.5


# ---------------------------------------------------------------- batching, validity, errors
def test_batch_equals_single_renders_and_invalid_agents_are_hidden():
    agents = [CAR, ("pedestrian", (0.6, 0.6, 1.8), (6.0, 2.0, 0.0, 0.3)),
              ("cone", (0.4, 0.4, 0.7), (4.0, -3.0, 0.0, 0.0)), ("bus", (11.0, 2.9, 3.2), (2.0, 1.75, 0.0, 3.1))]
    scene = road_scene(agents)
    scene.agent_valid[:, 1] = False  # nobody at frame 1
    renderer = SceneRenderer(scene)
    ego = poses([0.0, EGO_Y, 0.0], [1.0, EGO_Y, 0.05], [0.5, 0.0, -0.3], [3.0, EGO_Y, 0.0], [-2.0, 2.0, 3.0])
    frame = torch.tensor([0, 1, 2, 0, 2])
    for render in (renderer.front, renderer.bev):
        batch = render(ego, frame)
        singles = torch.cat([render(ego[i : i + 1], frame[i : i + 1]) for i in range(len(frame))])
        assert torch.equal(batch, singles)
    no_agents = SceneRenderer(road_scene())
    assert torch.equal(renderer.front(ego[1:2], frame[1:2]), no_agents.front(ego[1:2], frame[1:2]))
    assert torch.equal(renderer.bev(ego[1:2], frame[1:2]), no_agents.bev(ego[1:2], frame[1:2]))
    assert not torch.equal(renderer.front(ego[:1], frame[:1]), no_agents.front(ego[:1], frame[:1]))


def test_bad_inputs_raise_named_errors(empty_road):
    with pytest.raises(ValueError, match="ego_xyyaw"):
        empty_road.front(torch.zeros(2, 2), torch.zeros(2, dtype=torch.long))
    with pytest.raises(ValueError, match="frame"):
        empty_road.bev(torch.zeros(2, 3), torch.zeros(3, dtype=torch.long))
    with pytest.raises(ValueError, match=r"frame values must lie in \[0, 3\)"):
        empty_road.front(torch.zeros(1, 3), torch.tensor([3]))
    with pytest.raises(ValueError, match="NaN"):
        empty_road.front(torch.tensor([[0.0, math.nan, 0.0]]), torch.tensor([0]))
    with pytest.raises(ValueError, match=r"hfov_deg=180.*mount_z=0.0"):
        CameraConfig(hfov_deg=180, mount_z=0.0)
    with pytest.raises(ValueError, match="resolution"):
        BEVConfig(resolution=0.0)
    with pytest.raises(ValueError, match="points_ego"):
        project_points(torch.zeros(4, 2), CameraConfig())


# ---------------------------------------------------------------- fused renderer vs the reference renderer
#: the fused renderer's tolerance against ``reference_front``: per channel (in [0, 1]) at every pixel but the
#: grazing box-edge pixels, whose hit can flip with the float rounding of the slab test; at most this share of
#: all pixels may differ by more.
MAX_ABS_DIFF, MAX_FLIPPED_SHARE = 1e-5, 1e-3


def assert_matches_reference(renderer: SceneRenderer, ego: torch.Tensor, frame: torch.Tensor) -> None:
    new, old = renderer.front(ego, frame), reference_front(renderer, ego, frame)
    diff = (new - old).abs().amax(1)  # [N, H, W] worst channel
    assert (diff > MAX_ABS_DIFF).float().mean().item() <= MAX_FLIPPED_SHARE, diff.max()


CROWD = [("bus", (11.0, 2.5, 3.2), (2.0, EGO_Y - 2.2, 0.0, 0.0)),  # alongside, across the camera plane
         ("truck", (8.0, 2.5, 3.5), (2.0, EGO_Y + 3.0, 0.0, 0.7)),  # crossing the camera plane at an angle
         ("cone", (0.05, 0.05, 0.05), (1.5 + 0.06, EGO_Y, 1.6, 0.0)),  # wholly nearer than NEAR_CLIP
         CAR, ("pedestrian", (0.6, 0.6, 1.8), (6.0, 2.0, 0.0, 0.3)),
         ("truck", (8.0, 2.5, 3.4), (55.0, 1.75, 0.0, math.pi)),  # in the fog (beyond FOG_START * far)
         ("bus", (11.0, 2.9, 3.2), (78.0, EGO_Y, 0.0, 0.1)),  # straddling far
         ("car", (4.5, 1.9, 1.5), (120.0, EGO_Y, 0.0, 0.0)),  # beyond far: sky
         ("barrier", (0.5, 3.0, 1.0), (-3.0, EGO_Y, 0.0, 0.0))]  # behind the ego


@pytest.mark.parametrize("camera", [CameraConfig(), CameraConfig(height=48, width=80, pitch_deg=8.0, far=60.0),
                                    CameraConfig(pitch_deg=-5.0, hfov_deg=70.0)], ids=["default", "pitched", "up"])
def test_fused_front_matches_the_reference_renderer(camera):
    """Boxes across and nearer than the camera plane, in the fog, straddling far and behind, with sky and
    far fog on the ground, from poses on and off the road (one turned fully around, one beyond the raster)."""
    renderer = SceneRenderer(road_scene(CROWD), camera=camera)
    ego = poses([0.0, EGO_Y, 0.0], [-0.01, EGO_Y, 0.01], [1.0, EGO_Y, 0.05], [0.5, 0.0, -0.3], [3.0, EGO_Y, 2.9],
                [20.0, 10.0, -1.2], [400.0, -300.0, 0.7])
    assert_matches_reference(renderer, ego, torch.tensor([0, 1, 2, 0, 2, 1, 0]))


def test_fused_front_matches_the_reference_on_a_dense_synthetic_scene():
    scene = generate_scene(0, 0, "test")  # 64 agents
    frames = torch.arange(0, scene.num_frames, 10)
    assert_matches_reference(SceneRenderer(scene), torch.from_numpy(scene.ego_xyyaw()[frames.numpy()]), frames)


def test_front_views_batches_several_scenes_like_one_renderer_each():
    a, b = SceneRenderer(road_scene([CAR])), SceneRenderer(road_scene(CROWD[:2], scene_id="other"))
    ego = poses([0.0, EGO_Y, 0.0], [1.0, EGO_Y, 0.05], [0.5, 0.0, -0.3], [3.0, EGO_Y, 0.0])
    frame, which = torch.tensor([0, 1, 2, 0]), torch.tensor([1, 0, 1, 0])
    images = front_views([a, b], which, ego, frame)
    for i, r in enumerate((a, b)):
        assert torch.equal(images[which == i], r.front(ego[which == i], frame[which == i]))
    with pytest.raises(ValueError, match="same camera"):
        front_views([a, SceneRenderer(road_scene(), camera=BIG)], which, ego, frame)
    with pytest.raises(ValueError, match="scene_index"):
        front_views([a, b], torch.tensor([0, 2, 0, 0]), ego, frame)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_compiled_box_hits_equal_the_tensor_path_bit_for_bit(threads):
    """The CPU loop (``_box_hits_cpu``) and the batched tensor ops the GPU runs (``_box_hits_tensor``) find the
    same nearest hit, range and face at every pixel, for pairs of several scenes in any image order, with the
    images split among 1-3 threads (ties: a box given twice is hit at equal ranges; the lower pair wins)."""
    a, b = SceneRenderer(road_scene(CROWD)), SceneRenderer(road_scene(CROWD[:2] + CROWD[:2], scene_id="twice"))
    ego = poses([0.0, EGO_Y, 0.0], [3.0, EGO_Y, 2.9], [1.0, EGO_Y, 0.05], [20.0, 10.0, -1.2], [0.5, 0.0, -0.3])
    frame, which = torch.tensor([0, 2, 1, 1, 0]), torch.tensor([1, 0, 1, 0, 0])
    pairs = []
    for i, r in enumerate((a, b)):
        idx = (which == i).nonzero().squeeze(1)
        pair_frame, table, _ = r._box_pairs(*r._check_inputs(ego[idx], frame[idx]))
        pairs.append((idx[pair_frame], table))
    pair_frame, table = (torch.cat(x) for x in zip(*pairs, strict=True))
    rect = rendering._box_rectangles(table[:, 8:11], table[:, :2], table[:, 5:8], a.camera)
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        compiled = rendering._box_hits_cpu(a, len(ego), pair_frame, table[:, :8], *rect)
    finally:
        torch.set_num_threads(before)
    tensor = rendering._box_hits_tensor(a, len(ego), pair_frame, table[:, :8], *rect)
    assert len(compiled[0]) > 1000  # boxes cover a good part of the images
    for got, want in zip(compiled, tensor, strict=True):
        assert got.dtype == want.dtype and torch.equal(got, want)
    hit_pairs = compiled[2] // 6
    for image in (which == 1).nonzero().squeeze(1).tolist():  # each box of scene "twice" is given twice, in order
        own = (pair_frame == image).nonzero().squeeze(1)  # its pairs: the two boxes, then their copies
        hit = set(hit_pairs[pair_frame[hit_pairs] == image].tolist())
        assert len(own) == 4 and hit and hit <= set(own[:2].tolist())


def test_front_with_compiled_boxes_equals_the_tensor_path_bit_for_bit(monkeypatch):
    scene = generate_scene(0, 0, "test")  # 64 agents
    renderer, frames = SceneRenderer(scene), torch.arange(0, scene.num_frames, 7)
    ego = torch.from_numpy(scene.ego_xyyaw()[frames.numpy()])
    compiled = renderer.front(ego, frames)
    monkeypatch.setattr(rendering, "_box_hits_cpu", rendering._box_hits_tensor)
    assert torch.equal(compiled, renderer.front(ego, frames))


def test_camera_constants_are_computed_once_per_camera_and_equal_a_fresh_computation(monkeypatch):
    a, b = SceneRenderer(road_scene([CAR])), SceneRenderer(road_scene(CROWD[:2], scene_id="other"))
    assert a._rays is b._rays and a._box_limit is b._box_limit  # shared: the second renderer computed nothing
    other = SceneRenderer(road_scene([CAR]), camera=BIG)
    coarse = SceneRenderer(road_scene([CAR]), raster_resolution=0.4)
    assert other._rays is not a._rays and coarse._ground_level is not a._ground_level
    monkeypatch.setattr(rendering, "_CAMERA_CONSTANTS", type(rendering._CAMERA_CONSTANTS)())
    fresh = rendering.camera_constants(a.camera, a.resolution)
    assert fresh["_rays"] is not a._rays
    for name, value in fresh.items():
        assert torch.equal(value, getattr(a, name)) if torch.is_tensor(value) else value == getattr(a, name)


def test_in_threads_covers_every_item_once():
    for n, threads in ((0, 2), (1, 3), (5, 2), (7, 3)):
        seen, before = [], torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            rendering.in_threads(n, lambda a, b, seen=seen: seen.extend(range(a, b)))
        finally:
            torch.set_num_threads(before)
        assert sorted(seen) == list(range(n))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_front_on_cuda_matches_cpu():
    renderer = SceneRenderer(road_scene(CROWD))
    ego, frame = poses([0.0, EGO_Y, 0.0], [3.0, EGO_Y, 2.9], [20.0, 10.0, -1.2]), torch.tensor([0, 2, 1])
    cpu = renderer.front(ego, frame)
    gpu = renderer.to("cuda").front(ego.cuda(), frame.cuda())
    assert gpu.device.type == "cuda"
    diff = (gpu.cpu() - cpu).abs().amax(1)
    assert (diff > MAX_ABS_DIFF).float().mean().item() <= MAX_FLIPPED_SHARE
