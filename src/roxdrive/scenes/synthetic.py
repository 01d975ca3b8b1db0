"""Embedded synthetic driving world: procedural roads, traffic and a rule-based expert (the default data source).

A newcomer's first command needs no download: ``python -m roxdrive.scenes synth --out DIR --scenes 64``. The scene
mix follows the paper's evaluation emphasis (Sec. 5 (datasets): constrained road geometries, vulnerable road
users
and dense interactions).

Conventions (all stored in the canonical ``Scene`` format, global frame, metres, right-hand traffic):

* Roads are built from a reference path (or, for junctions, from straight arms around a centre): ``straight``,
  ``curve`` (clothoid-ramped constant-curvature arc), ``scurve`` (two opposite arcs), ``xjunction`` (4-way) and
  ``tjunction`` (the ego goes straight or turns into the side road), ``narrow`` (one ~2.8 m lane each way, parked
  cars at the kerb). 1-3 lanes per direction elsewhere. ``boundary`` holds the kerbs (split where a side road
  joins), ``divider`` the lane markings, ``lane_*`` one entry per lane (junction connectors included) and
  ``drivable`` one closed ring (first point repeated last) of the road surface. Polylines are sampled every
  <= 1 m (0.5 m along lanes).
* The ego pose origin is the CENTRE of the ego box (``EGO_SIZE`` length, width, height) on the ground (z = 0),
  x forward. The expert follows its route's lane centerline exactly; its speed comes from IDM car following
  (Treiber et al. 2000) of the lead vehicle, stop lines at junctions, yielding to crossing pedestrians and
  cyclists, a road speed limit and a lateral-acceleration limit with a braking envelope ahead of curves.
* Agents (cars, trucks, buses, motorcycles, cyclists, pedestrians) move along paths with 1-D speed profiles, so
  their yaw follows the velocity and their acceleration is bounded; vehicles are IDM drivers too. ``agent_pose``
  z is half the box height; poses of invalid frames repeat the nearest valid path end (finite, not meaningful).
  ``agent_keyframe`` marks the 2 Hz annotated frames (every ``frame_rate / 2``-th frame, as in nuScenes).
* Safety by construction and by check: every agent is admitted only if its box keeps >= ``ADMIT_CLEARANCE_M``
  from the expert box and ``AGENT_GAP_M`` from every admitted agent at every frame both are valid, and a scene is
  kept only if the expert box keeps >= ``MIN_CLEARANCE_M`` from every ``boundary`` polyline; otherwise the scene
  is re-drawn with the next attempt's sub-seed ``(seed, index, attempt)``.
* Scene attributes per index come from Weyl sequences (irrational rotations with a seed-dependent phase), so a
  scene's road type, difficulty and split do not depend on how many scenes are generated, and any 24 consecutive
  indices hold every road type and ~30% hard scenes. The scene id encodes them: ``synth-s0-00012-narrow-hard``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import math
import re
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numba
import numpy as np
import shapely
from shapely.ops import substring

from roxdrive.geometry import box_corners, wrap_angle
from roxdrive.scenes import (
    SPLITS,
    Polylines,
    Scene,
    SceneError,
    SceneIndex,
    driving_commands,
    write_index,
    write_scene,
)

ROAD_TYPES = ("straight", "curve", "scurve", "xjunction", "tjunction", "narrow")
EGO_SIZE = (4.5, 1.9, 1.6)  # m: length, width, height of the ego box; the pose origin is the box centre
MIN_CLEARANCE_M = 0.3  # the expert box keeps at least this distance (m) from every agent box and boundary
ADMIT_CLEARANCE_M = 0.35  # distance (m) an agent must keep from the expert box to be admitted
AGENT_GAP_M = 0.1  # distance (m) admitted agents keep from each other
HARD_FRACTION = 0.3  # share of hard scenes (narrower gaps, closer crossings, denser traffic)
MIN_DURATION_S = 20.0
FRAME_RATE = 12.0  # Hz of the scenes ``generate_dataset`` writes
#: generator seeds of the held-out benchmark (docs/grpo.md "The benchmark protocol"): no training path draws them.
HELD_OUT_SEEDS = {1: "development set (configs/eval.yaml)", 2: "test set (configs/eval_test.yaml)"}
MAX_ATTEMPTS = 40
PASS_MARGIN_S = 1.5  # a driver passes a crossing walker/cyclist only if it is clear this long before it arrives
MAP_STEP_M = 0.5  # spacing of lane and boundary polylines
SCENE_ID_RE = re.compile(r"^synth-s(?P<seed>\d+)-(?P<index>\d{5,})-(?P<road>[a-z]+)-(?P<level>easy|hard)$")

# Weyl-sequence rotations (rationally independent irrationals) for split, difficulty and road type.
_ALPHA_SPLIT, _ALPHA_HARD, _ALPHA_ROAD = (math.sqrt(5) - 1) / 2, math.sqrt(2) - 1, math.sqrt(3) - 1
_VEHICLES = ("car", "truck", "bus", "motorcycle", "cyclist")
_VEHICLE_P = (0.74, 0.09, 0.06, 0.06, 0.05)
_SIZE_RANGE = {  # (length, width, height) lows and highs (m)
    "car": ((4.2, 1.8, 1.45), (4.9, 1.95, 1.75)),
    "truck": ((7.0, 2.4, 2.8), (9.0, 2.55, 3.4)),
    "bus": ((10.5, 2.5, 3.0), (12.5, 2.55, 3.4)),
    "motorcycle": ((2.0, 0.75, 1.4), (2.3, 0.9, 1.6)),
    "cyclist": ((1.7, 0.6, 1.6), (1.9, 0.7, 1.8)),
    "pedestrian": ((0.5, 0.5, 1.6), (0.7, 0.7, 1.9)),
}
_A_LAT = 2.0  # m/s^2 lateral-acceleration limit of every driver
_B_ENVELOPE = 1.5  # m/s^2 deceleration of the braking envelope ahead of curves


@dataclass(frozen=True)
class _IDM:
    """IDM parameters: max acceleration ``a`` and comfortable deceleration ``b`` (m/s^2), time headway ``th`` (s),
    jam gap ``s0`` (m), and the hard deceleration limit ``b_max`` (m/s^2) the acceleration is clipped to."""

    a: float
    b: float
    th: float
    s0: float
    b_max: float


class _Path:
    """A polyline resampled every ``MAP_STEP_M``: points ``xy [N, 2]``, arc length ``s [N]``, unwrapped heading
    ``yaw [N]`` (rad) and the braking-envelope speed limit ``v_env [N]`` (m/s, Sec. "expert" in the module doc)."""

    def __init__(self, points: np.ndarray):
        self.xy = _resample(points, MAP_STEP_M)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.xy, axis=0), axis=1))])
        d = np.gradient(self.xy, axis=0)
        self.yaw = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
        kappa = np.convolve(np.gradient(self.yaw, self.s), np.ones(9) / 9, mode="same")
        v_lim = np.minimum(np.sqrt(_A_LAT / np.maximum(np.abs(kappa), 1e-4)), 30.0)
        q = v_lim**2 + 2 * _B_ENVELOPE * self.s
        self.v_env = np.sqrt(np.maximum(np.minimum.accumulate(q[::-1])[::-1] - 2 * _B_ENVELOPE * self.s, 0.0))
        self.line = shapely.LineString(self.xy)
        self.step = float(self.s[-1] / (len(self.s) - 1))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points ``[..., 2]`` and unwrapped headings ``[...]`` at arc lengths ``s [...]`` (clamped to the path)."""
        s = np.clip(s, 0.0, self.length)
        xy = np.stack([np.interp(s, self.s, self.xy[:, 0]), np.interp(s, self.s, self.xy[:, 1])], axis=-1)
        return xy, np.interp(s, self.s, self.yaw)


@dataclass
class _Obstacle:
    """Something a driver on a path must not run into: its rear ``[T]`` (m of the path's arc length), speed ``[T]``
    (m/s) and ``active [T]``. A crossing walker/cyclist also has ``t_in`` (first frame it comes near the path) and
    ``clear_s`` (arc length a driver's rear must pass to be clear of it); a driver who can pass clear of it
    ``PASS_MARGIN_S`` before ``t_in`` does not yield to it."""

    rear: np.ndarray
    speed: np.ndarray
    active: np.ndarray
    t_in: int | None = None
    clear_s: float = 0.0


@dataclass
class _Road:
    """Map layers (local frame) plus the drivable paths: ``paths[0]`` is the ego route; ``tags`` name each path
    ``route`` | ``same`` (other lanes of the ego's direction) | ``oncoming`` | ``cross``."""

    boundary: list[np.ndarray]
    divider: list[np.ndarray]
    lanes: list[np.ndarray]
    drivable: np.ndarray
    paths: list[_Path]
    tags: list[str]
    v_road: float
    ego_s0: float
    crossings: list[tuple[np.ndarray, np.ndarray]]  # candidate VRU crossing lines (start, end)
    parking: list[tuple[_Path, float]] = field(default_factory=list)  # (kerb-parallel line, yaw offset)
    stop_s: float | None = None  # arc length of the junction stop line on paths entering from the ego's arm
    entering: list[int] = field(default_factory=list)  # paths that enter the junction through the ego's arm


@dataclass
class _Track:
    """One agent: category, size (L, W, H), centre ``xy [T, 2]``, yaw ``[T]``, ``valid [T]`` and box polygons."""

    category: str
    size: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    valid: np.ndarray
    polys: np.ndarray = field(init=False)

    def __post_init__(self):
        polys = _box_polygons(self.xy, self.yaw, self.size[0], self.size[1])
        self.polys = np.where(self.valid, polys, None)


# ----------------------------------------------------------------------------------------------- geometry helpers
def _resample(points: np.ndarray, step: float) -> np.ndarray:
    """Resample a polyline ``[N, 2]`` at uniform arc-length spacing <= ``step`` (m), keeping both ends."""
    points = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    points = points[np.concatenate([[True], seg > 1e-9])]
    s = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    t = np.linspace(0.0, s[-1], max(int(np.ceil(s[-1] / step)), 1) + 1)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=-1)


def _offset(points: np.ndarray, d: float) -> np.ndarray:
    """The polyline ``[N, 2]`` shifted ``d`` metres along its left normal (negative: to the right)."""
    tangent = np.gradient(points, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return points + d * np.stack([-tangent[:, 1], tangent[:, 0]], axis=-1)


def _box_polygons(xy: np.ndarray, yaw: np.ndarray, length: float, width: float) -> np.ndarray:
    xyyaw = np.concatenate([xy, np.asarray(yaw)[..., None]], axis=-1)  # (..., 3)
    return shapely.polygons(box_corners(xyyaw, length, width))


def _reference(length: float, knots_s: Sequence[float], knots_k: Sequence[float]) -> np.ndarray:
    """Reference path ``[N, 2]`` from a piecewise-linear curvature profile (clothoid ramps between arcs)."""
    s = np.arange(0.0, length + MAP_STEP_M / 2, MAP_STEP_M)
    k = np.interp(s, knots_s, knots_k)
    theta = np.concatenate([[0.0], np.cumsum((k[1:] + k[:-1]) / 2 * MAP_STEP_M)])
    mid = (theta[1:] + theta[:-1]) / 2
    steps = np.stack([np.cos(mid), np.sin(mid)], axis=-1) * MAP_STEP_M
    return np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)])


def _ring(parts: list[np.ndarray]) -> np.ndarray:
    """Closed ring ``[N, 2]`` (first point repeated last) through the polylines in order, densified to <= 1 m."""
    ring = np.concatenate(parts + [parts[0][:1]])
    return shapely.get_coordinates(shapely.segmentize(shapely.LineString(ring), 1.0))


def _lane_triplet(center: np.ndarray, width: float) -> list[np.ndarray]:
    return [center, _offset(center, width / 2), _offset(center, -width / 2)]


# ------------------------------------------------------------------------------------------------------ road types
def _single_road(kind: str, hard: bool, rng: np.random.Generator, length: float) -> _Road:
    """A road along one reference path with ``n`` lanes each way (forward lanes on the right, right-hand traffic)."""
    narrow = kind == "narrow"
    n = 1 if narrow else int(rng.integers(1, 4))
    w = rng.uniform(2.7, 2.95) if narrow else rng.uniform(3.2, 3.7)
    start = rng.uniform(70.0, 170.0)
    ramp = rng.uniform(15.0, 35.0)
    sign = rng.choice([-1.0, 1.0])
    if kind == "curve" or (narrow and rng.random() < 0.5):
        radius = rng.uniform(35.0, 110.0) if kind == "curve" else rng.uniform(60.0, 150.0)
        arc = radius * rng.uniform(0.6, 1.7)
        knots_s = [0, start, start + ramp, start + ramp + arc, start + 2 * ramp + arc]
        knots_k = [0, 0, sign / radius, sign / radius, 0]
    elif kind == "scurve":
        radius, arc = rng.uniform(45.0, 110.0), rng.uniform(25.0, 70.0)
        s1 = start + ramp + arc
        knots_s = [0, start, start + ramp, s1, s1 + 2 * ramp, s1 + 2 * ramp + arc, s1 + 3 * ramp + arc]
        knots_k = [0, 0, sign / radius, sign / radius, -sign / radius, -sign / radius, 0]
    else:
        knots_s, knots_k = [0.0, length], [0.0, 0.0]
    ref = _reference(length, knots_s, knots_k)
    park_right = rng.random() < (0.95 if narrow else 0.25)
    park_left = narrow and rng.random() < (0.7 if hard else 0.4)
    strip = 2.3
    extra_r = strip if park_right else rng.uniform(0.3, 1.0)
    extra_l = strip if park_left else rng.uniform(0.3, 1.0)
    right, left = _offset(ref, -(n * w + extra_r)), _offset(ref, n * w + extra_l)
    forward = [_offset(ref, -(i + 0.5) * w) for i in range(n)]
    backward = [_offset(ref, (j + 0.5) * w)[::-1] for j in range(n)]
    divider = [_offset(ref, k * w) for k in range(-(n - 1), n)]
    divider += [_offset(ref, -n * w)] if park_right else []
    divider += [_offset(ref, n * w)] if park_left else []
    ego_lane = int(rng.integers(0, n))
    paths = [_Path(forward[ego_lane])] + [_Path(p) for i, p in enumerate(forward) if i != ego_lane]
    paths += [_Path(p) for p in backward]
    tags = ["route"] + ["same"] * (n - 1) + ["oncoming"] * n
    lanes = [_lane_triplet(c, w) for c in forward + backward]
    crossings = []
    ref_path = _Path(ref)
    for s_c in np.arange(20.0, length - 20.0, 4.0):
        p, yaw = ref_path.pose(np.array(s_c))
        beta = rng.uniform(-0.25, 0.25)
        d = np.array([-np.sin(yaw + beta), np.cos(yaw + beta)])
        a, b = p + (n * w + extra_l + 2.5) / np.cos(beta) * d, p - (n * w + extra_r + 2.5) / np.cos(beta) * d
        crossings.append((a, b) if rng.random() < 0.5 else (b, a))
    parking = []
    if park_right:
        parking.append((_Path(_offset(ref, -(n * w + strip) + 1.175)), 0.0))
    if park_left:
        parking.append((_Path(_offset(ref, n * w + strip - 1.175)), np.pi))
    v_road = rng.uniform(6.0, 8.5) if narrow else rng.uniform(10.0, 14.0)
    return _Road(boundary=[right, left], divider=divider, lanes=lanes,
                 drivable=_ring([right, left[::-1]]), paths=paths, tags=tags, v_road=v_road,
                 ego_s0=50.0, crossings=crossings, parking=parking)


def _bezier(p0: np.ndarray, h0: np.ndarray, p1: np.ndarray, h1: np.ndarray) -> np.ndarray:
    """Cubic Hermite connector from ``p0`` heading ``h0`` to ``p1`` heading ``h1`` (unit vectors); handles of
    0.5523 x the travel along each heading, so a square 90-degree turn approximates a circular arc."""
    delta = p1 - p0
    c0 = p0 + 0.5523 * abs(delta @ h0) * h0
    c1 = p1 - 0.5523 * abs(delta @ h1) * h1
    t = np.linspace(0.0, 1.0, 200)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def _junction_road(kind: str, rng: np.random.Generator, approach: float, exit_len: float) -> _Road:
    """A 4-way (``xjunction``) or T (``tjunction``) crossing centred at the origin; the ego arrives from -x (arm W)
    and goes straight (to E) or turns left (to N) / right (to S). Arms: E 0, N pi/2, W pi, S -pi/2 (rad)."""
    n = int(rng.integers(1, 4))
    w, sh, r = rng.uniform(3.2, 3.6), rng.uniform(0.3, 1.0), rng.uniform(4.0, 9.0)
    h = n * w + sh
    c = h + r  # lanes end where the corner fillets start
    angles = {"E": 0.0, "N": np.pi / 2, "W": np.pi, "S": -np.pi / 2}
    present = ["E", "N", "W", "S"] if kind == "xjunction" else ["E", str(rng.choice(["N", "S"])), "W"]
    turns = [m for m, arm in (("left", "N"), ("right", "S")) if arm in present]
    maneuver = str(rng.choice(["straight"] + turns))
    exit_arm = {"straight": "E", "left": "N", "right": "S"}[maneuver]
    ego_in = {"straight": int(rng.integers(0, n)), "left": 0, "right": n - 1}[maneuver]
    arm_len = {a: c + 90.0 for a in present}
    arm_len["W"], arm_len[exit_arm] = c + approach, c + exit_len
    u = {a: np.array([np.cos(angles[a]), np.sin(angles[a])]) for a in present}
    nrm = {a: np.array([-u[a][1], u[a][0]]) for a in present}

    def arm_line(a: str, t0: float, t1: float, lateral: float) -> np.ndarray:
        t = np.linspace(t0, t1, max(int(abs(t1 - t0) / MAP_STEP_M), 1) + 1)[:, None]
        return t * u[a] + lateral * nrm[a]

    def inbound(a: str, i: int) -> np.ndarray:
        return arm_line(a, arm_len[a], c, (i + 0.5) * w)

    def outbound(a: str, j: int) -> np.ndarray:
        return arm_line(a, c, arm_len[a], -(j + 0.5) * w)

    def connector(a: str, i: int, b: str, j: int) -> np.ndarray:
        p0, p1 = inbound(a, i)[-1], outbound(b, j)[0]
        if np.allclose(u[a], -u[b]):
            return np.stack([p0, p1])
        return _bezier(p0, -u[a], p1, u[b])

    opposite = {"E": "W", "W": "E", "N": "S", "S": "N"}
    movements = [(a, i, opposite[a], i) for a in present if opposite[a] in present for i in range(n)]
    side = [a for a in ("N", "S") if a in present and opposite[a] not in present]
    for a in side:  # out of the side road of a T: right turn from the outer lane, left turn from the inner one
        right_to, left_to = ("W", "E") if a == "N" else ("E", "W")
        movements += [(a, n - 1, right_to, n - 1), (a, 0, left_to, 0)]
    ego_move = ("W", ego_in, exit_arm, ego_in)
    if ego_move not in movements:
        movements.append(ego_move)

    def move_path(m: tuple[str, int, str, int]) -> _Path:
        a, i, b, j = m
        return _Path(np.concatenate([inbound(a, i), connector(a, i, b, j), outbound(b, j)]))

    paths, tags, entering = [move_path(ego_move)], ["route"], [0]
    for m in movements:
        if m == ego_move or (m[0] == "W" and m[1] == ego_in):
            continue  # the ego's own inbound lane carries only the route
        tag = "same" if m[0] == "W" else "oncoming" if m[0] == "E" else "cross"
        if tag == "same":
            entering.append(len(paths))
        paths.append(move_path(m))
        tags.append(tag)
    lanes = [_lane_triplet(_resample(line, MAP_STEP_M), w) for a in present for k in range(n)
             for line in (inbound(a, k), outbound(a, k))]
    lanes += [_lane_triplet(_resample(connector(*m), MAP_STEP_M), w) for m in movements]
    divider = [arm_line(a, c, arm_len[a], k * w) for a in present for k in range(-(n - 1), n)]
    order = sorted(present, key=lambda a: angles[a] % (2 * np.pi))
    boundary = []
    for a, b in zip(order, order[1:] + order[:1], strict=True):
        if np.isclose((angles[b] - angles[a]) % (2 * np.pi), np.pi / 2):
            center = c * u[a] + c * nrm[a]
            phi = np.linspace(angles[a] - np.pi / 2, angles[a] - np.pi, 40)[:, None]
            fillet = center + r * np.concatenate([np.cos(phi), np.sin(phi)], axis=1)
            boundary.append(np.concatenate([arm_line(a, arm_len[a], c, h), fillet, arm_line(b, c, arm_len[b], -h)]))
        else:  # the straight kerb opposite a T's side road
            boundary.append(np.stack([arm_len[a] * u[a] + h * nrm[a], arm_len[b] * u[b] - h * nrm[b]]))
    boundary = [_resample(line, MAP_STEP_M) for line in boundary]
    crossings = []
    for a in present:
        for t in [c + rng.uniform(1.5, 3.5)] + list(rng.uniform(c + 8.0, arm_len[a] - 5.0, 3)):
            p0, p1 = t * u[a] + (h + 2.5) * nrm[a], t * u[a] - (h + 2.5) * nrm[a]
            crossings.append((p0, p1) if rng.random() < 0.5 else (p1, p0))
    return _Road(boundary=boundary, divider=divider, lanes=lanes, drivable=_ring(boundary), paths=paths, tags=tags,
                 v_road=rng.uniform(10.0, 13.0), ego_s0=50.0, crossings=crossings, stop_s=arm_len["W"] - c,
                 entering=entering)


# ---------------------------------------------------------------------------------------------------- kinematics
def _idm_drive(path: _Path, s_init: float, v_init: float, v_des: np.ndarray, length: float, p: _IDM,
               obstacles: list[_Obstacle], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Simulate one IDM driver along ``path`` (Treiber et al. 2000): acceleration
    ``a [1 - (v / v_free)^4 - (s* / gap)^2]`` with ``s* = s0 + v th + v dv / (2 sqrt(a b))``, clipped to
    ``[-b_max, a]``; ``v_free = min(v_des[t], path.v_env(s))``. Obstacles not ahead of the front at t = 0 are
    ignored. Returns the centre arc length ``s [T]`` (m) and speed ``v [T]`` (m/s), from ``_idm_kernel``."""
    T, half = len(v_des), length / 2
    ahead = [o for o in obstacles if o.rear[0] > s_init + half]
    rear, speed, active = (np.array([getattr(o, name)[:T] for o in ahead], dtype=dtype).reshape(len(ahead), T)
                           for name, dtype in (("rear", np.float64), ("speed", np.float64), ("active", np.bool_)))
    return _idm_kernel(_LIBM_POW, float(s_init), float(v_init), np.asarray(v_des, dtype=np.float64), float(half),
                       p.a, p.b_max, p.th, p.s0, 2 * math.sqrt(p.a * p.b), rear, speed, active,
                       np.asarray(path.v_env, dtype=np.float64), float(path.step), float(dt))


#: The C ``pow`` that Python's ``float ** float`` calls, handed to ``_idm_kernel`` as an argument (an opaque pointer
#: the compiler cannot rewrite into multiplications, and which keeps the kernel cacheable): bit-equal powers.
_LIBM_POW = ctypes.CFUNCTYPE(ctypes.c_double, ctypes.c_double, ctypes.c_double)(
    ("pow", ctypes.CDLL(ctypes.util.find_library("m"))))


@numba.njit(cache=True)
def _idm_kernel(pow_, s: float, v: float, v_des: np.ndarray, half: float, a: float, b_max: float, th: float, s0: float,
                root: float, rear: np.ndarray, speed: np.ndarray, active: np.ndarray, env: np.ndarray, step: float,
                dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``_idm_drive``'s time loop, compiled: obstacles ``rear / speed / active [O, T]``, the path's speed envelope
    ``env [N]`` every ``step`` m, ``root = 2 sqrt(a b)``, ``pow_`` the C ``pow`` (``_LIBM_POW``); the operations and
    their order are those of the Python loop it replaced (``min`` / ``max`` keep Python's choice among equals), so
    the scenes are bit-identical."""
    T, last = len(v_des), len(env) - 1
    s_out, v_out = np.empty(T), np.empty(T)
    s_out[0], v_out[0] = s, v
    for t in range(T - 1):
        front = s + half
        gap, v_lead = math.inf, 0.0
        for o in range(rear.shape[0]):
            if active[o, t] and rear[o, t] > front - 3.0 and rear[o, t] - front < gap:
                gap, v_lead = rear[o, t] - front, speed[o, t]
        cell = int(s / step)
        cell = 0 if 0 > cell else cell
        cell = last if last < cell else cell
        v_free = env[cell] if env[cell] < v_des[t] else v_des[t]
        v_free = 0.01 if 0.01 > v_free else v_free
        acc = a * (1.0 - pow_(v / v_free, 4.0))
        if gap < math.inf:
            term = v * th + v * (v - v_lead) / root
            s_star = s0 + (term if term > 0.0 else 0.0)
            acc -= a * pow_(s_star / (0.05 if 0.05 > gap else gap), 2.0)
        acc = -b_max if -b_max > acc else acc
        acc = a if a < acc else acc
        v_new = v + acc * dt
        v_new = 0.0 if 0.0 > v_new else v_new
        s += 0.5 * (v + v_new) * dt
        v = v_new
        s_out[t + 1], v_out[t + 1] = s, v
    return s_out, v_out


def _drive(path: _Path, s_init: float, v_init: float, v_des: np.ndarray, length: float, p: _IDM,
           obstacles: list[_Obstacle], dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``_idm_drive`` with gap acceptance at crossings: each crossing obstacle (nearest first) is dropped if the
    driver, not yielding to it, gets its rear past ``clear_s`` at least ``PASS_MARGIN_S`` before ``t_in``."""
    kept = list(obstacles)
    s, v = _idm_drive(path, s_init, v_init, v_des, length, p, kept, dt)
    for ob in sorted((o for o in obstacles if o.t_in is not None), key=lambda o: o.clear_s):
        trial = [o for o in kept if o is not ob]
        s_try, v_try = _idm_drive(path, s_init, v_init, v_des, length, p, trial, dt)
        passed = np.flatnonzero(s_try - length / 2 > ob.clear_s)
        if len(passed) and passed[0] * dt <= ob.t_in * dt - PASS_MARGIN_S:
            kept, s, v = trial, s_try, v_try
    return s, v


def _walk(t: np.ndarray, t_go: float, speed: float, accel: float) -> np.ndarray:
    """Arc length ``[T]`` (m) of a walker standing until ``t_go`` (s), then accelerating at ``accel`` to ``speed``."""
    tau = np.maximum(t - t_go, 0.0)
    ramp = speed / accel
    return np.where(tau < ramp, 0.5 * accel * tau**2, 0.5 * accel * ramp**2 + speed * (tau - ramp))


def _speed_profile(T: int, dt: float, v_cruise: float, rng: np.random.Generator, brake: bool, hard: bool) -> np.ndarray:
    """Desired speed ``[T]`` (m/s): cruise, optionally one braking event (ramp down, hold, recover at 1 m/s^2)."""
    v = np.full(T, v_cruise)
    if brake:
        t = np.arange(T) * dt
        t_b, hold = rng.uniform(2.0, 0.6 * T * dt), rng.uniform(1.5, 5.0)
        v_low = 0.0 if rng.random() < (0.15 if hard else 0.05) else v_cruise * rng.uniform(0.25, 0.6)
        rate = rng.uniform(2.5, 4.0) if hard else rng.uniform(1.5, 3.0)
        t_low = t_b + (v_cruise - v_low) / rate
        down = v_cruise - rate * (t - t_b)
        up = v_low + 1.0 * (t - t_low - hold)
        v = np.clip(np.where(t < t_low + hold, down, up), v_low, v_cruise)
    return v


# ------------------------------------------------------------------------------------------------- scene builder
def _size(category: str, rng: np.random.Generator) -> np.ndarray:
    lo, hi = _SIZE_RANGE[category]
    return rng.uniform(lo, hi)


def _idm_params(category: str, rng: np.random.Generator) -> _IDM:
    if category in ("truck", "bus"):
        return _IDM(a=rng.uniform(0.8, 1.3), b=2.0, th=rng.uniform(1.5, 2.2), s0=3.0, b_max=5.0)
    if category == "cyclist":
        return _IDM(a=1.0, b=1.5, th=1.2, s0=2.0, b_max=3.0)
    return _IDM(a=rng.uniform(1.2, 2.2), b=2.0, th=rng.uniform(1.0, 1.8), s0=rng.uniform(2.0, 3.0), b_max=6.0)


class _Builder:
    """Assembles one scene attempt: road, yielded crossings, lead, expert, then admitted traffic."""

    def __init__(self, road: _Road, rng: np.random.Generator, T: int, frame_rate: float, hard: bool):
        self.road, self.rng, self.T, self.hard = road, rng, T, hard
        self.rate, self.dt = frame_rate, 1.0 / frame_rate
        self.t = np.arange(T) / frame_rate
        self.tracks: list[_Track] = []
        self.obstacles: list[list[_Obstacle]] = [[] for _ in road.paths]
        self.ego: _Track | None = None
        self.ego_s = np.zeros(T)

    # --- agents ------------------------------------------------------------------------------------------------
    def _lane_track(self, category: str, size: np.ndarray, path: _Path, s: np.ndarray) -> _Track:
        xy, yaw = path.pose(s)
        return _Track(category, size, xy, yaw, (s >= 0.0) & (s <= path.length))

    def _vru(self, category: str, line: tuple[np.ndarray, np.ndarray], t_go: float, waits: bool) -> tuple[_Track, _Path]:
        path = _Path(np.stack(line))
        size = _size(category, self.rng)
        speed = self.rng.uniform(1.0, 1.8) if category == "pedestrian" else self.rng.uniform(3.0, 5.0)
        accel = (1.0 if category == "pedestrian" else 1.5) if waits else 1e3
        s = _walk(self.t, t_go, speed, accel)
        appear = t_go - self.rng.uniform(0.0, 4.0) if waits else t_go
        xy, yaw = path.pose(s)
        return _Track(category, size, xy, yaw, (self.t >= appear) & (s <= path.length)), path

    def _clear_of(self, track: _Track, other: _Track, margin: float) -> bool:
        both = track.valid & other.valid
        reach = (np.hypot(*track.size[:2]) + np.hypot(*other.size[:2])) / 2 + margin
        close = both & (np.linalg.norm(track.xy - other.xy, axis=1) < reach)
        return not close.any() or bool(np.all(shapely.distance(track.polys[close], other.polys[close]) >= margin))

    def admit(self, track: _Track) -> bool:
        """Keep ``track`` if it clears the expert and every admitted agent (module doc: safety)."""
        if self.ego is not None and not self._clear_of(track, self.ego, ADMIT_CLEARANCE_M):
            return False
        if not all(self._clear_of(track, other, AGENT_GAP_M) for other in self.tracks):
            return False
        self.tracks.append(track)
        return True

    def _add_crossing_obstacles(self, track: _Track, vru_path: _Path, skip_route: bool) -> None:
        """Make every vehicle whose path the walker/cyclist crosses yield to it: a standing obstacle just before
        the crossing point, active until the agent is >= 2.1 m from that part of the path."""
        for k, path in enumerate(self.road.paths):
            if skip_route and k == 0:
                continue
            hit = shapely.get_coordinates(path.line.intersection(vru_path.line))
            if len(hit) == 0:
                continue
            s_int = float(min(path.line.project(shapely.Point(p)) for p in hit))
            piece = substring(path.line, max(s_int - 6.0, 0.0), min(s_int + 6.0, path.length))
            near = np.nan_to_num(shapely.distance(piece, track.polys), nan=np.inf) < 2.1
            if near.any():
                frames = np.flatnonzero(near)
                self.obstacles[k].append(_Obstacle(np.full(self.T, s_int - 1.0), np.zeros(self.T),
                                                   np.arange(self.T) <= frames[-1], int(frames[0]), s_int + 1.5))

    def _crossing_on_route(self, lo: float, hi: float) -> tuple[tuple[np.ndarray, np.ndarray], float, float] | None:
        """A candidate crossing line whose intersection with the ego route lies ``lo..hi`` m ahead of the ego, the
        intersection's arc length on the route and its distance from the crossing's start (m)."""
        route = self.road.paths[0]
        for _ in range(30):
            line = self.road.crossings[int(self.rng.integers(len(self.road.crossings)))]
            hit = shapely.get_coordinates(route.line.intersection(shapely.LineString(np.stack(line))))
            if len(hit):
                s_int = float(route.line.project(shapely.Point(hit[0])))
                if lo <= s_int - self.road.ego_s0 <= hi:
                    return line, s_int, float(np.linalg.norm(hit[0] - line[0]))
        return None

    # --- scenario ----------------------------------------------------------------------------------------------
    def build(self) -> Scene | None:
        rng, road, T, dt, hard = self.rng, self.road, self.T, self.dt, self.hard
        route = road.paths[0]
        ego_p = _IDM(a=rng.uniform(1.2, 1.8), b=2.0, th=1.4, s0=2.5, b_max=6.0)
        v_ego_des = min(road.v_road * rng.uniform(0.9, 1.05), 15.0)
        v0 = 0.0 if rng.random() < 0.03 else v_ego_des * rng.uniform(0.6, 1.0)
        v0 = min(v0, float(np.interp(road.ego_s0, route.s, route.v_env)))
        # Yielded crossings: walkers/cyclists ahead on the route that start before the ego arrives.
        for _ in range(1 + int(rng.random() < 0.3) if hard else int(rng.random() < 0.35)):
            b_plan = 3.5 if hard else 2.0
            lo = v0**2 / (2 * b_plan) + (6.0 if hard else 12.0)
            found = self._crossing_on_route(lo, lo + (40.0 if hard else 110.0))
            if found is None:
                continue
            line, s_int, d_int = found
            category = "pedestrian" if rng.random() < 0.75 else "cyclist"
            speed_guess = 1.4 if category == "pedestrian" else 4.0
            t_arrive = (s_int - road.ego_s0) / max(v0, 4.0)  # enter the ego lane about when the ego arrives
            t_go = t_arrive - (d_int - 2.0) / speed_guess + (rng.uniform(-1.0, 0.5) if hard else rng.uniform(-2.5, 0.5))
            track, vru_path = self._vru(category, line, max(t_go, 0.0), waits=True)
            if not self.admit(track):
                return None
            self._add_crossing_obstacles(track, vru_path, skip_route=False)
        if road.stop_s is not None and rng.random() < 0.2:  # red light at the junction
            t_release = (road.stop_s - road.ego_s0) / max(v0, 4.0) + rng.uniform(2.0, 9.0)
            active = self.t < t_release
            for k in road.entering:
                self.obstacles[k].append(_Obstacle(np.full(T, road.stop_s), np.zeros(T), active))
        # Lead vehicle on the route (it yields to the same crossings and stop line).
        if rng.random() < (0.9 if hard else 0.7):
            category = "cyclist" if rng.random() < 0.12 else str(rng.choice(_VEHICLES[:3], p=[0.8, 0.12, 0.08]))
            size, p = _size(category, rng), _idm_params(category, rng)
            cruise = rng.uniform(3.5, 6.0) if category == "cyclist" else v_ego_des * rng.uniform(0.7, 1.0)
            v_lead0 = min(cruise, v0 * rng.uniform(0.9, 1.1) + 0.5)
            gap = ego_p.s0 + v0 * ego_p.th + (rng.uniform(0.0, 8.0) if hard else rng.uniform(3.0, 30.0))
            s_lead0 = road.ego_s0 + EGO_SIZE[0] / 2 + gap + size[0] / 2
            v_des = _speed_profile(T, dt, cruise, rng, brake=rng.random() < (0.9 if hard else 0.6), hard=hard)
            s, _ = _drive(route, s_lead0, v_lead0, v_des, size[0], p, self.obstacles[0], dt)
            lead = self._lane_track(category, size, route, s)
            if not self.admit(lead):
                return None
            self.obstacles[0].append(_Obstacle(s - size[0] / 2, np.gradient(s, dt), lead.valid))
        # The expert.
        s_ego, v_ego = _drive(route, road.ego_s0, v0, np.full(T, v_ego_des), EGO_SIZE[0], ego_p, self.obstacles[0], dt)
        if s_ego[-1] + 40.0 > route.length:
            return None
        ego = self._lane_track("car", np.array(EGO_SIZE), route, s_ego)
        boundary = shapely.MultiLineString(road.boundary)
        if np.min(shapely.distance(ego.polys, boundary)) < MIN_CLEARANCE_M:
            return None
        if not all(self._clear_of(tr, ego, ADMIT_CLEARANCE_M) for tr in self.tracks):
            return None
        self.ego, self.ego_s = ego, s_ego
        if rng.random() < 0.4:  # follower behind the ego, IDM on the ego
            category = str(rng.choice(_VEHICLES[:3], p=[0.85, 0.1, 0.05]))
            size, p = _size(category, rng), _idm_params(category, rng)
            s0 = road.ego_s0 - EGO_SIZE[0] / 2 - size[0] / 2 - p.s0 - v0 * p.th - rng.uniform(2.0, 20.0)
            obstacles = list(self.obstacles[0]) + [_Obstacle(s_ego - EGO_SIZE[0] / 2, v_ego, np.ones(T, bool))]
            s, _ = _drive(route, s0, v0, np.full(T, v_ego_des * rng.uniform(0.9, 1.1)), size[0], p, obstacles, dt)
            self.admit(self._lane_track(category, size, route, s))
        self._walkers_near_ego()
        self._platoons()
        self._parked()
        return self._scene(v_ego)

    def _walkers_near_ego(self) -> None:
        """Crossings the ego does not yield to: timed to pass behind or well ahead of it; other vehicles yield."""
        rng, road = self.rng, self.road
        route = road.paths[0]
        count = int(rng.integers(2, 5)) if self.hard else int(rng.integers(1, 3))
        for _ in range(count):
            for _try in range(6):
                line = road.crossings[int(rng.integers(len(road.crossings)))]
                category = "pedestrian" if rng.random() < 0.7 else "cyclist"
                hit = shapely.get_coordinates(route.line.intersection(shapely.LineString(np.stack(line))))
                close = self.hard and len(hit) and rng.random() < 0.6
                if close:  # reach the ego lane shortly after the ego has passed
                    s_int = float(route.line.project(shapely.Point(hit[0])))
                    passed = np.flatnonzero(self.ego_s - EGO_SIZE[0] / 2 > s_int + 1.0)
                    if len(passed) == 0:
                        continue
                    d_int = float(np.linalg.norm(hit[0] - line[0]))
                    speed_guess = 1.4 if category == "pedestrian" else 4.0
                    t_go = passed[0] * self.dt + rng.uniform(0.0, 1.5) - (d_int - 2.0) / speed_guess
                else:
                    t_go = rng.uniform(-8.0, self.T * self.dt)
                track, vru_path = self._vru(category, line, t_go, waits=False)
                if track.valid.any() and self.admit(track):
                    self._add_crossing_obstacles(track, vru_path, skip_route=True)
                    break

    def _platoons(self) -> None:
        """IDM platoons on every non-route lane: same direction near the ego, oncoming and cross traffic."""
        rng, road, T, dt = self.rng, self.road, self.T, self.dt
        for k in range(1, len(road.paths)):
            path, tag = road.paths[k], road.tags[k]
            count = int(rng.integers(1, 5)) if self.hard else int(rng.integers(0, 3))
            if count == 0:
                continue
            for _try in range(3):
                if tag == "same":
                    s_head = road.ego_s0 + rng.uniform(-20.0, 70.0)
                else:
                    s_head = rng.uniform(-60.0, 0.8 * path.length)
                v_cruise = min(road.v_road * rng.uniform(0.8, 1.1), 15.0)
                obstacles = list(self.obstacles[k])
                admitted = 0
                s_front, lead_len = s_head, 0.0
                for m in range(count):
                    category = str(rng.choice(_VEHICLES, p=_VEHICLE_P))
                    if road.parking and category in ("truck", "bus") and rng.random() < 0.7:
                        category = "car"
                    size, p = _size(category, rng), _idm_params(category, rng)
                    cruise = rng.uniform(3.5, 6.0) if category == "cyclist" else v_cruise * rng.uniform(0.9, 1.05)
                    v_init = min(cruise, float(np.interp(np.clip(s_front, 0, path.length), path.s, path.v_env)))
                    if m > 0:
                        s_front -= lead_len / 2 + size[0] / 2 + p.s0 + v_init * p.th + rng.uniform(1.0, 15.0)
                    v_des = _speed_profile(T, dt, cruise, rng, brake=rng.random() < 0.3, hard=self.hard)
                    s, _ = _drive(path, s_front, v_init, v_des, size[0], p, obstacles, dt)
                    track = self._lane_track(category, size, path, s)
                    if not track.valid.any() or not self.admit(track):
                        break
                    admitted += 1
                    obstacles.append(_Obstacle(s - size[0] / 2, np.gradient(s, dt), track.valid))
                    lead_len = size[0]
                if admitted:
                    break

    def _parked(self) -> None:
        """Parked cars along the kerb strips near the ego's drive (each admitted against all traffic)."""
        rng, T = self.rng, self.T
        for line, yaw_offset in self.road.parking:
            hi = min(self.ego_s[-1] + 60.0, line.length - 5.0)
            s = max(self.ego_s[0] - 40.0, 5.0)
            while s < hi:
                size = _size("car", rng)
                size[1] = min(size[1], 1.9)
                centre = s + size[0] / 2
                if rng.random() < (0.85 if self.hard else 0.6):
                    xy, yaw = line.pose(np.full(T, centre))
                    self.admit(_Track("car", size, xy, yaw + yaw_offset, np.ones(T, bool)))
                s = centre + size[0] / 2 + (rng.uniform(0.8, 3.0) if self.hard else rng.uniform(1.0, 8.0))

    def _scene(self, v_ego: np.ndarray) -> Scene:
        """Apply a random rigid transform to the local world and pack the canonical ``Scene`` (no id/split)."""
        rng, T = self.rng, self.T
        theta = rng.uniform(-np.pi, np.pi)
        rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        shift = rng.uniform(-300.0, 300.0, 2)

        def to_global(xy: np.ndarray) -> np.ndarray:
            return xy @ rot.T + shift

        ego = self.ego
        yaw = wrap_angle(ego.yaw + theta)
        pose = np.tile(np.eye(4), (T, 1, 1))
        pose[:, 0, 0], pose[:, 0, 1], pose[:, 1, 0], pose[:, 1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
        pose[:, :2, 3] = to_global(ego.xy)
        tracks = self.tracks
        agent_pose = np.zeros((len(tracks), T, 4))
        for a, tr in enumerate(tracks):
            agent_pose[a, :, :2] = to_global(tr.xy)
            agent_pose[a, :, 2] = tr.size[2] / 2
            agent_pose[a, :, 3] = wrap_angle(tr.yaw + theta)
        keyframe = np.arange(T) % max(int(round(self.rate / 2.0)), 1) == 0
        lanes = self.road.lanes
        layers = {
            "boundary": self.road.boundary, "divider": self.road.divider, "drivable": [self.road.drivable],
            "lane_centerline": [lane[0] for lane in lanes], "lane_left": [lane[1] for lane in lanes],
            "lane_right": [lane[2] for lane in lanes],
        }
        xyyaw = np.stack([pose[:, 0, 3], pose[:, 1, 3], yaw], axis=-1)
        return Scene(
            scene_id="", split="train", source="synthetic", frame_rate=self.rate, timestamps=self.t,
            ego_pose=pose, ego_size=np.array(EGO_SIZE, dtype=np.float32),
            command=driving_commands(xyyaw, self.rate),
            agent_id=np.array([f"a{a:03d}" for a in range(len(tracks))], dtype=str),
            agent_category=np.array([tr.category for tr in tracks], dtype=str),
            agent_size=np.array([tr.size for tr in tracks], dtype=np.float32).reshape(-1, 3),
            agent_pose=agent_pose, agent_valid=np.array([tr.valid for tr in tracks], dtype=bool).reshape(-1, T),
            agent_keyframe=np.tile(keyframe, (len(tracks), 1)),
            map={k: Polylines.from_list([to_global(line) for line in v]) for k, v in layers.items()},
        )


# ------------------------------------------------------------------------------------------------------ public API
def _weyl(seed: int, index: int, alpha: float, salt: int) -> float:
    phase = np.random.default_rng([seed, salt]).random()
    return float((phase + index * alpha) % 1.0)


def scene_kind(seed: int, index: int) -> tuple[str, bool]:
    """Road type (one of ``ROAD_TYPES``) and hard flag of scene ``index`` under ``seed`` (independent of the
    number of scenes generated; ~``HARD_FRACTION`` of indices are hard)."""
    road = ROAD_TYPES[int(_weyl(seed, index, _ALPHA_ROAD, 1) * len(ROAD_TYPES))]
    return road, _weyl(seed, index, _ALPHA_HARD, 2) < HARD_FRACTION


def scene_split(seed: int, index: int, split_fractions: Sequence[float] = (0.8, 0.1, 0.1)) -> str:
    """Split of scene ``index``: a Weyl sequence on the golden ratio cut at the cumulative fractions (train, val,
    test); any 21 consecutive indices hold every split whose fraction is >= 0.056."""
    fractions = _check_fractions(split_fractions)
    u = _weyl(seed, index, _ALPHA_SPLIT, 0)
    return SPLITS[min(int(np.searchsorted(np.cumsum(fractions), u, side="right")), len(SPLITS) - 1)]


def scene_id(seed: int, index: int) -> str:
    road, hard = scene_kind(seed, index)
    return f"synth-s{seed}-{index:05d}-{road}-{'hard' if hard else 'easy'}"


def parse_scene_id(scene_id: str) -> dict:
    """``{"seed", "index", "road", "hard"}`` from a synthetic scene id; ValueError if it is not one."""
    m = SCENE_ID_RE.match(scene_id)
    if m is None or m["road"] not in ROAD_TYPES:
        raise ValueError(f"scene_id {scene_id!r} is not a synthetic scene id (synth-s<seed>-<index>-<road>-easy|hard,"
                         f" road one of {ROAD_TYPES})")
    return dict(seed=int(m["seed"]), index=int(m["index"]), road=m["road"], hard=m["level"] == "hard")


def is_hard(scene_id: str) -> bool:
    """Whether a synthetic scene is hard (encoded in its id, e.g. ``synth-s0-00012-narrow-hard``)."""
    return parse_scene_id(scene_id)["hard"]


def _check_fractions(split_fractions: Sequence[float]) -> np.ndarray:
    fractions = np.asarray(split_fractions, dtype=np.float64)
    if fractions.shape != (3,) or np.any(fractions < 0) or not np.isclose(fractions.sum(), 1.0):
        raise ValueError(f"split_fractions must be 3 non-negative numbers (train, val, test) summing to 1, got "
                         f"{list(split_fractions)}")
    return fractions


def _check_common(seed: int, duration_s: float) -> None:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not duration_s >= MIN_DURATION_S:
        raise ValueError(f"duration_s must be >= {MIN_DURATION_S} s, got {duration_s}")


def generate_scene(seed: int, index: int, split: str, duration_s: float = 20.0, frame_rate: float = FRAME_RATE) -> Scene:
    """One synthetic scene, deterministic in ``(seed, index)``; ``duration_s`` (s) at ``frame_rate`` (Hz) gives
    ``T = round(duration_s * frame_rate)`` frames. Attempts use sub-seeds ``(seed, index, attempt)`` until the
    expert is safe (module doc); RuntimeError if none of ``MAX_ATTEMPTS`` is."""
    _check_common(seed, duration_s)
    if not isinstance(index, (int, np.integer)) or index < 0:
        raise ValueError(f"index must be a non-negative integer, got {index!r}")
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    if not (np.isfinite(frame_rate) and frame_rate >= 2.0):
        raise ValueError(f"frame_rate must be a finite number >= 2 Hz, got {frame_rate}")
    road_type, hard = scene_kind(seed, index)
    T = int(round(duration_s * frame_rate))
    travel = 15.0 * duration_s + 150.0
    for attempt in range(MAX_ATTEMPTS):
        rng = np.random.default_rng([seed, index, attempt])
        if road_type.endswith("junction"):
            approach = 50.0 + rng.uniform(25.0, 100.0)
            road = _junction_road(road_type, rng, approach, travel)
        else:
            road = _single_road(road_type, hard, rng, 50.0 + travel)
        scene = _Builder(road, rng, T, frame_rate, hard).build()
        if scene is not None:
            scene.scene_id, scene.split = scene_id(seed, index), split
            return scene
    raise RuntimeError(f"no safe expert found for scene {scene_id(seed, index)} in {MAX_ATTEMPTS} attempts")


def generate_dataset(out: str | Path, num_scenes: int, seed: int = 0, duration_s: float = 20.0,
                     split_fractions: Sequence[float] = (0.8, 0.1, 0.1)) -> list[Path]:
    """Write scenes ``0 .. num_scenes-1`` to ``out/scenes/<scene_id>.npz`` and (re)build ``out/index.json``.

    Resumable: a scene whose file exists is not regenerated (its frame count must match ``duration_s``, else
    ValueError). Returns every scene file in index order."""
    _check_common(seed, duration_s)
    fractions = _check_fractions(split_fractions)
    if not isinstance(num_scenes, (int, np.integer)) or num_scenes < 1:
        raise ValueError(f"num_scenes must be a positive integer, got {num_scenes!r}")
    out = Path(out)
    T = int(round(duration_s * FRAME_RATE))
    paths = []
    for index in range(num_scenes):
        path = out / "scenes" / f"{scene_id(seed, index)}.npz"
        if path.is_file():
            with np.load(path, allow_pickle=False) as data:
                if len(data["timestamps"]) != T:
                    raise ValueError(f"{path} has {len(data['timestamps'])} frames, duration_s={duration_s} needs "
                                     f"{T}; generate into a fresh out folder")
        else:
            split = scene_split(seed, index, fractions)
            write_scene(generate_scene(seed, index, split, duration_s, FRAME_RATE), path)
        paths.append(path)
    write_index(out)
    return paths


def generated_mismatch(index: SceneIndex, seed: int, num_scenes: int,
                       split_fractions: Sequence[float] = (0.8, 0.1, 0.1)) -> str | None:
    """Why a generated folder's ``index`` is not scenes ``0 .. num_scenes-1`` of generator ``seed`` cut by
    ``split_fractions`` (each scene id records its seed and index, its split is recomputed), or None if it is."""
    fractions = _check_fractions(split_fractions)
    found = []
    for entry in index.entries:
        try:
            info = parse_scene_id(entry.scene_id)
        except ValueError:
            return f"it holds {entry.scene_id!r}, which is not a generated scene"
        found.append((info["seed"], info["index"], entry.split))
    seeds = sorted({f[0] for f in found})
    if seeds != [seed]:
        return f"it holds scenes of generator seed(s) {seeds}, the config asks for seed {seed}"
    if sorted(f[1] for f in found) != list(range(num_scenes)):
        return f"it holds {len(found)} scenes, the config asks for {num_scenes} (indices 0 .. {num_scenes - 1})"
    wrong = [i for s_, i, split in found if split != scene_split(seed, i, fractions)]
    if wrong:
        return (f"scene {wrong[0]}'s split differs from the config's synthetic_split_fractions {list(fractions)} "
                f"({len(wrong)} scenes)")
    return None


def summarize(out: str | Path) -> str:
    """Human summary of a dataset folder: scenes per split, road types, hard share, agents per category, frames."""
    index = SceneIndex(out)
    if len(index) == 0:
        raise SceneError(f"{Path(out) / 'index.json'}: scenes: the index lists no scenes")
    splits = Counter(e.split for e in index.entries)
    roads, hard, categories, stops = Counter(), 0, Counter(), 0
    for entry in index.entries:
        try:
            info = parse_scene_id(entry.scene_id)
            roads[info["road"]] += 1
            hard += info["hard"]
        except ValueError:
            roads["other"] += 1
        with np.load(index.root / entry.file, allow_pickle=False) as data:
            categories.update(data["agent_category"].tolist())
            xy = data["ego_pose"][:, :2, 3]
            stops += bool(np.min(np.linalg.norm(np.diff(xy, axis=0), axis=1)) * entry.frame_rate < 0.1)
    frames = sum(e.num_frames for e in index.entries)
    n = len(index)
    seconds = sum(e.num_frames / e.frame_rate for e in index.entries)
    lines = [
        f"{n} scenes in {Path(out)}, {frames} frames ({seconds / 60:.1f} min)",
        "splits: " + ", ".join(f"{s} {splits.get(s, 0)}" for s in SPLITS),
        "road types: " + ", ".join(f"{r} {roads[r]}" for r in (*ROAD_TYPES, "other") if roads[r]),
        f"hard scenes: {hard} ({100 * hard / n:.0f}%); scenes with an ego stop: {stops}",
        "agents: " + ", ".join(f"{c} {k} ({k / n:.1f}/scene)" for c, k in sorted(categories.items())),
    ]
    return "\n".join(lines)
