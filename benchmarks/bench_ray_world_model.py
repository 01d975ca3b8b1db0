"""The Ray actor pool's own cost and scaling (``roxdrive.ray_world_model.RayWorldModel``), in one run.

1. Scaling: ``FixedLatencyWorldModel`` (``--latency`` s of sleep per scene and chunk: a video model that generates
   one scene's session group per forward pass) in-process and on pools of 1, 2, 4 and 8 actors, each rollout of
   ``--scenes`` x ``--group`` sessions and ``--steps`` chunks; throughput in session-chunks/s and as a ratio to
   in-process (target: >= 0.8 N at N = 2, 4, 8).
2. Dispatch overhead: the same stand-in at zero latency (64 x 128 frames) on 1 actor against in-process: the extra
   wall time of a step per session-chunk (target: <= 2 ms), and whether the frames a step returns lie in Ray's
   object store (a read-only numpy array there: no pickled copy).
3. The embedded world model (synthetic scenes, the expert's actions) in-process and on 1 and 2 actors.

Wall clock, best of ``--repeats`` rollouts after a warm-up; starts a local Ray (127.0.0.1, no dashboard).
Usage: ``python benchmarks/bench_ray_world_model.py [--latency 0.1] [--scenes 8] [--group 4] [--steps 3]
[--repeats 3] [--actors 1 2 4 8] [--height 64] [--width 128] [--observed-history]``
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np
import torch

from roxdrive.action_following import expert_actions
from roxdrive.geometry import ego_to_global_xyyaw
from roxdrive.ray_world_model import (
    FixedLatencyWorldModel,
    RayWorldModel,
    _tensor,
    import_ray,
    pack_sessions,
    session_rows,
    start_local_ray,
)
from roxdrive.render import CameraConfig
from roxdrive.scenes.synthetic import generate_scene
from roxdrive.world_model import EmbeddedWorldModel

STAND_IN = "roxdrive.ray_world_model.FixedLatencyWorldModel"


def rollout_seconds(wm, scenes, starts, group: int, actions: list[torch.Tensor], repeats: int) -> float:
    """Best wall time of ``reset`` + ``len(actions)`` steps, after one warm-up rollout."""
    best = float("inf")
    for repeat in range(repeats + 1):
        start = time.perf_counter()
        sessions = wm.reset(scenes, starts, group)
        for action in actions:
            sessions = wm.step(sessions, action).sessions
        if repeat:
            best = min(best, time.perf_counter() - start)
    return best


def step_seconds(wm, scenes, starts, group: int, action: torch.Tensor, repeats: int) -> float:
    """Best wall time of one ``step`` from a fresh ``reset`` (the reset untimed)."""
    best = float("inf")
    for repeat in range(repeats + 1):
        sessions = wm.reset(scenes, starts, group)
        start = time.perf_counter()
        wm.step(sessions, action)
        if repeat:
            best = min(best, time.perf_counter() - start)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--latency", type=float, default=0.1, help="stand-in seconds per scene and chunk")
    parser.add_argument("--scenes", type=int, default=8, help="B scenes")
    parser.add_argument("--group", type=int, default=4, help="G sessions per scene")
    parser.add_argument("--steps", type=int, default=3, help="chunks per rollout")
    parser.add_argument("--chunk", type=int, default=12, help="frames per chunk")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--height", type=int, default=64, help="frame height (pixels)")
    parser.add_argument("--width", type=int, default=128, help="frame width (pixels)")
    parser.add_argument("--observed-history", action="store_true",
                        help="the stand-ins draw only the planner's frames (3 of 12, configs/grpo.yaml's setting)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    start_local_ray(num_cpus=max(args.actors) + 2)
    ray = import_ray()
    scenes = [generate_scene(0, i, "test") for i in range(args.scenes)]
    starts = torch.full((args.scenes,), 24, dtype=torch.long)
    S, G, chunk = args.scenes * args.group, args.group, args.chunk
    scene_of = torch.arange(args.scenes).repeat_interleave(G)
    actions = [torch.stack([expert_actions(scenes[int(b)], 24 + k * chunk, chunk) for b in scene_of])
               for k in range(args.steps)]  # (S, chunk, 3) per step
    work = S * args.steps  # session-chunks per rollout
    print(f"{args.scenes} scenes x {G} sessions = {S} sessions, {args.steps} steps x {chunk} frames, {args.height}x{args.width} frames "
          f"({'the planner' + chr(39) + 's 3 of 12 drawn' if args.observed_history else 'all drawn'}); wall clock, best "
          f"of {args.repeats}")

    # 1. scaling with the fixed-latency stand-in
    drawn = dict(observed_history=[3, 4]) if args.observed_history else {}
    size = dict(height=args.height, width=args.width)
    stand_in = dict(latency_s=args.latency, chunk_frames=chunk, **size, **drawn)
    base = rollout_seconds(FixedLatencyWorldModel(**stand_in), scenes, starts, G, actions, args.repeats)
    print(f"\n1. stand-in, {args.latency * 1e3:.0f} ms per scene and chunk")
    print(f"   in-process      {base:7.3f} s  {work / base:7.1f} session-chunks/s  1.00x")
    for n in args.actors:
        pool = RayWorldModel(STAND_IN, stand_in, num_actors=n, num_cpus=0.5)
        seconds = rollout_seconds(pool, scenes, starts, G, actions, args.repeats)
        print(f"   {n} actor(s)      {seconds:7.3f} s  {work / seconds:7.1f} session-chunks/s  {base / seconds:.2f}x "
              f"(target >= {0.8 * n:.1f}x)")
        pool.shutdown()

    # 2. dispatch overhead, zero-cost stand-in
    zero = dict(latency_s=0.0, chunk_frames=chunk, **size, **drawn)
    local = step_seconds(FixedLatencyWorldModel(**zero), scenes, starts, G, actions[0], args.repeats * 3)
    pool = RayWorldModel(STAND_IN, zero, num_actors=1, num_cpus=0.5)
    remote = step_seconds(pool, scenes, starts, G, actions[0], args.repeats * 3)
    sessions = pool.reset(scenes, starts, G)  # one step's call, by hand: what moves, and how
    part, _ = session_rows(sessions, torch.arange(S), video=False, history=pool.reads_history)
    packed = pack_sessions(part, [pool._key(scene) for scene in scenes])
    commanded = ego_to_global_xyyaw(actions[0], sessions.ego_xyyaw)
    frame_of = sessions.frame[:, None] + 1 + torch.arange(chunk)
    out = ray.get(pool.actors[0].generate.remote(packed, commanded.numpy(), frame_of.numpy()))
    frames = out["frames"]
    in_store = not frames.flags.writeable and not frames.flags.owndata
    arrays = [a for a in packed.values() if isinstance(a, np.ndarray)] + list(packed["state"].values())
    moved = sum(a.nbytes for a in arrays) + frames.nbytes
    print(f"\n2. dispatch overhead, zero-cost stand-in, 1 actor: a step of {S} sessions {local * 1e3:.1f} ms in-process, "
          f"{remote * 1e3:.1f} ms on the pool: {(remote - local) / S * 1e3:.2f} ms per session-chunk (target <= 2 ms); "
          f"{moved / 2**20:.1f} MiB moved per step (sessions without their video{'' if pool.reads_history else ' or history'}, commanded chunks, frames); returned frames {frames.shape} {frames.dtype} read-only in the "
          f"object store (no pickled copy): {in_store}; as a tensor without a copy: "
          f"{_tensor(frames, torch.device('cpu')).data_ptr() == frames.ctypes.data}")
    pool.shutdown()

    # 3. the embedded world model
    camera = CameraConfig(height=args.height, width=args.width)
    embedded = dict(camera=dataclasses.asdict(camera), chunk_frames=chunk, renderer_cache=args.scenes)
    base = rollout_seconds(EmbeddedWorldModel(camera, chunk_frames=chunk, renderer_cache=args.scenes),
                           scenes, starts, G, actions, args.repeats)
    print("\n3. embedded world model, 1 torch thread per process (renderers cached after the warm-up)")
    print(f"   in-process      {base:7.3f} s  {work / base:7.1f} session-chunks/s  1.00x")
    for n in (1, 2):
        pool = RayWorldModel(init_args=embedded, num_actors=n, num_cpus=1.0)
        seconds = rollout_seconds(pool, scenes, starts, G, actions, args.repeats)
        print(f"   {n} actor(s)      {seconds:7.3f} s  {work / seconds:7.1f} session-chunks/s  {base / seconds:.2f}x")
        pool.shutdown()
    ray.shutdown()


if __name__ == "__main__":
    main()
