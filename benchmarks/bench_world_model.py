"""Throughput of the embedded world model: ``reset`` + ``step`` over S = B x G sessions, in frames per second.

Generates B synthetic scenes (``roxdrive.scenes.synthetic.generate_scene``, 20 s, 12 Hz), opens G sessions per
scene at frame 24 and steps them with the expert's own future for ``--steps`` chunks of ``--chunk`` frames.
The renderers are built once before timing (a SceneRenderer takes about 2 s to rasterize a scene); then the
reset (observed context frames) and the steps (generated frames) are timed separately.

Usage: ``python benchmarks/bench_world_model.py [--scenes 4] [--group 8] [--steps 4] [--chunk 12]
[--height 64] [--width 128] [--unfaithful-prob 0.5] [--threads 2] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import time

import torch

from roxdrive.render import CameraConfig
from roxdrive.reports import expert_actions
from roxdrive.scenes.synthetic import generate_scene
from roxdrive.world_model import EmbeddedWorldModel


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="B scenes")
    parser.add_argument("--group", type=int, default=8, help="G sessions per scene")
    parser.add_argument("--steps", type=int, default=4, help="chunks per rollout")
    parser.add_argument("--chunk", type=int, default=12, help="frames per chunk")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--unfaithful-prob", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=3, help="timed rollouts (the best is reported)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenes = [generate_scene(0, i, "test") for i in range(args.scenes)]
    wm = EmbeddedWorldModel(CameraConfig(height=args.height, width=args.width), chunk_frames=args.chunk,
                            unfaithful_prob=args.unfaithful_prob, renderer_cache=args.scenes)
    start = time.perf_counter()
    for scene in scenes:
        wm.renderer(scene)
    build = time.perf_counter() - start
    starts = torch.full((args.scenes,), 24, dtype=torch.long)
    S = args.scenes * args.group
    best_reset, best_step = float("inf"), float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        sessions = wm.reset(scenes, starts, args.group)
        t1 = time.perf_counter()
        for _ in range(args.steps):
            actions = torch.stack([expert_actions(scenes[int(b)], int(f), args.chunk)
                                   for b, f in zip(sessions.scene_index, sessions.frame, strict=True)])
            sessions = wm.step(sessions, actions).sessions
        t2 = time.perf_counter()
        best_reset, best_step = min(best_reset, t1 - t0), min(best_step, t2 - t1)
    generated = S * args.steps * args.chunk
    observed = args.scenes * wm.context_frames  # rendered once per scene, shared by its G sessions
    print(f"embedded world model, {args.scenes} scenes x {args.group} sessions = {S} sessions, "
          f"{args.height}x{args.width} front camera, unfaithful_prob {args.unfaithful_prob}, "
          f"{args.threads} threads (best of {args.repeats})")
    print(f"  renderer build      {build:8.2f} s for {args.scenes} scenes (once per scene, cached)")
    print(f"  reset               {best_reset:8.3f} s  ({observed} context frames, {observed / best_reset:7.1f} frames/s)")
    print(f"  {args.steps} steps x {args.chunk}      {best_step:8.3f} s  ({generated} generated frames, "
          f"{generated / best_step:7.1f} frames/s)")
    total = best_reset + best_step
    print(f"  reset + steps       {total:8.3f} s  ({generated / total:7.1f} generated frames/s, "
          f"{S * args.steps / total:6.1f} session-steps/s)")


if __name__ == "__main__":
    main()
