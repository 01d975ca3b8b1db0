"""Dense safety-aware scoring of executed trajectories (paper Sec. 4.3 Eq. 8; App. E; Sec. 5 (evaluation
metrics) for the Driving Score).

All geometry is in the scene's global frame (metres); yaw is counter-clockwise from +x. A trajectory of n
points starting at scene frame ``f`` has its point i (0-based) at scene frame ``f + 1 + i``; frames past the
scene's last frame are clamped to it (the last logged agents and expert pose stand in for the unlogged
future).

Decisions the paper leaves open, taken once here:

* Clearance saturates: phi(d) = 1 for every d >= delta_plus, so only targets within delta_plus of the ego box
  are measured exactly (grid candidates whose circumcircles come within delta_plus, then exact distances on
  those pairs). Reported ``d_obj`` and ``d_lane`` are therefore ``min(true distance, delta_plus)``: equal to a
  brute-force minimum wherever that is below delta_plus, both saturated otherwise.
* Every ego box, agent box and boundary segment is a rectangle or a segment, so contact and distance are
  computed in closed form (``box_box_clearance``, ``box_segment_clearance``: separating axes and corner
  distances) and equal shapely's ``intersects`` and ``distance`` on the same boxes: distances to rounding
  (1e-12 m), contacts exactly (a separation within ``GEOMETRY_TOL`` of 0 is decided by shapely itself, so
  boxes that touch collide). Centering finds the nearest lane centerline and its boundaries by point-segment
  distances on grids within ``LANE_SEARCH_M`` of the ego centre, and with shapely beyond.
* The nuScenes clearance term is the *mean* of q_obj and q_lane, so its weight 2 splits into 1 + 1. This is
  the only choice under which the reward of a safe step equals the paper's Driving Score
  DS = (5 q_prog + 3 q_comf + q_obj + q_lane) / 10: training reward and evaluation metric agree.
* The objects whose clearance is measured are those checked for collision at that frame: valid cars and trucks
  (``EVERY_FRAME_CATEGORIES``) at every frame, valid agents of other categories only where ``agent_keyframe``.
* Progress when the expert stands still (its endpoint within ``STATIONARY_TOL`` of the start) has no direction
  to project on, so progress means staying put: q_prog = clip(1 - |final - start| / e_max, 0, 1) (1 for a
  stationary ego, falling linearly with the distance moved).
* A non-terminal step with no valid reward term (all switched off or unavailable) gets reward 0.
* The ablation switches follow the paper's reward-component ablation (appendix, "More ablation studies"):
  ``use_collision`` is R_col (agent contact is terminal; q_obj enters clearance and the progress gate),
  ``use_lane`` is R_lane (boundary contact is terminal; q_lane enters clearance and the gate), ``use_quality``
  is R_dq (progress, comfort, centering). Measurements (distances, contacts, every q) are reported whatever
  the switches; they change only ``is_terminal``, ``terminal_index`` and ``reward``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import shapely

from roxdrive.geometry import box_corners
from roxdrive.scenes import EVERY_FRAME_CATEGORIES, Scene, SceneError, validate_arrays

#: the expert endpoint counts as "at the start" (no progress direction) within this distance (m).
STATIONARY_TOL = 1e-6
STOPPED_SPEED_MPS = 0.05  # an ego at or below this speed is stopped: its collisions are not at fault (issue rule)
REAR_CONE_DEG = 30.0  # nuPlan / NAVSIM: an agent within 30 deg of the ego's backward axis is behind it
QUALITY_TERMS = ("clearance", "centering")
#: separating-axis gaps (m) within this of 0 are decided by shapely's exact predicates (touching boxes collide)
GEOMETRY_TOL = 1e-9
#: map segments longer than this (m) enter the broad phase as several discs of at most this diameter
SEGMENT_PIECE_M = 4.0
#: centering measures lane centerlines and boundaries on grids within this distance (m) of the ego centre, and
#: with shapely where none lies that near
LANE_SEARCH_M = 4.0
_CORNER_SIGNS = (np.array([1.0, -1.0, -1.0, 1.0]), np.array([1.0, 1.0, -1.0, -1.0]))  # along, across; as box_corners


@dataclass
class ScorerConfig:
    """Knobs of the dense safety-aware scorer; defaults are the paper's nuScenes setting (appendices "More
    Details of Reward Terms" and "More Implementation Details").

    Args:
        c_fail: reward of a terminal step (collision or boundary contact).
        delta_minus: danger threshold of phi (m): clearance at or below it scores 0.
        delta_plus: safe threshold of phi (m): clearance at or above it scores 1; also the search radius for
            clearance, since nothing farther changes the score.
        e_max: progress (m) that earns q_prog = 1.
        dv_max: speed change (m/s) per step that drives q_comf to 0 when sustained over all n steps.
        w_prog: weight of q_prog in Eq. 8.
        w_comf: weight of q_comf.
        w_clear: weight of the quality term: clearance mean(q_obj, q_lane) on nuScenes, centering q_ctr
            in-house.
        quality_term: ``"clearance"`` (nuScenes) or ``"centering"`` (in-house; clearance then only gates
            progress, when ``gate_progress``).
        gate_progress: in-house rule q_prog <- q_prog * min(q_obj, q_lane) over the enabled safety terms.
        centering_radius: a point enters q_ctr only when both boundaries of its nearest lane lie within this
            distance (m) of the ego centre.
        ego_length, ego_width: ego box size (m); ``None`` for both takes the scene's own ``ego_size``.
        ego_shift: the box centre sits this far (m) ahead of the trajectory point along its heading (nuScenes
            0.5 m, following DiffusionDrive / SparseDrive; in-house 0).
        use_collision: ablation switch R_col (see the module docstring).
        use_lane: ablation switch R_lane.
        use_quality: ablation switch R_dq.
        eps: the epsilon of q_ctr's denominator.
    """

    c_fail: float = -5.0
    delta_minus: float = 1.5
    delta_plus: float = 3.0
    e_max: float = 10.0
    dv_max: float = 2.5
    w_prog: float = 5.0
    w_comf: float = 3.0
    w_clear: float = 2.0
    quality_term: Literal["clearance", "centering"] = "clearance"
    gate_progress: bool = False
    centering_radius: float = 12.0
    ego_length: float | None = 4.084
    ego_width: float | None = 1.85
    ego_shift: float = 0.5
    use_collision: bool = True
    use_lane: bool = True
    use_quality: bool = True
    eps: float = 1e-12

    def __post_init__(self) -> None:
        problems = []
        if not np.isfinite(self.c_fail):
            problems.append(f"c_fail must be finite, got {self.c_fail}")
        if not (0 <= self.delta_minus < self.delta_plus < np.inf):
            problems.append(f"need 0 <= delta_minus < delta_plus < inf, got delta_minus={self.delta_minus}, "
                            f"delta_plus={self.delta_plus}")
        for name in ("e_max", "dv_max", "centering_radius", "eps"):
            value = getattr(self, name)
            if not (0 < value < np.inf):
                problems.append(f"{name} must be positive and finite, got {value}")
        for name in ("w_prog", "w_comf", "w_clear"):
            value = getattr(self, name)
            if not (0 <= value < np.inf):
                problems.append(f"{name} must be non-negative and finite, got {value}")
        if self.quality_term not in QUALITY_TERMS:
            problems.append(f"quality_term must be one of {QUALITY_TERMS}, got {self.quality_term!r}")
        if (self.ego_length is None) != (self.ego_width is None):
            problems.append("ego_length and ego_width must both be set or both be None (scene ego_size)")
        elif self.ego_length is not None and not (0 < self.ego_length < np.inf
                                                  and 0 < self.ego_width < np.inf):
            problems.append(f"ego_length and ego_width must be positive, got {self.ego_length}, "
                            f"{self.ego_width}")
        if not np.isfinite(self.ego_shift):
            problems.append(f"ego_shift must be finite, got {self.ego_shift}")
        if problems:
            raise ValueError("invalid ScorerConfig:\n  " + "\n  ".join(problems))

    @classmethod
    def nuscenes(cls, **overrides) -> ScorerConfig:
        """nuScenes: fixed 4.084 x 1.85 m ego box shifted 0.5 m forward, clearance term, ungated progress."""
        return cls(**overrides)

    @classmethod
    def inhouse(cls, **overrides) -> ScorerConfig:
        """In-house: the scene's ego size, no shift, centering term, progress gated by min(q_obj, q_lane)."""
        preset = dict(ego_length=None, ego_width=None, ego_shift=0.0, quality_term="centering",
                      gate_progress=True)
        return cls(**{**preset, **overrides})


@dataclass(frozen=True)
class RewardTerm:
    """One entry of the reward-term registry ``REWARD_TERMS``.

    ``is_flag``: a bool per step (False where a step was not driven) instead of a float64 (NaN there);
    ``logged``: how the GRPO stage's per-update log reduces it over the driven steps (``train/<name>``; None: not
    logged); ``logged_with``: the scorer's ``quality_term`` it is logged with (None: always).
    """

    name: str
    description: str
    is_flag: bool = False
    logged: Literal["mean", "nanmean"] | None = None
    logged_with: str | None = None


#: THE registry of per-step reward terms (Sec. 4.3, Eq. 8): ``SceneScorer.score`` returns one ``[M]`` array of each
#: (``RewardTerms``), the rollout engine records each as ``RolloutRecord.<name> [B, G, L]``, and the GRPO log
#: reduces the ``logged`` ones. A new term is an entry here and a value in ``SceneScorer.score``, nothing else.
REWARD_TERMS: dict[str, RewardTerm] = {term.name: term for term in (
    RewardTerm("reward", "r of Eq. 8, the weighted qualities or c_fail on a terminal step"),
    RewardTerm("q_obj", "object clearance score phi(d_obj)", logged="mean"),
    RewardTerm("q_lane", "lane-boundary clearance score phi(d_lane)", logged="mean"),
    RewardTerm("q_prog", "progress score (gated by min(q_obj, q_lane) in-house)", logged="mean"),
    RewardTerm("q_comf", "comfort score", logged="mean"),
    RewardTerm("q_ctr", "lane-centering score (NaN off-lane or without the centering term)", logged="nanmean",
               logged_with="centering"),
    RewardTerm("d_obj", "object clearance in metres, capped at delta_plus (0 on contact)"),
    RewardTerm("d_lane", "lane-boundary clearance in metres, capped at delta_plus (0 on contact)"),
    RewardTerm("is_collision", "the ego box touched an agent box", is_flag=True),
    RewardTerm("is_lane_violation", "the ego box crossed a drivable-area boundary", is_flag=True),
    RewardTerm("is_terminal", "an enabled contact ended the session (use_collision, use_lane)", is_flag=True),
)}


class RewardTerms:
    """Per-trajectory reward terms: one ``[M]`` array per ``REWARD_TERMS`` entry, read as attributes
    (``terms.q_prog``), and ``terminal_index [M]``, the first trajectory point (0-based) of a terminal contact, -1
    for none.

    ``q_prog`` is the value that enters the reward (gated in-house). ``q_ctr`` is NaN where centering is not
    the quality term or no point had both lane boundaries within ``centering_radius``. ``is_collision`` /
    ``is_lane_violation`` are the geometric contacts; ``is_terminal`` counts only the enabled ones.
    """

    def __init__(self, terminal_index: np.ndarray, **values: np.ndarray):
        missing, extra = REWARD_TERMS.keys() - values.keys(), values.keys() - REWARD_TERMS.keys()
        if missing or extra:
            raise ValueError(f"RewardTerms needs exactly the registered terms (REWARD_TERMS): missing "
                             f"{sorted(missing)}, unregistered {sorted(extra)}")
        self.terminal_index, self.values = terminal_index, values

    def __getattr__(self, name: str) -> np.ndarray:
        values = self.__dict__.get("values")
        if values is not None and name in values:
            return values[name]
        raise AttributeError(f"RewardTerms has no term {name!r}")


def phi(d: np.ndarray | float, delta_minus: float, delta_plus: float) -> np.ndarray:
    """Clearance score clip((d - delta-) / (delta+ - delta-), 0, 1) (Sec. 4.3); ``d [...]`` m -> ``[...]``."""
    if not delta_plus > delta_minus:
        raise ValueError(f"delta_plus must exceed delta_minus, got {delta_plus} <= {delta_minus}")
    return np.clip((np.asarray(d, dtype=np.float64) - delta_minus) / (delta_plus - delta_minus), 0.0, 1.0)


def box_polygons(xyyaw: np.ndarray, length, width, shift: float = 0.0) -> np.ndarray:
    """Oriented boxes as shapely Polygons ``[...]`` (object array); arguments as in ``box_corners``."""
    corners = box_corners(xyyaw, length, width, shift)
    ring = np.concatenate([corners, corners[..., :1, :]], axis=-2).reshape(-1, 5, 2)
    return shapely.polygons(ring).reshape(corners.shape[:-2])


def _flatten(vectors: Sequence, scalars: Sequence) -> tuple[tuple[int, ...], list[np.ndarray], list[np.ndarray]]:
    """The common batch shape ``[...]`` of ``vectors`` (``[..., k]`` each) and ``scalars`` (``[...]`` each),
    and each of them broadcast to it and flattened to ``[N, k]`` / ``[N]``, in float64."""
    vectors = [np.asarray(v, dtype=np.float64) for v in vectors]
    scalars = [np.asarray(v, dtype=np.float64) for v in scalars]
    shape = np.broadcast_shapes(*(v.shape[:-1] for v in vectors), *(v.shape for v in scalars))
    return (shape, [np.broadcast_to(v, (*shape, v.shape[-1])).reshape(-1, v.shape[-1]) for v in vectors],
            [np.broadcast_to(v, shape).reshape(-1) for v in scalars])


class _Boxes(NamedTuple):
    """Oriented boxes, each field ``[N]`` (or a scalar shared by all): centre x, y (m), heading cos, sin, half
    length and half width (m)."""

    x: np.ndarray
    y: np.ndarray
    cos: np.ndarray
    sin: np.ndarray
    half_length: np.ndarray
    half_width: np.ndarray

    def take(self, index: np.ndarray) -> _Boxes:
        return _Boxes(*(v if np.ndim(v) == 0 else v.take(index) for v in self))


class _Segments(NamedTuple):
    """Line segments, each field ``[N]``: start x, y and end x, y (m)."""

    start_x: np.ndarray
    start_y: np.ndarray
    end_x: np.ndarray
    end_y: np.ndarray

    def take(self, index: np.ndarray) -> _Segments:
        return _Segments(*(v.take(index) for v in self))


def _boxes(pose: np.ndarray, length, width, shift: float) -> _Boxes:
    """The ``box_corners`` boxes of ``pose [N, 3]`` (x, y, yaw), ``length``, ``width`` (``[N]`` or scalars, m)
    and ``shift`` (m)."""
    if pose.ndim != 2 or pose.shape[1] != 3:
        raise ValueError(f"xyyaw must have shape [..., 3], got {list(pose.shape)}")
    cos, sin = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    return _Boxes(pose[:, 0] + shift * cos, pose[:, 1] + shift * sin, cos, sin, 0.5 * np.asarray(length),
                  0.5 * np.asarray(width))


def _point_box_sq(x: np.ndarray, y: np.ndarray, half_length: np.ndarray, half_width: np.ndarray) -> np.ndarray:
    """Squared distance ``[...]`` (m^2) from points (x, y) in a box's own frame to the filled box (0 inside)."""
    return (np.square(np.maximum(np.abs(x) - half_length, 0.0))
            + np.square(np.maximum(np.abs(y) - half_width, 0.0)))


def _box_box_gap(a: _Boxes, b: _Boxes) -> tuple[np.ndarray, np.ndarray]:
    """Separating-axis gap and distance ``[N]`` (m) of box pairs (see ``box_box_clearance``); the distance
    holds where the gap is > 0."""
    c, s, hl, hw, ol, ow = a.cos, a.sin, a.half_length, a.half_width, b.half_length, b.half_width
    ox, oy = b.x - a.x, b.y - a.y
    dx, dy = ox * c + oy * s, oy * c - ox * s  # (N,) b's centre in a's frame
    rc, rs = c * b.cos + s * b.sin, c * b.sin - s * b.cos  # (N,) b's heading in a's frame
    du, dv = dx * rc + dy * rs, dy * rc - dx * rs  # (N,) minus a's centre in b's frame
    ac, as_ = np.abs(rc), np.abs(rs)
    gap = np.maximum(np.maximum(np.abs(dx) - (hl + ol * ac + ow * as_), np.abs(dy) - (hw + ol * as_ + ow * ac)),
                     np.maximum(np.abs(du) - (ol + hl * ac + hw * as_), np.abs(dv) - (ow + hl * as_ + hw * ac)))
    along, across = _CORNER_SIGNS  # (4,) each
    rc, rs, dx, dy, du, dv, hl, hw, ol, ow = (np.asarray(v)[..., None] for v in (rc, rs, dx, dy, du, dv, hl, hw,
                                                                                ol, ow))
    b_to_a = _point_box_sq(dx + along * ol * rc - across * ow * rs, dy + along * ol * rs + across * ow * rc,
                           hl, hw)  # (N, 4) b's corners to a
    a_to_b = _point_box_sq(along * hl * rc + across * hw * rs - du, across * hw * rc - along * hl * rs - dv,
                           ol, ow)  # (N, 4) a's corners to b
    return gap, np.sqrt(np.minimum(b_to_a.min(axis=-1), a_to_b.min(axis=-1)))


def _point_segment_sq(x: np.ndarray, y: np.ndarray, seg: _Segments) -> np.ndarray:
    """Squared distance ``[N]`` (m^2) from points (x, y) ``[N]`` to segments ``[N]`` (a zero-length segment is
    its point)."""
    ex, ey = seg.end_x - seg.start_x, seg.end_y - seg.start_y
    px, py = x - seg.start_x, y - seg.start_y
    length_sq = ex * ex + ey * ey
    t = np.clip(np.divide(px * ex + py * ey, length_sq, out=np.zeros_like(length_sq), where=length_sq > 0), 0.0, 1.0)
    return np.square(px - t * ex) + np.square(py - t * ey)


def _box_segment_gap(a: _Boxes, seg: _Segments) -> tuple[np.ndarray, np.ndarray]:
    """Separating-axis gap and distance ``[N]`` (m) of box-segment pairs (see ``box_segment_clearance``); the
    distance holds where the gap is > 0."""
    c, s, hl, hw = a.cos, a.sin, a.half_length, a.half_width
    px, py, qx, qy = seg.start_x - a.x, seg.start_y - a.y, seg.end_x - a.x, seg.end_y - a.y
    ax, ay, bx, by = px * c + py * s, py * c - px * s, qx * c + qy * s, qy * c - qx * s  # (N,) box frame
    ex, ey = bx - ax, by - ay  # (N,) the segment in the box frame
    length = np.sqrt(ex * ex + ey * ey)
    cross = ex * ay - ey * ax  # (N,) the start's offset along the normal (-ey, ex), times the length
    normal_gap = np.divide(np.abs(cross) - (hl * np.abs(ey) + hw * np.abs(ex)), length,
                           out=np.full_like(length, -np.inf), where=length > 0)  # a point has no normal
    gap = np.maximum(np.maximum(np.maximum(np.minimum(ax, bx), -np.maximum(ax, bx)) - hl,
                                np.maximum(np.minimum(ay, by), -np.maximum(ay, by)) - hw), normal_gap)
    side = np.sign(cross)  # (N,) the line lies on this side (along the normal) of the box centre
    corner_sq = _point_segment_sq(-side * hl * np.sign(ey), side * hw * np.sign(ex),  # the corner nearest the line
                                  _Segments(ax, ay, bx, by))
    return gap, np.sqrt(np.minimum(np.minimum(_point_box_sq(ax, ay, hl, hw), _point_box_sq(bx, by, hl, hw)),
                                   corner_sq))


def _resolve_ties(gap: np.ndarray, distance: np.ndarray,
                  intersects: Callable[[np.ndarray], np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Contact flags ``[N]`` from separating-axis gaps ``gap [N]`` (m): contact below -``GEOMETRY_TOL``, none
    above +``GEOMETRY_TOL``, shapely's exact predicate ``intersects(tie_indices)`` in between (touching
    counts, as in ``shapely.intersects``). Returns them and ``distance [N]`` with 0 on contact."""
    is_contact = gap < -GEOMETRY_TOL
    tie = np.nonzero(np.abs(gap) <= GEOMETRY_TOL)[0]
    if len(tie):
        is_contact[tie] = intersects(tie)
    return is_contact, np.where(is_contact, 0.0, distance)


def box_box_clearance(xyyaw: np.ndarray, length, width, shift: float, other_xyyaw: np.ndarray, other_length,
                      other_width) -> tuple[np.ndarray, np.ndarray]:
    """Contact and exact distance between oriented boxes (the ego-agent pairs of d_obj, Eq. 8, Sec. 4.3):
    ``shapely.intersects`` and ``shapely.distance`` of their ``box_polygons``, without building a polygon.

    ``xyyaw [..., 3]``, ``length``, ``width`` (m) and ``shift`` as in ``box_corners`` (the ego box);
    ``other_xyyaw [..., 3]``, ``other_length``, ``other_width`` the other boxes (no shift); all broadcast to
    ``[...]``, in one frame. Contact is the separating-axis test on the four edge normals, exact for
    rectangles: the largest gap between the two projections is > 0 for disjoint boxes and <= 0 for overlapping
    or touching ones, and gaps within ``GEOMETRY_TOL`` of 0 are decided by shapely, so touching boxes collide.
    The distance of disjoint boxes is the smallest corner-to-box distance over the eight corners (the nearest
    points of two disjoint convex polygons include a vertex). Returns ``is_contact [...]`` bool and
    ``distance [...]`` m (0 on contact).
    """
    shape, (pose, other), (length, width, other_length, other_width) = _flatten(
        (xyyaw, other_xyyaw), (length, width, other_length, other_width))
    gap, distance = _box_box_gap(_boxes(pose, length, width, shift), _boxes(other, other_length, other_width, 0.0))
    is_contact, distance = _resolve_ties(gap, distance, lambda tie: shapely.intersects(
        box_polygons(pose[tie], length[tie], width[tie], shift),
        box_polygons(other[tie], other_length[tie], other_width[tie])))
    return is_contact.reshape(shape), distance.reshape(shape)


def box_segment_clearance(xyyaw: np.ndarray, length, width, shift: float, start: np.ndarray,
                          end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contact and exact distance between oriented boxes and line segments (the ego-boundary pairs of d_lane,
    Eq. 8, Sec. 4.3): ``shapely.intersects`` and ``shapely.distance`` of a box polygon and a two-point
    LineString, without building either.

    ``xyyaw [..., 3]``, ``length``, ``width`` (m) and ``shift`` as in ``box_corners``; ``start``, ``end
    [..., 2]`` the segments' endpoints; all broadcast to ``[...]``, in one frame. Contact is the separating-axis
    test on the box's two axes and the segment's normal (gaps within ``GEOMETRY_TOL`` of 0 decided by shapely).
    The distance of a disjoint pair is the smallest of the two endpoint-to-box distances and the distance from
    the segment to the box corner nearest the segment's line: where the nearest segment point is interior,
    that corner attains it, or else an endpoint does. Returns ``is_contact [...]`` bool and
    ``distance [...]`` m (0 on contact).
    """
    shape, (pose, start, end), (length, width) = _flatten((xyyaw, start, end), (length, width))
    gap, distance = _box_segment_gap(_boxes(pose, length, width, shift),
                                     _Segments(start[:, 0], start[:, 1], end[:, 0], end[:, 1]))
    is_contact, distance = _resolve_ties(gap, distance, lambda tie: shapely.intersects(
        box_polygons(pose[tie], length[tie], width[tie], shift),
        shapely.linestrings(np.stack([start[tie], end[tie]], axis=1))))
    return is_contact.reshape(shape), distance.reshape(shape)


def is_agent_behind(ego_xyyaw: np.ndarray, agent_xy: np.ndarray, rear_cone_deg: float = REAR_CONE_DEG) -> np.ndarray:
    """True where the agent's centre lies behind the ego: within ``rear_cone_deg`` of the ego's backward axis,
    seen from the ego box centre (nuPlan / NAVSIM ``is_agent_behind``, angle tolerance 30 deg).

    ``ego_xyyaw [..., 3]`` and ``agent_xy [..., 2]`` in one frame (m, rad). Returns ``[...]`` bool.
    """
    ego_xyyaw, agent_xy = np.asarray(ego_xyyaw, dtype=np.float64), np.asarray(agent_xy, dtype=np.float64)
    offset = agent_xy - ego_xyyaw[..., :2]  # (..., 2)
    forward = offset[..., 0] * np.cos(ego_xyyaw[..., 2]) + offset[..., 1] * np.sin(ego_xyyaw[..., 2])
    angle = np.arctan2(np.abs(offset[..., 0] * np.sin(ego_xyyaw[..., 2]) - offset[..., 1] * np.cos(ego_xyyaw[..., 2])),
                       forward)  # (...) angle between the heading and the direction to the agent, in [0, pi]
    return angle >= np.pi - np.deg2rad(rear_cone_deg)


def is_at_fault_collision(ego_xyyaw: np.ndarray, ego_speed: np.ndarray, agent_xy: np.ndarray,
                          stopped_speed: float = STOPPED_SPEED_MPS,
                          rear_cone_deg: float = REAR_CONE_DEG) -> np.ndarray:
    """At-fault rule for an ego-agent contact, after NAVSIM's PDM score (no at-fault collisions): a contact is
    not the ego's fault when the ego is stopped (``ego_speed <= stopped_speed`` m/s) or the agent is behind it
    (``is_agent_behind``); a moving ego hitting an agent ahead of it or beside it is at fault.

    ``ego_xyyaw [..., 3]``, ``ego_speed [...]`` m/s, ``agent_xy [...,  2]`` (the contacted agent's centre).
    Returns ``[...]`` bool.
    """
    is_stopped = np.asarray(ego_speed, dtype=np.float64) <= stopped_speed
    return ~is_stopped & ~is_agent_behind(ego_xyyaw, agent_xy, rear_cone_deg)


def contacted_agents(scene: Scene, ego_xyyaw: np.ndarray, frame: int, length: float, width: float,
                     shift: float = 0.0) -> np.ndarray:
    """Indices ``[C]`` of the agents whose boxes touch the ego box ``ego_xyyaw [3]`` at scene ``frame``, among
    those the scorer checks there (valid ``EVERY_FRAME_CATEGORIES`` agents, others at their keyframes); the
    contact test of ``SceneScorer`` (``box_box_clearance``)."""
    every_frame = np.isin(scene.agent_category, EVERY_FRAME_CATEGORIES)  # (A,)
    checked = np.nonzero(scene.agent_valid[:, frame] & (every_frame | scene.agent_keyframe[:, frame]))[0]
    is_contact, _ = box_box_clearance(ego_xyyaw, length, width, shift, scene.agent_pose[checked, frame][:, [0, 1, 3]],
                                      scene.agent_size[checked, 0], scene.agent_size[checked, 1])
    return checked[is_contact]


def clearance(queries: np.ndarray, tree: shapely.STRtree | None,
              max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Contact and capped clearance of each query geometry to the geometries of ``tree`` (d_obj and d_lane of
    Eq. 8; App. E) for any shapely geometries: the reference that ``SceneScorer`` computed d_obj and d_lane with
    before its rectangle path (benchmarks/bench_scoring.py times both).

    ``queries [N]`` shapely geometries; ``tree`` an STRtree of targets (``None``: no targets). Returns
    ``is_contact [N]`` (the query intersects some target; touching counts) and ``distance [N]`` =
    min(distance to the nearest target, ``max_distance``) in the geometries' units (0 on contact). Only pairs
    within ``max_distance`` can matter, so the tree returns the pairs whose bounding boxes come within
    ``max_distance`` of each other (a superset of those pairs) and only these are measured exactly.
    """
    queries = np.asarray(queries, dtype=object).reshape(-1)
    is_contact = np.zeros(len(queries), dtype=bool)
    distance = np.full(len(queries), float(max_distance))
    if tree is None or len(tree) == 0 or len(queries) == 0:
        return is_contact, distance
    reach = shapely.bounds(queries) + np.array([-1.0, -1.0, 1.0, 1.0]) * max_distance  # (N, 4)
    q, t = tree.query(shapely.box(*reach.T))  # (P,), (P,) bounding-box candidates
    targets = tree.geometries.take(t)
    np.logical_or.at(is_contact, q, shapely.intersects(queries[q], targets))
    np.minimum.at(distance, q, np.minimum(shapely.distance(queries[q], targets), max_distance))
    return is_contact, distance


def progress_score(final_xy: np.ndarray, start_xy: np.ndarray, expert_xy: np.ndarray,
                   e_max: float) -> np.ndarray:
    """Raw progress q_prog = clip(e_prog / e_max, 0, 1) (Sec. 4.3), ungated.

    ``final_xy``, ``start_xy``, ``expert_xy`` ``[..., 2]`` global metres: the trajectory's last point, its
    start and the logged ego position at the same horizon. e_prog is the projection of final - start on the
    unit direction start -> expert. If the expert endpoint lies within ``STATIONARY_TOL`` of the start the
    score is clip(1 - |final - start| / e_max, 0, 1) (see the module docstring). Returns ``[...]``.
    """
    moved = np.asarray(final_xy, dtype=np.float64) - start_xy
    expert = np.asarray(expert_xy, dtype=np.float64) - start_xy
    norm = np.linalg.norm(expert, axis=-1)
    is_stationary = norm < STATIONARY_TOL
    e_prog = np.einsum("...i,...i->...", moved, expert) / np.where(is_stationary, 1.0, norm)
    e_prog = np.where(is_stationary, e_max - np.linalg.norm(moved, axis=-1), e_prog)
    return np.clip(e_prog / e_max, 0.0, 1.0)


def comfort_score(xy: np.ndarray, start_xy: np.ndarray, start_speed: np.ndarray, frame_rate: float,
                  dv_max: float) -> np.ndarray:
    """Comfort q_comf = clip(1 - sum_i |v_i - v_{i-1}| / (n dv_max), 0, 1) (Sec. 4.3).

    ``xy [..., n, 2]`` trajectory points (m) one frame apart at ``frame_rate`` Hz, ``start_xy [..., 2]`` the
    point before them, ``start_speed [...]`` (m/s) is v_0; v_i is the speed between consecutive points.
    Returns ``[...]``.
    """
    xy = np.asarray(xy, dtype=np.float64)
    start_xy = np.asarray(start_xy, dtype=np.float64)[..., None, :]  # (..., 1, 2)
    path = np.concatenate([start_xy, xy], axis=-2)  # (..., n+1, 2)
    speed = np.linalg.norm(np.diff(path, axis=-2), axis=-1) * frame_rate  # (..., n) v_1..v_n
    v0 = np.asarray(start_speed, dtype=np.float64)[..., None]  # (..., 1)
    speed = np.concatenate([v0, speed], axis=-1)  # (..., n+1) v_0..v_n
    jerk = np.abs(np.diff(speed, axis=-1)).sum(axis=-1)
    return np.clip(1.0 - jerk / (xy.shape[-2] * dv_max), 0.0, 1.0)


def centering_score(d_left: np.ndarray, d_right: np.ndarray, is_valid: np.ndarray,
                    eps: float = 1e-12) -> np.ndarray:
    """Lane centering q_ctr = mean_i (1 - |d_l - d_r| / (d_l + d_r + eps)) over valid points (Sec. 4.3).

    ``d_left``, ``d_right`` ``[..., n]`` distances (m) from the ego centre to its lane's left / right
    boundary; ``is_valid [..., n]`` marks the points that count. Returns ``[...]``, NaN where none is valid.
    """
    per_point = 1.0 - np.abs(d_left - d_right) / (d_left + d_right + eps)
    count = is_valid.sum(axis=-1)
    total = np.where(is_valid, per_point, 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


def dense_reward(q: np.ndarray, w: np.ndarray, is_terminal: np.ndarray, c_fail: float) -> np.ndarray:
    """Step reward of Eq. 8: c_fail if terminal, else sum_m w_m q_m / sum_m w_m over valid terms.

    ``q [..., m]`` term scores in [0, 1], NaN where a term is unavailable (dropped, the rest renormalised);
    ``w [m]`` non-negative weights; ``is_terminal [...]``. A step with no valid (positive-weight) term gets 0.
    Returns ``[...]``.
    """
    q = np.asarray(q, dtype=np.float64)
    w = np.broadcast_to(np.asarray(w, dtype=np.float64), q.shape)
    is_valid = ~np.isnan(q)
    weight = np.where(is_valid, w, 0.0).sum(axis=-1)
    total = np.where(is_valid, w * np.nan_to_num(q), 0.0).sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        quality = np.where(weight > 0, total / weight, 0.0)
    return np.where(is_terminal, c_fail, quality)


def driving_score(q_prog: np.ndarray, q_comf: np.ndarray, q_obj: np.ndarray, q_lane: np.ndarray,
                  is_safe: np.ndarray) -> np.ndarray:
    """Driving Score DS = 1_safe (5 q_prog + 3 q_comf + q_obj + q_lane) / 10 (Sec. 5 (evaluation metrics)).

    All arguments broadcast to a common ``[...]``; ``is_safe`` is True where there was no collision or lane
    violation. Returns ``[...]``.
    """
    quality = (5.0 * np.asarray(q_prog) + 3.0 * np.asarray(q_comf) + np.asarray(q_obj)
               + np.asarray(q_lane)) / 10.0
    return np.where(np.asarray(is_safe, dtype=bool), quality, 0.0)


def _polylines(scene: Scene, layer: str) -> np.ndarray:
    """The layer's polylines as an object array of LineStrings ``[N]`` (global frame)."""
    lines = scene.map.get(layer)
    if lines is None or len(lines) == 0:
        return np.empty(0, dtype=object)
    return np.array([shapely.linestrings(line) for line in lines.lines()], dtype=object)


def _segments(scene: Scene, layer: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start and end points ``[S, 2]`` (global frame) of every segment of the layer's polylines, and the
    polyline each belongs to ``[S]``."""
    lines = scene.map.get(layer)
    if lines is None or len(lines) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64)
    points, offsets = np.asarray(lines.points, dtype=np.float64), np.asarray(lines.offsets)
    is_start = np.ones(len(points), dtype=bool)
    is_start[offsets[1:] - 1] = False  # a polyline's last point starts no segment
    index = np.nonzero(is_start)[0]
    return points[index], points[index + 1], np.searchsorted(offsets, index, side="right") - 1


def _split_segments(start: np.ndarray, end: np.ndarray,
                    max_length: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discs covering segments ``start``, ``end [S, 2]``: each segment is cut into ceil(length / max_length)
    equal pieces. Returns the pieces' midpoints ``[D, 2]``, radii ``[D]`` (half their length) and the segment
    each belongs to ``[D]``."""
    length = np.linalg.norm(end - start, axis=-1)  # (S,)
    pieces = np.maximum(np.ceil(length / max_length), 1).astype(np.int64)
    segment = np.repeat(np.arange(len(start)), pieces)  # (D,)
    k = np.arange(len(segment)) - np.repeat(np.cumsum(pieces) - pieces, pieces)  # (D,) index within the segment
    t = ((k + 0.5) / pieces[segment])[:, None]
    return start[segment] + t * (end - start)[segment], 0.5 * (length / pieces)[segment], segment


def _ranges(first: np.ndarray, count: np.ndarray) -> np.ndarray:
    """The index ranges [first, first + count) ``[R]`` concatenated, ``[sum(count)]``."""
    return np.repeat(first - np.cumsum(count) + count, count) + np.arange(count.sum())


class _GroupedGrid:
    """Broad phase against discs in groups, many of them (the agent boxes of every scene frame, the boundaries
    of every lane): discs (centre, radius) sorted by (group, cell) of a uniform grid whose cells are as wide as
    the longest reach, so that a query disc meets its candidates in the 3 x 3 cells around its centre in its
    group. Building costs one sort of the discs.

    ``centre [D, 2]`` (m), ``radius [D]`` (m), ``group [D]`` ints >= 0; ``query_radius`` (m) the radius of every
    query disc; ``margin`` (m) the largest gap between discs that still counts.
    """

    def __init__(self, centre: np.ndarray, radius: np.ndarray, group: np.ndarray, query_radius: float,
                 margin: float):
        self.x, self.y = np.ascontiguousarray(centre[:, 0]), np.ascontiguousarray(centre[:, 1])  # (D,) each
        self.reach_sq = np.square(query_radius + radius + margin)  # (D,) centre distance^2 that counts
        self.cell = float(np.sqrt(self.reach_sq.max())) if len(centre) else 1.0
        self.origin = (centre.min(axis=0) if len(centre) else np.zeros(2)) - self.cell  # disc cells >= 1
        cells = np.floor((centre - self.origin) / self.cell).astype(np.int64)  # (D, 2)
        self.shape = cells.max(axis=0) + 2 if len(centre) else np.array([3, 3])  # (nx, ny): a free border
        key = (group * self.shape[1] + cells[:, 1]) * self.shape[0] + cells[:, 0]  # (D,) group, row, column
        self.order = np.argsort(key, kind="stable")
        self.key = key[self.order]

    def pairs(self, x: np.ndarray, y: np.ndarray, group: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Query discs centred at ``x``, ``y [Q]`` (m) in ``group [Q]`` -> the pairs (query ``[K]``, disc
        ``[K]``) that come within ``margin`` of each other."""
        if len(self.key) == 0 or len(x) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        # a query beyond the border is moved onto it: its 3 x 3 block then holds a superset of its candidates
        ix = np.clip(np.floor((x - self.origin[0]) / self.cell).astype(np.int64), 1, self.shape[0] - 2)  # (Q,)
        iy = np.clip(np.floor((y - self.origin[1]) / self.cell).astype(np.int64), 1, self.shape[1] - 2)
        row = ((group * self.shape[1] + iy)[:, None] + np.arange(-1, 2)) * self.shape[0] + ix[:, None]  # (Q, 3)
        lo, hi = np.searchsorted(self.key, np.stack([row - 1, row + 2])).reshape(2, -1)  # (3Q,) 3 columns each
        query = np.repeat(np.arange(len(x)), (hi - lo).reshape(-1, 3).sum(axis=1))  # (K',)
        target = self.order.take(_ranges(lo, hi - lo))
        return _near(x, y, query, self.x, self.y, self.reach_sq, target)


class _MapGrid:
    """Broad phase against static discs (the map's segment pieces): each disc (centre, radius) is listed in
    every cell of a uniform grid that comes within its reach, so that a query disc meets only the discs listed
    in its centre's cell. The cells are half as wide as the longest reach: a disc is listed in about 20 cells,
    and a cell lists about twice the discs a query in it actually comes near.

    ``centre [D, 2]`` (m), ``radius [D]`` (m); ``query_radius`` (m) the radius of every query disc; ``margin``
    (m) the largest gap between discs that still counts.
    """

    def __init__(self, centre: np.ndarray, radius: np.ndarray, query_radius: float, margin: float):
        self.x, self.y = np.ascontiguousarray(centre[:, 0]), np.ascontiguousarray(centre[:, 1])  # (D,) each
        reach = query_radius + radius + margin  # (D,) centre distance that counts
        self.reach_sq = np.square(reach)
        self.cell = 0.5 * (reach.max() if len(centre) else 1.0)
        self.origin = (centre.min(axis=0) if len(centre) else np.zeros(2)) - 2 * self.cell  # listed cells >= 0
        span = np.arange(5)  # a disc spans at most 5 cells (its diameter is 4) along each axis
        first = np.floor((centre - reach[:, None] - self.origin) / self.cell).astype(np.int64)  # (D, 2)
        lower = self.origin + self.cell * (first[:, None] + span[:, None])  # (D, 5, 2) cell bounds per axis
        gap = np.maximum(np.maximum(lower - centre[:, None], centre[:, None] - lower - self.cell), 0.0)
        gap_sq = np.square(gap)  # (D, 5, 2) per axis, from the disc centre to each cell
        disc, jx, jy = np.nonzero(gap_sq[:, :, None, 0] + gap_sq[:, None, :, 1] <= self.reach_sq[:, None, None])
        ix, iy = first[:, 0].take(disc) + jx, first[:, 1].take(disc) + jy  # (E,) the cells listing each disc
        self.shape = (int(ix.max()) + 1, int(iy.max()) + 1) if len(disc) else (1, 1)  # (nx, ny)
        packed = np.sort((iy * self.shape[0] + ix) * max(len(centre), 1) + disc)  # (E,) by cell, then disc
        key, self.disc = np.divmod(packed, max(len(centre), 1))
        is_first = np.diff(key, prepend=-1) != 0  # (E,) each cell's first entry (keys are >= 0)
        self.key = key[is_first]  # (U,) listing cells
        self.start = np.append(np.nonzero(is_first)[0], len(key))  # (U + 1,) each cell's slice of ``disc``

    def pairs(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Query discs centred at ``x``, ``y [Q]`` (m) -> the pairs (query ``[K]``, disc ``[K]``) that come
        within ``margin`` of each other."""
        if len(self.key) == 0 or len(x) == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        ix = np.floor((x - self.origin[0]) / self.cell).astype(np.int64)  # (Q,)
        iy = np.floor((y - self.origin[1]) / self.cell).astype(np.int64)
        is_inside = (ix >= 0) & (ix < self.shape[0]) & (iy >= 0) & (iy < self.shape[1])
        key = np.where(is_inside, iy * self.shape[0] + ix, -1)  # (Q,) -1: no disc listed
        slot = np.minimum(np.searchsorted(self.key, key), len(self.key) - 1)  # (Q,)
        first = self.start.take(slot)
        count = np.where(self.key.take(slot) == key, self.start.take(slot + 1) - first, 0)  # (Q,)
        query = np.repeat(np.arange(len(x)), count)  # (K',)
        return _near(x, y, query, self.x, self.y, self.reach_sq, self.disc.take(_ranges(first, count)))


def _near(x: np.ndarray, y: np.ndarray, query: np.ndarray, disc_x: np.ndarray, disc_y: np.ndarray,
          reach_sq: np.ndarray, disc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The candidate pairs (``query``, ``disc`` ``[K']``) whose centres (``x``, ``y [Q]``; ``disc_x``,
    ``disc_y [D]``, m) lie within the disc's reach (``reach_sq [D]``, m^2)."""
    dx, dy = x.take(query) - disc_x.take(disc), y.take(query) - disc_y.take(disc)  # (K',) each
    is_near = dx * dx + dy * dy <= reach_sq.take(disc)
    return query[is_near], disc[is_near]


def _per_query(count: int, query: np.ndarray, is_contact: np.ndarray, distance: np.ndarray,
               max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Pairs' contacts and distances ``[K]`` reduced onto their queries ``query [K]``: ``is_contact [count]``
    (any pair) and ``distance [count]`` = min(nearest pair, ``max_distance``)."""
    out_contact = np.zeros(count, dtype=bool)
    out_contact[query[is_contact]] = True
    out_distance = np.full(count, float(max_distance))
    np.minimum.at(out_distance, query, distance)
    return out_contact, out_distance


class _LaneLayer:
    """One lane layer (centerlines, or the left or right boundaries) for the point distances of q_ctr (Sec. 4.3):
    its segments on a grid, all lanes together or one group per lane (``by_lane``), searched within
    ``LANE_SEARCH_M`` of each point; a point with no segment that near is measured by shapely."""

    def __init__(self, scene: Scene, layer: str, by_lane: bool):
        start, end, self.segment_lane = _segments(scene, layer)  # (S, 2), (S, 2), (S,)
        self.segments = _Segments(*(np.ascontiguousarray(v) for v in (*start.T, *end.T)))
        centre, radius, self.piece_segment = _split_segments(start, end, SEGMENT_PIECE_M)
        self.grid = (_GroupedGrid(centre, radius, self.segment_lane[self.piece_segment], 0.0, LANE_SEARCH_M)
                     if by_lane else _MapGrid(centre, radius, 0.0, LANE_SEARCH_M))
        self.lines = _polylines(scene, layer)  # (N,) LineStrings
        self.tree = None if by_lane else shapely.STRtree(self.lines)

    def nearest(self, x: np.ndarray, y: np.ndarray,
                lane: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Distance ``[P]`` (m) from points ``x``, ``y [P]`` to the nearest polyline of the layer (to polyline
        ``lane [P]`` where given), and that polyline ``[P]``: on a tie the lowest index, or shapely's choice for
        a point measured by shapely."""
        query, piece = self.grid.pairs(x, y) if lane is None else self.grid.pairs(x, y, lane)
        segment = self.piece_segment.take(piece)  # (K,)
        distance = np.sqrt(_point_segment_sq(x.take(query), y.take(query), self.segments.take(segment)))
        best = np.full(len(x), np.inf)
        np.minimum.at(best, query, distance)
        owner = np.full(len(x), len(self.lines)) if lane is None else lane.copy()
        is_best = distance == best.take(query)
        np.minimum.at(owner, query[is_best], self.segment_lane.take(segment[is_best]))
        far = np.nonzero(best > LANE_SEARCH_M)[0]  # nothing within the search radius: shapely over everything
        if len(far):
            points = shapely.points(x[far], y[far])
            if lane is None:
                (point, line), distance = self.tree.query_nearest(points, all_matches=False, return_distance=True)
                owner[far[point]], best[far[point]] = line, distance
            else:
                best[far] = shapely.distance(points, self.lines[lane[far]])
        return best, owner


class SceneScorer:
    """Scores executed trajectories against one scene's agents and map (Eq. 8).

    Construction validates the scene and indexes on uniform grids the boxes of the agents checked at each
    frame (valid ``EVERY_FRAME_CATEGORIES`` agents always, other valid agents at their keyframes;
    ``_GroupedGrid``), the segments of the ``boundary`` polylines (``_MapGrid``) and, where centering is the
    quality term, the lane centerlines and their left / right boundaries (``_LaneLayer``). ``score`` is then
    vectorised over any number of trajectories, each with its own start frame (candidates and sessions
    flattened into M): the grids give the ego-target pairs within ``delta_plus`` and ``box_box_clearance`` /
    ``box_segment_clearance`` measure them exactly.
    """

    def __init__(self, scene: Scene, config: ScorerConfig | None = None):
        problems = validate_arrays(scene.to_arrays(), f"scene {scene.scene_id}")
        if problems:
            raise SceneError("invalid scene:\n  " + "\n  ".join(map(str, problems)))
        self.scene = scene
        self.config = config = config if config is not None else ScorerConfig()
        if config.ego_length is None:
            self.ego_length, self.ego_width = float(scene.ego_size[0]), float(scene.ego_size[1])
        else:
            self.ego_length, self.ego_width = config.ego_length, config.ego_width
        self.num_frames = scene.num_frames
        self.frame_rate = float(scene.frame_rate)
        self.expert_xy = scene.ego_xyyaw()[:, :2]  # (T, 2)

        self.ego_radius = 0.5 * float(np.hypot(self.ego_length, self.ego_width))  # the ego box's circumcircle

        every_frame = np.isin(scene.agent_category, EVERY_FRAME_CATEGORIES)  # (A,)
        self.is_checked = scene.agent_valid & (every_frame[:, None] | scene.agent_keyframe)  # (A, T)
        agent, frame = np.nonzero(self.is_checked)  # (D,) checked agent-frame pairs
        self.agent_xyyaw = scene.agent_pose[agent, frame][:, [0, 1, 3]].astype(np.float64)  # (D, 3)
        self.agent_length, self.agent_width = (scene.agent_size[agent, i].astype(np.float64) for i in (0, 1))
        self.agent_boxes = _boxes(self.agent_xyyaw, self.agent_length, self.agent_width, 0.0)  # (D,)
        self.agent_grid = _GroupedGrid(self.agent_xyyaw[:, :2], 0.5 * np.hypot(self.agent_length,
                                                                                self.agent_width),
                                       frame, self.ego_radius, config.delta_plus)  # one group per frame

        self.boundary_start, self.boundary_end, _ = _segments(scene, "boundary")  # (S, 2) each
        self.boundary = _Segments(*(np.ascontiguousarray(v) for v in (*self.boundary_start.T,
                                                                      *self.boundary_end.T)))
        piece_centre, piece_radius, self.boundary_piece = _split_segments(self.boundary_start, self.boundary_end,
                                                                          SEGMENT_PIECE_M)
        self.boundary_grid = _MapGrid(piece_centre, piece_radius, self.ego_radius, config.delta_plus)
        self.lanes = ({layer: _LaneLayer(scene, layer, by_lane=layer != "lane_centerline")
                       for layer in ("lane_centerline", "lane_left", "lane_right")}
                      if config.quality_term == "centering" and len(scene.map.get("lane_centerline", ())) else {})

    def _check_inputs(self, traj, start_frame, start_xyyaw, start_speed):
        traj = np.asarray(traj, dtype=np.float64)
        if traj.ndim != 3 or traj.shape[-1] != 3 or traj.shape[1] < 1:
            raise ValueError(f"traj must have shape [M, n >= 1, 3] (global x, y, yaw), "
                             f"got {list(traj.shape)}")
        M = traj.shape[0]
        start_frame = np.asarray(start_frame)
        if not np.issubdtype(start_frame.dtype, np.integer):
            raise ValueError(f"start_frame must be integer frame indices, got dtype {start_frame.dtype}")
        if start_frame.ndim == 0:
            start_frame = np.full(M, start_frame, dtype=np.int64)
        if start_frame.shape != (M,):
            raise ValueError(f"start_frame must be an int or have shape [M={M}], "
                             f"got {list(start_frame.shape)}")
        if M and (start_frame.min() < 0 or start_frame.max() >= self.num_frames):
            raise ValueError(f"start_frame must lie in [0, {self.num_frames - 1}] (the scene's frames), "
                             f"got [{start_frame.min()}, {start_frame.max()}]")
        start_xyyaw = np.asarray(start_xyyaw, dtype=np.float64)
        if start_xyyaw.shape != (M, 3):
            raise ValueError(f"start_xyyaw must have shape [M={M}, 3], got {list(start_xyyaw.shape)}")
        start_speed = np.asarray(start_speed, dtype=np.float64)
        if start_speed.shape != (M,):
            raise ValueError(f"start_speed must have shape [M={M}], got {list(start_speed.shape)}")
        for name, value in (("traj", traj), ("start_xyyaw", start_xyyaw), ("start_speed", start_speed)):
            if not np.all(np.isfinite(value)):
                raise ValueError(f"{name} contains NaN or inf")
        if np.any(start_speed < 0):
            raise ValueError("start_speed must be non-negative (a speed magnitude, m/s)")
        return traj, start_frame, start_xyyaw, start_speed

    def _clearances(self, pose: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, ...]:
        """Agent contact, agent clearance, boundary contact and boundary clearance ``[P]`` of the ego boxes at
        ``pose [P, 3]`` (global x, y, yaw), each at scene ``frame [P]``; clearances capped at delta_plus (m)."""
        cfg = self.config
        length, width, shift = self.ego_length, self.ego_width, cfg.ego_shift
        ego = _boxes(pose, length, width, shift)  # (P,)
        index, agent = self.agent_grid.pairs(ego.x, ego.y, frame)  # (K,) each
        gap, distance = _box_box_gap(ego.take(index), self.agent_boxes.take(agent))
        is_contact, distance = _resolve_ties(gap, distance, lambda tie: shapely.intersects(
            box_polygons(pose[index[tie]], length, width, shift),
            box_polygons(self.agent_xyyaw[agent[tie]], self.agent_length[agent[tie]],
                         self.agent_width[agent[tie]])))
        obj = _per_query(len(pose), index, is_contact, distance, cfg.delta_plus)
        index, piece = self.boundary_grid.pairs(ego.x, ego.y)
        segment = self.boundary_piece.take(piece)  # (K,) a long segment may come once per piece: min and any agree
        gap, distance = _box_segment_gap(ego.take(index), self.boundary.take(segment))
        is_contact, distance = _resolve_ties(gap, distance, lambda tie: shapely.intersects(
            box_polygons(pose[index[tie]], length, width, shift),
            shapely.linestrings(np.stack([self.boundary_start[segment[tie]], self.boundary_end[segment[tie]]],
                                         axis=1))))
        return *obj, *_per_query(len(pose), index, is_contact, distance, cfg.delta_plus)

    def _lane_sides(self, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances ``[P]`` (m) from points ``[P, 2]`` to the left / right boundaries of their nearest lanes
        (the lane of the nearest centerline)."""
        x, y = np.ascontiguousarray(centre[:, 0]), np.ascontiguousarray(centre[:, 1])
        _, lane = self.lanes["lane_centerline"].nearest(x, y)  # (P,)
        return self.lanes["lane_left"].nearest(x, y, lane)[0], self.lanes["lane_right"].nearest(x, y, lane)[0]

    def score(self, traj: np.ndarray, start_frame: int | np.ndarray, start_xyyaw: np.ndarray,
              start_speed: np.ndarray) -> RewardTerms:
        """Reward terms of M executed trajectories (Eq. 8).

        Args:
            traj: ``[M, n, 3]`` global x, y (m), yaw (rad); point i is at scene frame ``start_frame + 1 + i``
                (clamped to the last frame).
            start_frame: int or ``[M]`` ints, the scene frame of the pose each trajectory starts from.
            start_xyyaw: ``[M, 3]`` global start pose (the executed one, which may have left the log).
            start_speed: ``[M]`` ego speed (m/s) at the start, the comfort term's v_0.

        Returns:
            RewardTerms with every field ``[M]``.
        """
        traj, start_frame, start_xyyaw, start_speed = self._check_inputs(traj, start_frame, start_xyyaw,
                                                                         start_speed)
        values, terminal_index = self.term_values(traj, start_frame, start_xyyaw, start_speed)
        return RewardTerms(terminal_index, **values)

    def term_values(self, traj: np.ndarray, start_frame: np.ndarray, start_xyyaw: np.ndarray,
                    start_speed: np.ndarray) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """The value ``[M]`` of every registered reward term (``REWARD_TERMS``) and ``terminal_index [M]`` of
        checked inputs (``score``'s, arrays); a new term is computed here."""
        cfg = self.config
        M, n, _ = traj.shape
        frame = np.minimum(start_frame[:, None] + 1 + np.arange(n), self.num_frames - 1)  # (M, n)
        obj_contact, obj_dist, lane_contact, lane_dist = self._clearances(traj.reshape(-1, 3),
                                                                          frame.reshape(-1))  # (M*n,) each
        obj_contact, lane_contact = obj_contact.reshape(M, n), lane_contact.reshape(M, n)  # (M, n)
        d_obj, d_lane = obj_dist.reshape(M, n).min(axis=1), lane_dist.reshape(M, n).min(axis=1)  # (M,)
        q_obj = phi(d_obj, cfg.delta_minus, cfg.delta_plus)
        q_lane = phi(d_lane, cfg.delta_minus, cfg.delta_plus)

        terminal_pt = (obj_contact & cfg.use_collision) | (lane_contact & cfg.use_lane)  # (M, n)
        is_terminal = terminal_pt.any(axis=1)
        terminal_index = np.where(is_terminal, terminal_pt.argmax(axis=1), -1)

        expert_xy = self.expert_xy[np.minimum(start_frame + n, self.num_frames - 1)]  # (M, 2)
        q_prog = progress_score(traj[:, -1, :2], start_xyyaw[:, :2], expert_xy, cfg.e_max)
        safety = [q for q, on in ((q_obj, cfg.use_collision), (q_lane, cfg.use_lane)) if on]
        if cfg.gate_progress and safety:
            q_prog = q_prog * np.minimum.reduce(safety)
        q_comf = comfort_score(traj[..., :2], start_xyyaw[:, :2], start_speed, self.frame_rate, cfg.dv_max)
        q_ctr = np.full(M, np.nan)
        if self.lanes and M:
            heading = np.stack([np.cos(traj[..., 2]), np.sin(traj[..., 2])], axis=-1)  # (M, n, 2)
            centre = traj[..., :2] + cfg.ego_shift * heading  # (M, n, 2) ego box centre
            d_left, d_right = self._lane_sides(centre.reshape(-1, 2))
            is_valid = (d_left <= cfg.centering_radius) & (d_right <= cfg.centering_radius)
            q_ctr = centering_score(d_left.reshape(M, n), d_right.reshape(M, n), is_valid.reshape(M, n),
                                    cfg.eps)

        terms, weights = [], []
        if cfg.use_quality:
            terms += [q_prog, q_comf]
            weights += [cfg.w_prog, cfg.w_comf]
        if cfg.quality_term == "clearance" and safety:
            terms.append(np.mean(safety, axis=0))
            weights.append(cfg.w_clear)
        if cfg.quality_term == "centering" and cfg.use_quality:
            terms.append(q_ctr)
            weights.append(cfg.w_clear)
        q = np.stack(terms, axis=-1) if terms else np.full((M, 0), np.nan)  # (M, m)
        reward = dense_reward(q, np.asarray(weights, dtype=np.float64), is_terminal, cfg.c_fail)
        return dict(reward=reward, q_obj=q_obj, q_lane=q_lane, q_prog=q_prog, q_comf=q_comf, q_ctr=q_ctr, d_obj=d_obj,
                    d_lane=d_lane, is_collision=obj_contact.any(axis=1), is_lane_violation=lane_contact.any(axis=1),
                    is_terminal=is_terminal), terminal_index
