"""Throughput of ``roxdrive.render.SceneRenderer`` on a 20 s, 12 Hz scene with 30 agents, fused vs reference.

Builds a gently curving two-lane road (drivable ring, boundaries, divider) with the ego driving its
right lane at 12 m/s, 24 vehicles and 6 pedestrians/cyclists moving along it, then times the
construction of a ``SceneRenderer`` and ``front()`` / ``bev()`` at the default configs in batches of
48 frames over the whole scene, with ``front`` whose boxes take the batched tensor path (``_box_hits_tensor``,
what the CPU ran before the compiled loop) and the unfused reference front view (``roxdrive.render_reference``)
timed alternately in the same run, at each ``--threads`` count, and checks that the two agree.
``--root DIR`` times the first ``--scenes`` train scenes of a dataset instead.
Run: ``python benchmarks/bench_render.py [--threads 1 2] [--root data/synthetic --scenes 4]``.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from collections.abc import Iterator

import numpy as np
import torch

import roxdrive.render as rendering
from roxdrive.render import BEVConfig, CameraConfig, SceneRenderer
from roxdrive.render_reference import reference_front
from roxdrive.scenes import Polylines, Scene, SceneIndex


def curved_road(s: np.ndarray, offset: float) -> np.ndarray:
    """Global x, y, yaw ``[len(s), 3]`` at arc length ``s`` (m) and lateral ``offset`` (m, left > 0)."""
    yaw = 0.004 * s  # constant curvature: 0.004 1/m (250 m radius)
    x = np.sin(yaw) / 0.004 - offset * np.sin(yaw)
    y = (1 - np.cos(yaw)) / 0.004 + offset * np.cos(yaw)
    return np.stack([x, y, yaw], -1)


def bench_scene(seconds: float = 20.0, rate: float = 12.0, num_agents: int = 30, seed: int = 0) -> Scene:
    """A 20 s scene on ``curved_road`` with ``num_agents`` agents (4 of 5 vehicles, the rest VRUs)."""
    rng = np.random.default_rng(seed)
    T = int(seconds * rate)
    ts = np.arange(T) / rate
    ego = curved_road(12.0 * ts, -1.75)
    pose = np.tile(np.eye(4), (T, 1, 1))
    pose[:, 0, 0], pose[:, 0, 1] = np.cos(ego[:, 2]), -np.sin(ego[:, 2])
    pose[:, 1, 0], pose[:, 1, 1] = np.sin(ego[:, 2]), np.cos(ego[:, 2])
    pose[:, :2, 3] = ego[:, :2]
    s_road = np.linspace(-60.0, 420.0, 481)
    edges = [curved_road(s_road, off)[:, :2] for off in (-3.5, 3.5)]
    categories, sizes, poses = [], [], []
    for a in range(num_agents):
        vehicle = a < num_agents * 4 // 5
        cat = rng.choice(["car", "car", "truck", "bus"]) if vehicle else rng.choice(["pedestrian", "cyclist"])
        size = {"car": (4.5, 1.9, 1.6), "truck": (8.0, 2.5, 3.4), "bus": (11.0, 2.9, 3.2),
                "pedestrian": (0.6, 0.6, 1.8), "cyclist": (1.8, 0.6, 1.7)}[cat]
        lane = rng.choice([-1.75, 1.75]) if vehicle else rng.choice([-5.0, 5.0])
        speed = rng.uniform(8.0, 14.0) if vehicle else rng.uniform(0.8, 4.0)
        direction = 1.0 if lane < 0 else -1.0
        xyyaw = curved_road(rng.uniform(0.0, 300.0) + direction * speed * ts, lane)
        xyyaw[:, 2] += 0.0 if direction > 0 else np.pi
        poses.append(np.concatenate([xyyaw[:, :2], np.zeros((T, 1)), xyyaw[:, 2:]], -1))
        categories.append(cat)
        sizes.append(size)
    valid = np.ones((num_agents, T), bool)
    road_map = {
        "boundary": Polylines.from_list(edges),
        "divider": Polylines.from_list([curved_road(s_road, 0.0)[:, :2]]),
        "lane_centerline": Polylines.from_list([curved_road(s_road, -1.75)[:, :2],
                                                curved_road(s_road, 1.75)[::-1, :2]]),
        "drivable": Polylines.from_list([np.concatenate([edges[0], edges[1][::-1], edges[0][:1]])]),
    }
    return Scene(scene_id="bench", split="train", source="synthetic", frame_rate=rate, timestamps=ts,
                 ego_pose=pose, ego_size=np.array([4.5, 1.9, 1.6], np.float32), command=np.ones(T, np.int8),
                 agent_id=np.array([f"a{i}" for i in range(num_agents)]), agent_category=np.array(categories),
                 agent_size=np.array(sizes, np.float32), agent_pose=np.stack(poses), agent_valid=valid,
                 agent_keyframe=valid.copy(), map=road_map)


RENDERS = ("front", "front, tensor boxes", "reference front", "bev")


@contextlib.contextmanager
def tensor_boxes() -> Iterator[None]:
    """Inside, boxes are ray-cast by the batched tensor ops (``_box_hits_tensor``: the GPU path, and the CPU
    path before the compiled loop ``_box_hits_cpu``)."""
    compiled = rendering._box_hits_cpu
    rendering._box_hits_cpu = rendering._box_hits_tensor
    try:
        yield
    finally:
        rendering._box_hits_cpu = compiled


def front_tensor_boxes(renderer: SceneRenderer, ego: torch.Tensor, frames: torch.Tensor) -> torch.Tensor:
    """``renderer.front`` under ``tensor_boxes``."""
    with tensor_boxes():
        return renderer.front(ego, frames)


def time_renderer(scene: Scene, batch: int, repeats: int) -> dict[str, float]:
    """Wall and CPU seconds of ``SceneRenderer(scene)`` and of each of ``RENDERS`` over every frame (the best of
    ``repeats`` passes, the renders alternating so that a busy machine slows them alike)."""
    out = {}
    start, cpu = time.perf_counter(), time.process_time()
    renderer = SceneRenderer(scene)
    out["build"], out["build_cpu"] = time.perf_counter() - start, time.process_time() - cpu
    out["raster_mib"] = renderer.raster_nbytes / 2**20
    ego = torch.from_numpy(scene.ego_xyyaw())
    frames = torch.arange(scene.num_frames)
    renders = dict(zip(RENDERS, (renderer.front, lambda e, f: front_tensor_boxes(renderer, e, f),
                                 lambda e, f: reference_front(renderer, e, f), renderer.bev), strict=True))
    diff = (renders["front"](ego, frames) - renders["reference front"](ego, frames)).abs()
    out["max_diff"], out["flipped"] = diff.max().item(), (diff.amax(1) > 1e-5).float().mean().item()
    for name, render in renders.items():
        render(ego[:batch], frames[:batch])  # warm-up
        out[name], out[f"{name}_cpu"] = math.inf, math.inf
    pair_frame, table, _ = renderer._box_pairs(*renderer._check_inputs(ego, frames))
    rect = rendering._box_rectangles(table[:, 8:11], table[:, :2], table[:, 5:8], renderer.camera)
    casts = {"boxes compiled": rendering._box_hits_cpu, "boxes tensor ops": rendering._box_hits_tensor}
    for name in casts:
        out[name], out[f"{name}_cpu"] = math.inf, math.inf
    for _ in range(repeats):
        for name, cast in casts.items():  # the box ray-cast alone, every frame's pairs in one call
            start, cpu = time.perf_counter(), time.process_time()
            cast(renderer, len(frames), pair_frame, table[:, :8], *rect)
            out[name] = min(out[name], time.perf_counter() - start)
            out[f"{name}_cpu"] = min(out[f"{name}_cpu"], time.process_time() - cpu)
        for name, render in renders.items():
            start, cpu = time.perf_counter(), time.process_time()
            for lo in range(0, scene.num_frames, batch):
                render(ego[lo : lo + batch], frames[lo : lo + batch])
            out[name] = min(out[name], time.perf_counter() - start)
            out[f"{name}_cpu"] = min(out[f"{name}_cpu"], time.process_time() - cpu)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2], help="torch intra-op thread counts to "
                        "time (default 1 2: a DataLoader worker / the GRPO main process, and a 2-core machine)")
    parser.add_argument("--batch", type=int, default=48, help="frames per render call (default 48)")
    parser.add_argument("--repeats", type=int, default=3, help="timed passes per render (the best is kept)")
    parser.add_argument("--root", default=None, help="time the first --scenes train scenes of this dataset "
                        "(e.g. data/synthetic) instead of the built-in 30-agent curved-road scene")
    parser.add_argument("--scenes", type=int, default=4)
    args = parser.parse_args()
    if args.root:
        index = SceneIndex(args.root)
        scenes = [index.read(e) for e in index.split("train")[: args.scenes]]
    else:
        scenes = [bench_scene()]
    frames = sum(scene.num_frames for scene in scenes)
    camera, bev = CameraConfig(), BEVConfig()  # the defaults SceneRenderer uses
    shapes = {name: f"3x{camera.height}x{camera.width}" for name in RENDERS[:3]} | {"bev": f"6x{bev.size}x{bev.size}"}
    for threads in args.threads:
        torch.set_num_threads(threads)
        totals: dict[str, float] = {}
        for scene in scenes:
            t = time_renderer(scene, args.batch, args.repeats)
            for key, value in t.items():
                totals[key] = max(totals.get(key, 0.0), value) if key in ("max_diff", "flipped") else (
                    totals.get(key, 0.0) + value)
            print(f"{scene.scene_id}: {scene.num_frames} frames, {scene.num_agents} agents; rasters "
                  f"{t['raster_mib']:.1f} MiB with mip-maps; SceneRenderer construction {t['build'] * 1e3:.0f} ms "
                  f"wall, {t['build_cpu'] * 1e3:.0f} ms CPU")
        print(f"{threads} thread(s), batches of {args.batch}, {len(scenes)} scene(s), {frames} frames; fused vs "
              f"reference front: max |diff| {totals['max_diff']:.1e}, pixels differing > 1e-5: "
              f"{100 * totals['flipped']:.3f} %")
        for name in RENDERS:
            # CPU time (all threads) is the figure to trust on a shared machine, where wall time waits
            print(f"  {name:19s} {frames / totals[name]:7.1f} frames/s wall, {totals[name + '_cpu'] / frames * 1e3:5.2f} "
                  f"CPU-ms/frame (output {shapes[name]})")
        print(f"  box ray-cast alone: compiled {totals['boxes compiled_cpu'] * 1e3:.1f} CPU-ms, tensor ops "
              f"{totals['boxes tensor ops_cpu'] * 1e3:.1f} CPU-ms for every frame "
              f"({totals['boxes tensor ops_cpu'] / totals['boxes compiled_cpu']:.1f}x)")
        for old in ("front, tensor boxes", "reference front"):
            print(f"  front speed-up over {old}: {totals[old] / totals['front']:.2f}x wall, "
                  f"{totals[old + '_cpu'] / totals['front_cpu']:.2f}x CPU")


if __name__ == "__main__":
    main()
