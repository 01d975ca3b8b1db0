"""Throughput of ``SceneScorer.score`` vs a per-pair shapely loop on a dense random scene.

Usage: ``python benchmarks/bench_scoring.py [--candidates 64] [--points 41] [--agents 60] [--repeats 5]``

Prints candidate-points (candidates x frames) scored per second for both, after checking that they agree
(contact flags equal, clearances equal where below delta_plus).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import shapely

from roxdrive.scenes import CATEGORIES, EVERY_FRAME_CATEGORIES, Polylines, Scene
from roxdrive.scoring import SceneScorer, ScorerConfig, box_polygons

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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--candidates", type=int, default=64)
    parser.add_argument("--points", type=int, default=41)
    parser.add_argument("--agents", type=int, default=60)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--preset", choices=("nuscenes", "inhouse"), default="nuscenes")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    M, n = args.candidates, args.points
    scene = dense_scene(rng, n + 1, args.agents)
    traj = fan_of_candidates(rng, M, n)
    config = getattr(ScorerConfig, args.preset)()

    tic = time.perf_counter()
    scorer = SceneScorer(scene, config)
    build_s = time.perf_counter() - tic
    start_xyyaw, start_speed = np.zeros((M, 3)), np.full(M, 10.0)
    times = []
    for _ in range(args.repeats):
        tic = time.perf_counter()
        terms = scorer.score(traj, 0, start_xyyaw, start_speed)
        times.append(time.perf_counter() - tic)
    fast_s = float(np.median(times))
    tic = time.perf_counter()
    hit_obj, hit_lane, d_obj, d_lane = brute_force(scene, traj, scorer)
    brute_s = time.perf_counter() - tic

    assert np.array_equal(terms.is_collision, hit_obj) and np.array_equal(terms.is_lane_violation, hit_lane)
    for fast, slow in ((terms.d_obj, d_obj), (terms.d_lane, d_lane)):
        near = slow < config.delta_plus
        assert np.allclose(fast[near], slow[near], atol=1e-6) and np.all(fast[~near] == config.delta_plus)

    points = M * n
    print(f"scene: {args.agents} agents, {scene.num_frames} frames, {len(scene.map['boundary'])} boundaries; "
          f"{M} candidates x {n} points; collisions {int(hit_obj.sum())}/{M}, "
          f"lane violations {int(hit_lane.sum())}/{M}")
    print(f"SceneScorer build      {build_s * 1e3:8.2f} ms")
    print(f"SceneScorer.score      {fast_s * 1e3:8.2f} ms  {points / fast_s:12.0f} candidate-points/s "
          f"(median of {args.repeats})")
    print(f"per-pair shapely loop  {brute_s * 1e3:8.2f} ms  {points / brute_s:12.0f} candidate-points/s")
    print(f"speed-up               {brute_s / fast_s:8.1f} x")


if __name__ == "__main__":
    main()
