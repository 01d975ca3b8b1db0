"""Throughput of ``SceneScorer.score`` on a dense random scene, beside the paths it replaces, in one run.

Usage: ``python benchmarks/bench_scoring.py [--candidates 64] [--points 41] [--agents 60] [--repeats 25]
[--synthetic-scenes 8]``

Times (process CPU time, median of ``--repeats`` rounds that run every path in turn; the per-pair loop
once), for the same ego boxes:

* the per-pair shapely loop: ``intersects`` and ``distance`` of every ego box with every checked agent box and
  every boundary polyline (the reference every ratio is taken against);
* the previous ``SceneScorer.score`` geometry (up to issue 14): one STRtree of agent polygons per frame and
  one of the boundaries, bounding-box candidates within delta_plus, then shapely ``intersects`` and
  ``distance`` on them (``roxdrive.scoring.clearance``);
* a NAVSIM-style STRtree ``intersects`` query alone: trees and ego polygons built beforehand, one predicate
  query per frame against the agents (and once against the boundaries): contact pairs only, no clearance;
* ``SceneScorer.score``: every reward term, from grid candidates and the exact separating-axis and
  rectangle distances of ``box_box_clearance`` / ``box_segment_clearance``.

Checks first that all agree: contact flags equal, clearances equal to 1e-6 m where below delta_plus and
saturated at it elsewhere. Then, at the scale of the GRPO stage (configs/grpo.yaml: a scorer built per scene
and rollout, 4 decision steps x 4 sessions of 12 points), the cost of building and scoring on
``--synthetic-scenes`` generated 20 s scenes, new beside the previous STRtree geometry.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import shapely

from roxdrive.scenes import CATEGORIES, EVERY_FRAME_CATEGORIES, Polylines, Scene
from roxdrive.scenes.synthetic import generate_scene
from roxdrive.scoring import SceneScorer, ScorerConfig, box_polygons, clearance

RATE = 12.0


def _lines(x: np.ndarray, ys) -> Polylines:
    """Polylines y = ys[j](x) (or constant ys[j]) sampled at ``x``."""
    return Polylines.from_list([np.stack([x, np.broadcast_to(y, x.shape)], -1) for y in ys])


def dense_scene(rng: np.random.Generator, T: int, A: int) -> Scene:
    """Ego drives +x at 10 m/s through A agents scattered over 100 x 30 m (none within 8 m of the ego's
    start), between two wavy road boundaries, on three straight lanes."""
    t = np.arange(T) / RATE
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 3] = 10.0 * t
    start = np.zeros((0, 2))
    while len(start) < A:
        xy = np.stack([rng.uniform(-10, 90, A), rng.uniform(-15, 15, A)], axis=-1)
        start = np.concatenate([start, xy[np.linalg.norm(xy, axis=-1) > 8.0]])[:A]  # (A, 2)
    heading, speed = rng.uniform(-np.pi, np.pi, A), rng.uniform(0, 8, A)
    velocity = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)  # (A, 2)
    xy = start[:, None] + velocity[:, None] * t[None, :, None]  # (A, T, 2)
    yaw = np.broadcast_to(heading[:, None, None], (A, T, 1))
    category = rng.choice(CATEGORIES, A)
    is_vehicle = np.isin(category, EVERY_FRAME_CATEGORIES)
    size = np.where(is_vehicle[:, None], [4.5, 1.9, 1.6], [0.8, 0.8, 1.7]).astype(np.float32)
    x = np.linspace(-20, 100, 60)
    lanes = np.array([-3.5, 0.0, 3.5])
    return Scene(
        scene_id="bench", split="val", source="synthetic", frame_rate=RATE, timestamps=t, ego_pose=pose,
        ego_size=np.array([4.084, 1.85, 1.6], np.float32), command=np.ones(T, np.int8),
        agent_id=np.array([f"a{i}" for i in range(A)]), agent_category=category, agent_size=size,
        agent_pose=np.concatenate([xy, np.zeros((A, T, 1)), yaw], -1), agent_valid=np.ones((A, T), bool),
        agent_keyframe=np.broadcast_to(np.arange(T) % 6 == 0, (A, T)).copy(),  # 2 Hz annotations
        map={"boundary": _lines(x, [7.0 + np.sin(x / 7), -7.0 + np.sin(x / 9)]),
             "lane_centerline": _lines(x, lanes), "lane_left": _lines(x, lanes + 1.75),
             "lane_right": _lines(x, lanes - 1.75)},
    )


def fan_of_candidates(rng: np.random.Generator, M: int, n: int) -> np.ndarray:
    """M arcs ``[M, n, 3]`` from the origin with random speeds (0-15 m/s) and yaw rates (+-0.4 rad/s)."""
    speed, yaw_rate = rng.uniform(0, 15, M), rng.uniform(-0.4, 0.4, M)
    t = np.arange(1, n + 1) / RATE
    yaw = yaw_rate[:, None] * t  # (M, n)
    step = (speed[:, None] / RATE)[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)  # (M, n, 2)
    return np.concatenate([np.cumsum(step, axis=1), yaw[..., None]], -1)


def brute_force(scene: Scene, traj: np.ndarray, scorer: SceneScorer) -> tuple[np.ndarray, ...]:
    """Per-pair loop: intersects + distance of every ego box (the scorer's size) with every checked agent and
    every boundary; returns per-candidate contact flags and uncapped minimum distances ``[M]``."""
    M, n, _ = traj.shape
    ego = box_polygons(traj, scorer.ego_length, scorer.ego_width, scorer.config.ego_shift)  # (M, n)
    frames = np.minimum(1 + np.arange(n), scene.num_frames - 1)
    checked = scene.agent_valid & (np.isin(scene.agent_category, EVERY_FRAME_CATEGORIES)[:, None]
                                   | scene.agent_keyframe)
    agents = box_polygons(scene.agent_pose[..., [0, 1, 3]], scene.agent_size[:, None, 0],
                          scene.agent_size[:, None, 1])  # (A, T)
    boundaries = [shapely.linestrings(line) for line in scene.map["boundary"].lines()]
    hit_obj, hit_lane = np.zeros(M, bool), np.zeros(M, bool)
    d_obj, d_lane = np.full(M, np.inf), np.full(M, np.inf)
    for m in range(M):
        for i, f in enumerate(frames):
            for a in np.nonzero(checked[:, f])[0]:
                hit_obj[m] |= shapely.intersects(ego[m, i], agents[a, f])
                d_obj[m] = min(d_obj[m], shapely.distance(ego[m, i], agents[a, f]))
            for line in boundaries:
                hit_lane[m] |= shapely.intersects(ego[m, i], line)
                d_lane[m] = min(d_lane[m], shapely.distance(ego[m, i], line))
    return hit_obj, hit_lane, d_obj, d_lane


class StrtreeBaseline:
    """The STRtree paths: per-frame trees of the checked agents' polygons and one tree of the boundary
    polylines, built once per scene as ``SceneScorer`` built them before issue 14."""

    def __init__(self, scene: Scene, scorer: SceneScorer):
        self.scorer = scorer
        agent, frame = np.nonzero(scorer.is_checked)  # (D,) checked agent-frame pairs
        order = np.argsort(frame, kind="stable")
        agent, frame = agent[order], frame[order]
        polys = box_polygons(scene.agent_pose[agent, frame][:, [0, 1, 3]], scene.agent_size[agent, 0],
                             scene.agent_size[agent, 1])
        bounds = np.searchsorted(frame, np.arange(scene.num_frames + 1))
        self.agent_trees = [shapely.STRtree(polys[a:b]) if b > a else None
                            for a, b in zip(bounds[:-1], bounds[1:], strict=True)]  # one tree per frame
        lines = [shapely.linestrings(line) for line in scene.map["boundary"].lines()]
        self.boundary_tree = shapely.STRtree(lines) if lines else None

    def ego_boxes(self, traj: np.ndarray) -> np.ndarray:
        """Ego polygons ``[M, n]`` of the scorer's box."""
        cfg = self.scorer.config
        return box_polygons(traj, self.scorer.ego_length, self.scorer.ego_width, cfg.ego_shift)

    def clearances(self, traj: np.ndarray, frame: np.ndarray) -> tuple[np.ndarray, ...]:
        """The previous score geometry: agent and boundary contact and capped clearance ``[M, n]`` of the ego
        boxes at ``traj [M, n, 3]``, point i at scene ``frame [M, n]``."""
        cap = self.scorer.config.delta_plus
        ego, frame = self.ego_boxes(traj).reshape(-1), frame.reshape(-1)  # (M*n,)
        obj_contact, obj_dist = np.zeros(len(ego), dtype=bool), np.full(len(ego), cap)
        for f in np.unique(frame):
            sel = np.nonzero(frame == f)[0]
            obj_contact[sel], obj_dist[sel] = clearance(ego[sel], self.agent_trees[f], cap)
        lane_contact, lane_dist = clearance(ego, self.boundary_tree, cap)
        return tuple(v.reshape(traj.shape[:2]) for v in (obj_contact, obj_dist, lane_contact, lane_dist))

    def intersects_query(self, ego: np.ndarray, frame: np.ndarray,
                         boundaries: bool) -> tuple[list[np.ndarray], np.ndarray | None]:
        """NAVSIM-style contact query of the ego polygons ``ego [M, n]``, point i at scene frame ``frame[i]``:
        per point the ``[2, C]`` (candidate, agent) pairs that touch, against that frame's agent tree, and
        the ``[2, C]`` (M * n index, boundary) pairs of one query against the boundary tree when
        ``boundaries`` (else None)."""
        agents = [self.agent_trees[f].query(ego[:, i], predicate="intersects") if self.agent_trees[f] is not None
                  else np.zeros((2, 0), dtype=np.int64) for i, f in enumerate(frame)]
        lanes = (self.boundary_tree.query(ego.reshape(-1), predicate="intersects")
                 if boundaries and self.boundary_tree is not None else None)
        return agents, lanes


def cpu_times(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Median process CPU time (s) of each ``fn()`` over ``repeats`` rounds that call every one in turn (side
    by side: a change of load on the machine shifts them all alike, and CPU time ignores waiting for it)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            tic = time.process_time()
            fn()
            times[name].append(time.process_time() - tic)
    return {name: float(np.median(t)) for name, t in times.items()}


def rollout_scale(scenes: list[Scene], config: ScorerConfig, rng: np.random.Generator, steps: int = 4,
                  sessions: int = 4, chunk: int = 12) -> dict[str, float]:
    """Process CPU time (s), summed over ``scenes``, of building a scorer per scene and scoring ``steps``
    chunks of ``sessions`` trajectories (the expert's path plus noise), new and previous geometry."""
    total = dict.fromkeys(("build new", "build previous", "score new", "score previous"), 0.0)
    for scene in scenes:
        tic = time.process_time()
        scorer = SceneScorer(scene, config)
        total["build new"] += time.process_time() - tic
        tic = time.process_time()
        baseline = StrtreeBaseline(scene, scorer)
        total["build previous"] += time.process_time() - tic
        expert = scene.ego_xyyaw()  # (T, 3)
        for step in range(steps):
            f = 10 + chunk * step
            traj = expert[f + 1:f + 1 + chunk] + rng.normal(0, 0.5, (sessions, chunk, 3)) * [1.0, 1.0, 0.05]
            start, speed = np.broadcast_to(expert[f], (sessions, 3)), np.full(sessions, 5.0)
            frame = np.broadcast_to(f + 1 + np.arange(chunk), (sessions, chunk))
            tic = time.process_time()
            scorer.score(traj, f, start, speed)
            total["score new"] += time.process_time() - tic
            tic = time.process_time()
            baseline.clearances(traj, frame)
            total["score previous"] += time.process_time() - tic
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=64)
    parser.add_argument("--points", type=int, default=41)
    parser.add_argument("--agents", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=25)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", choices=("nuscenes", "inhouse"), default="nuscenes")
    parser.add_argument("--synthetic-scenes", type=int, default=8)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    M, n = args.candidates, args.points
    scene = dense_scene(rng, n + 1, args.agents)
    traj = fan_of_candidates(rng, M, n)
    config = getattr(ScorerConfig, args.preset)()
    start_xyyaw, start_speed = np.zeros((M, 3)), np.full(M, 10.0)
    frames = np.minimum(1 + np.arange(n), scene.num_frames - 1)  # (n,) every candidate starts at frame 0
    frame_grid = np.broadcast_to(frames, (M, n))

    scorer = SceneScorer(scene, config)
    baseline = StrtreeBaseline(scene, scorer)
    terms = scorer.score(traj, 0, start_xyyaw, start_speed)
    tic = time.process_time()
    hit_obj, hit_lane, d_obj, d_lane = brute_force(scene, traj, scorer)
    brute_s = time.process_time() - tic
    old = baseline.clearances(traj, frame_grid)
    ego = baseline.ego_boxes(traj)
    agent_pairs, lane_pairs = baseline.intersects_query(ego, frames, boundaries=True)
    query_obj, query_lane = np.zeros(M, dtype=bool), np.zeros(M, dtype=bool)
    query_obj[np.concatenate([pairs[0] for pairs in agent_pairs])] = True
    query_lane[lane_pairs[0] // n] = True
    for obj, lane in ((terms.is_collision, terms.is_lane_violation), (old[0].any(1), old[2].any(1)),
                      (query_obj, query_lane)):
        assert np.array_equal(obj, hit_obj) and np.array_equal(lane, hit_lane)
    for fast, slow in ((terms.d_obj, d_obj), (terms.d_lane, d_lane), (old[1].min(1), d_obj),
                       (old[3].min(1), d_lane)):
        near = slow < config.delta_plus
        assert np.allclose(fast[near], slow[near], atol=1e-6) and np.all(fast[~near] == config.delta_plus)

    build = cpu_times({"new": lambda: SceneScorer(scene, config),
                       "old": lambda: StrtreeBaseline(scene, scorer)}, max(1, args.repeats // 5))
    navsim = "NAVSIM-style query: ego polygons + agents + boundaries"
    times = {"per-pair shapely loop": brute_s} | cpu_times({
        "previous score geometry: STRtrees + shapely": lambda: baseline.clearances(traj, frame_grid),
        "NAVSIM-style query: ego polygons + agents": lambda: baseline.intersects_query(
            baseline.ego_boxes(traj), frames, boundaries=False),
        navsim: lambda: baseline.intersects_query(baseline.ego_boxes(traj), frames, boundaries=True),
        "  query alone, ego polygons given: agents": lambda: baseline.intersects_query(
            ego, frames, boundaries=False),
        "  query alone, ego polygons given: + boundaries": lambda: baseline.intersects_query(
            ego, frames, boundaries=True),
        "SceneScorer.score: every term": lambda: scorer.score(traj, 0, start_xyyaw, start_speed),
    }, args.repeats)
    points = M * n
    print(f"scene: {args.agents} agents, {scene.num_frames} frames, {len(scene.map['boundary'])} boundaries; "
          f"{M} candidates x {n} points; collisions {int(hit_obj.sum())}/{M}, "
          f"lane violations {int(hit_lane.sum())}/{M}; {args.preset} scorer; all paths agree")
    print(f"process CPU time, median of {args.repeats} side-by-side rounds (the per-pair loop once)")
    print(f"build per scene: SceneScorer {build['new'] * 1e3:.2f} ms, previous STRtrees {build['old'] * 1e3:.2f} ms")
    print(f"{'':54s} {'ms':>8s} {'points/s':>10s} {'x loop':>7s}")
    for name, seconds in times.items():
        print(f"{name:54s} {seconds * 1e3:8.2f} {points / seconds:10.0f} {brute_s / seconds:7.1f}")
    score_s = times["SceneScorer.score: every term"]
    print(f"SceneScorer.score: {brute_s / score_s:.0f}x the per-pair loop, "
          f"{times['previous score geometry: STRtrees + shapely'] / score_s:.1f}x the previous geometry, "
          f"{times[navsim] / score_s:.2f}x the NAVSIM-style query (ego polygons + agents + boundaries)")
    if args.synthetic_scenes:
        scenes = [generate_scene(args.seed, i, "train") for i in range(args.synthetic_scenes)]
        rollouts = [rollout_scale(scenes, config, rng) for _ in range(3)]
        cost = {name: float(np.median([r[name] for r in rollouts])) for name in rollouts[0]}
        print(f"GRPO scale, {len(scenes)} synthetic scenes ({scenes[0].num_frames} frames), 4 steps x 4 sessions x "
              f"12 points each, median of 3: build {cost['build new'] * 1e3:.1f} ms (previous "
              f"{cost['build previous'] * 1e3:.1f}), score {cost['score new'] * 1e3:.1f} ms (previous geometry "
              f"{cost['score previous'] * 1e3:.1f})")


if __name__ == "__main__":
    main()
