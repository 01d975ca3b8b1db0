"""Throughput of the embedded world model: ``reset`` + ``step`` over S = B x G sessions, against drawing the same
frames directly, in one run.

Generates B synthetic scenes (``roxdrive.scenes.synthetic.generate_scene``, 20 s, 12 Hz), opens G sessions per
scene at frame 24 (a share ``--unfaithful-prob`` of them unfaithful) and steps them with the expert's own future
for ``--steps`` chunks of ``--chunk`` frames. The renderers are built and the expert actions computed before any
timing, so only the world model is timed. In the same run, alternating with the rollouts, it times drawing the
frames those steps drew (the same shown poses and scene frames) with one ``front_views`` call per step, the same
with the boxes ray-cast by batched tensor ops (``bench_render.tensor_boxes``: the path before the compiled loop),
and with the unfused reference renderer (``roxdrive.render_reference``, one call per scene and step): ``step`` divided by
the direct ``front_views`` time is the world model's own overhead.

Usage: ``python benchmarks/bench_world_model.py [--scenes 4] [--group 8] [--steps 4] [--chunk 12]
[--height 64] [--width 128] [--unfaithful-prob 0.5] [--threads 1] [--repeats 3]``
"""

from __future__ import annotations

import argparse
import time

import torch
from bench_render import tensor_boxes

from roxdrive.action_following import expert_actions
from roxdrive.geometry import ego_to_global_xyyaw
from roxdrive.render import CameraConfig, front_views
from roxdrive.render_reference import reference_front
from roxdrive.scenes.synthetic import generate_scene
from roxdrive.world_model import EmbeddedWorldModel


def cpu_seconds(fn) -> float:
    start = time.process_time()
    fn()
    return time.process_time() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=4, help="B scenes")
    parser.add_argument("--group", type=int, default=8, help="G sessions per scene")
    parser.add_argument("--steps", type=int, default=4, help="chunks per rollout")
    parser.add_argument("--chunk", type=int, default=12, help="frames per chunk")
    parser.add_argument("--height", type=int, default=64)
    parser.add_argument("--width", type=int, default=128)
    parser.add_argument("--unfaithful-prob", type=float, default=0.5)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads (the GRPO stage runs 1)")
    parser.add_argument("--repeats", type=int, default=3, help="timed rollouts (the best is reported)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenes = [generate_scene(0, i, "test") for i in range(args.scenes)]
    wm = EmbeddedWorldModel(CameraConfig(height=args.height, width=args.width), chunk_frames=args.chunk,
                            unfaithful_prob=args.unfaithful_prob, renderer_cache=args.scenes)
    start = time.perf_counter()
    renderers = [wm.renderer(scene) for scene in scenes]
    build = time.perf_counter() - start
    starts = torch.full((args.scenes,), 24, dtype=torch.long)
    S, G = args.scenes * args.group, args.group
    scene_of = torch.arange(args.scenes).repeat_interleave(G)  # (S,) scene-major, as reset orders sessions
    actions = [torch.stack([expert_actions(scenes[int(b)], 24 + k * args.chunk, args.chunk) for b in scene_of])
               for k in range(args.steps)]  # (S, chunk, 3) per step, before any timing

    draws = []  # (scene index, shown poses, scene frames) of every step: what the direct renders draw

    def rollout(record: bool) -> tuple[float, float]:
        t0 = time.process_time()
        sessions = wm.reset(scenes, starts, G)
        t1 = time.process_time()
        for k in range(args.steps):
            if record:  # the untimed warm-up: the poses and frames this step draws
                commanded = ego_to_global_xyyaw(actions[k], sessions.ego_xyyaw)
                frames = sessions.frame[:, None] + 1 + torch.arange(args.chunk)
                shown = wm.shown_poses_of(sessions, torch.arange(S), commanded)
                draws.append((scene_of[:, None].expand(frames.shape).reshape(-1), shown.reshape(-1, 3),
                              frames.reshape(-1)))
            sessions = wm.step(sessions, actions[k]).sessions
        return t1 - t0, time.process_time() - t1

    rollout(record=True)  # warm-up, and the frames to draw directly
    best = dict(reset=float("inf"), step=float("inf"), direct=float("inf"), tensor=float("inf"), reference=float("inf"))
    for _ in range(args.repeats):
        reset_s, step_s = rollout(record=False)
        best["reset"], best["step"] = min(best["reset"], reset_s), min(best["step"], step_s)
        best["direct"] = min(best["direct"], cpu_seconds(lambda: [front_views(renderers, *d) for d in draws]))
        with tensor_boxes():
            best["tensor"] = min(best["tensor"], cpu_seconds(lambda: [front_views(renderers, *d) for d in draws]))
        best["reference"] = min(best["reference"], cpu_seconds(lambda: [
            reference_front(renderers[b], pose[index == b], frame[index == b])
            for index, pose, frame in draws for b in range(args.scenes)]))
    generated = S * args.steps * args.chunk
    observed = args.scenes * wm.context_frames  # rendered once per scene, shared by its G sessions
    print(f"embedded world model, {args.scenes} scenes x {G} sessions = {S} sessions, {args.height}x{args.width} "
          f"front camera, unfaithful_prob {args.unfaithful_prob} ({int((~wm.reset(scenes, starts, G).state['is_faithful']).sum())}"
          f"/{S} unfaithful in the last draw), {args.threads} thread(s), CPU seconds, best of {args.repeats}")
    print(f"  renderer build              {build:8.2f} s wall for {args.scenes} scenes (once per scene, cached)")
    print(f"  reset                       {best['reset']:8.3f} s  ({observed} context frames, "
          f"{observed / best['reset']:7.1f} frames/s)")
    for name, label in (("step", f"{args.steps} steps x {args.chunk}"), ("direct", "same frames, front_views"),
                        ("tensor", "same, tensor-op boxes"), ("reference", "same frames, reference")):
        print(f"  {label:27s} {best[name]:8.3f} s  ({generated} frames, {generated / best[name]:7.1f} frames/s)")
    print(f"  step / drawing directly     {best['step'] / best['direct']:8.2f} x")
    print(f"  tensor-op boxes / compiled  {best['tensor'] / best['direct']:8.2f} x")
    print(f"  reference / front_views     {best['reference'] / best['direct']:8.2f} x")


if __name__ == "__main__":
    main()
