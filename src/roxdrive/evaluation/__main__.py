"""The command line ``python -m roxdrive.evaluation {action-following, closed-loop, headroom, filter-quality}``:

- ``action-following --avfe runs/avfe/checkpoints/last.ckpt`` (paper Table 2, ``roxdrive.action_following``);
- ``closed-loop --planner runs/pretrain/checkpoints/last.ckpt constant_velocity``: the closed-loop table of
  several planners on the same episodes, each paired with the first (``roxdrive.evaluation.compare_planners``:
  the episodes it turns from failed to safe and back, and the exact sign test of those flips);
- ``headroom --config configs/eval.yaml``: for each greedy failure, is any sampled rollout or first-step candidate
  safe (``roxdrive.headroom``, docs/grpo.md);
- ``filter-quality --avfe runs/avfe/checkpoints/last.ckpt --config configs/eval.yaml``: how well the AVFE filter
  keeps faithful and rejects unfaithful policy-driven sessions, per error kind (``roxdrive.filter_quality``,
  docs/avfe.md).

The data come from the DataModule named by ``--datamodule`` (a class path; by default
``roxdrive.datamodules.DrivingDataModule``), built from the data options. Nothing imports this module but
``python -m``: it is the command-line layer, above evaluation, headroom and the reports (so the package has no
import cycle), and with ``roxdrive.vocabulary.__main__`` the one place in the package that imports the DataModule.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import torch
from torch import Tensor

from roxdrive.action_following import action_following
from roxdrive.batches import build_datamodule
from roxdrive.checkpoints import weights_hash
from roxdrive.datamodules import DrivingDataModule
from roxdrive.errors import DEBUG_ENV, argparse_options, debug_requested, readable_errors
from roxdrive.evaluation import (
    CONSTANT_VELOCITY,
    PRESETS,
    compare_planners,
    config_episodes,
    episode_starts,
    load_eval_planner,
)
from roxdrive.filter_quality import filter_quality
from roxdrive.headroom import headroom
from roxdrive.scenes import Scene
from roxdrive.scoring import ScorerConfig
from roxdrive.tables import format_comparison, format_table, write_table
from roxdrive.world_model import embedded_world_model


def _split_items(args: argparse.Namespace, frames: int) -> tuple[object, list[Scene], Tensor]:
    """The DataModule of the CLI's data options and its ``closed_loop`` scenes and start frames of ``args.split``."""
    options = dict(source=args.source, root=args.root, task="closed_loop", rollout_frames=frames,
                   image_height=args.image_height, image_width=args.image_width, hfov_deg=args.hfov_deg,
                   max_scenes=args.max_scenes, num_workers=0)
    dm = DrivingDataModule(**options) if args.datamodule is None else build_datamodule(args.datamodule, **options)
    dm.setup("validate" if args.split == "val" else "test")
    dataset = dm.datasets[args.split]
    items = [dataset[i] for i in range(len(dataset))]
    return dm, [it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items])


def _headroom_main(args: argparse.Namespace) -> None:
    dm, scenes, starts, steps, chunk = config_episodes(args.config)
    planner = load_eval_planner(args.planner, max(36, chunk))
    result = headroom(planner, lambda: embedded_world_model(dm, chunk), scenes, starts, steps, ScorerConfig.nuscenes(),
                      args.samples, args.temperature, args.batch_size, args.seed, dm.history_frames, dm.history_stride)
    print(f"Headroom of {args.planner} on the {len(scenes)} episodes of {args.config} ({steps} x {chunk} frames): for "
          f"each greedy failure, {args.samples} sampled rollouts at T = {args.temperature:g} and every one of the "
          f"{planner.num_anchors} candidates as the first decision (then greedy)")
    rows = {args.planner: {k: float(v) for k, v in result.summary().items()}}
    print(format_table(rows, "planner"))
    if args.out:
        for path in write_table(rows, args.out, "headroom", "planner"):
            print(f"wrote {path}")


def _action_following_main(args: argparse.Namespace) -> None:
    from roxdrive.avfe import AVFE

    dm, scenes, starts = _split_items(args, args.frames)
    avfe = AVFE.from_checkpoint(args.avfe)
    rows = action_following(avfe, scenes, starts, dm.camera_config(), args.unfaithful_prob, args.frames,
                            args.chunk_frames, args.batch_size, args.seed, args.group_size)
    print(f"World-model action following ({len(scenes)} test scenes, {args.frames} frames, AVFE {args.avfe})")
    print(format_table(rows, "video"))
    if args.out:
        for path in write_table(rows, args.out, "action_following", "video"):
            print(f"wrote {path}")


def _closed_loop_main(args: argparse.Namespace) -> None:
    if args.config is not None:  # a held-out set of the benchmark protocol: its episodes and preset
        dm, scenes, starts, steps, chunk = config_episodes(args.config)
        where = f"{args.config} ({dm.root})"
    else:
        steps, chunk = PRESETS[args.preset]
        dm, scenes, starts = _split_items(args, steps * chunk)
        scenes, starts = episode_starts(scenes, starts, args.episodes_per_scene, args.episode_stride, steps * chunk)
        where = f"the {args.split} split of {args.root}"
    scorer = ScorerConfig.inhouse() if args.preset == "inhouse" else ScorerConfig.nuscenes()
    planners = {spec: load_eval_planner(spec, max(36, chunk)) for spec in args.planner}
    rows = compare_planners(planners, lambda: embedded_world_model(dm, chunk, args.unfaithful_prob, args.seed), scenes,
                            starts, steps, scorer, args.batch_size,
                            dm.history_frames, dm.history_stride)
    rows = {f"{name} [{weights_hash(planners[name])}]": row for name, row in rows.items()}
    print(f"Closed-loop evaluation ({len(scenes)} episodes on {len({s.scene_id for s in scenes})} scenes of {where}: "
          f"{steps} steps x {chunk} frames, argmax, embedded world model unfaithful_prob {args.unfaithful_prob:g}; "
          f"each planner is paired with {args.planner[0]}, the reference)")
    print(format_comparison(rows) if len(rows) > 1 else format_table(rows, "planner"))
    if args.out:
        for path in write_table(rows, args.out, "closed_loop", "planner"):
            print(f"wrote {path}")


def _filter_quality_main(args: argparse.Namespace) -> None:
    from roxdrive.avfe import AVFE

    dm, scenes, starts, steps, chunk = config_episodes(args.config)
    scenes, starts = scenes[:args.episodes], starts[:args.episodes]
    planner = load_eval_planner(args.planner, max(36, chunk))
    avfe = AVFE.from_checkpoint(args.avfe).eval()
    world_model = embedded_world_model(dm, chunk, args.unfaithful_prob, args.seed, every_frame=True)
    rows = filter_quality(planner, avfe.estimate_trajectory, world_model, scenes, starts, steps, args.group_size,
                          args.eta, args.temperature, args.batch_size, args.seed, dm.history_frames, dm.history_stride,
                          sampler_steps=args.sampler_steps, reference_steps=args.reference_steps)
    print(f"AVFE filter quality ({args.avfe}, eta {args.eta:g}, {args.sampler_steps} Euler steps) on {len(scenes)} "
          f"episodes of {args.config} x {args.group_size} sessions sampled at T = {args.temperature:g} by "
          f"{args.planner}, embedded world model unfaithful_prob {args.unfaithful_prob:g}; eligible sessions only")
    print(format_table(rows, "drawn"))
    if args.out:
        for path in write_table(rows, args.out, "filter_quality", "drawn"):
            print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m roxdrive.evaluation {action-following, closed-loop, headroom} [options]`` (paper Tables 2 and
    3-4, and the headroom of docs/grpo.md)."""
    parser = argparse.ArgumentParser(prog="python -m roxdrive.evaluation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=f"show the traceback of an error (or {DEBUG_ENV}=1)")
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--datamodule", default=None, help="class path of the DataModule the data come from "
                      "(default: roxdrive.datamodules.DrivingDataModule)")
    data.add_argument("--source", default="synthetic", help="DataModule source (synthetic | scenes | nuscenes)")
    data.add_argument("--root", default="data/synthetic", help="dataset folder")
    data.add_argument("--image-height", type=int, default=64)
    data.add_argument("--image-width", type=int, default=128)
    data.add_argument("--hfov-deg", type=float, default=100.0)
    data.add_argument("--split", choices=("val", "test"), default="test", help="the scenes' split")
    data.add_argument("--max-scenes", type=int, default=None, help="use the first N scenes of the split")
    data.add_argument("--batch-size", type=int, default=8)
    data.add_argument("--seed", type=int, default=0, help="seed of the world model's error draws (and AVFE noise)")
    data.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    sub = parser.add_subparsers(dest="command", required=True)
    af = sub.add_parser("action-following", parents=[data],
                        help="AVFE read-back of world-model videos (paper Table 2)")
    af.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt", help="AVFE stage checkpoint")
    af.add_argument("--unfaithful-prob", type=float, nargs="+", default=[0.0, 0.5],
                    help="embedded world-model rows, one per unfaithfulness probability")
    af.add_argument("--frames", type=int, default=48, help="commanded frames per video (the AVFE window - 1)")
    af.add_argument("--chunk-frames", type=int, default=12, help="world-model frames per step")
    af.add_argument("--group-size", type=int, default=4, help="world-model sessions (videos) per scene")
    cl = sub.add_parser("closed-loop", parents=[data],
                        help="closed-loop table of several planners on the embedded world model (Tables 3-4)")
    cl.add_argument("--planner", nargs="+", default=["runs/pretrain/checkpoints/last.ckpt", CONSTANT_VELOCITY],
                    help=f"pretrain / grpo checkpoints or {CONSTANT_VELOCITY}, one table row each")
    cl.add_argument("--preset", choices=sorted(PRESETS), default="embedded", help="steps x frames per step")
    cl.add_argument("--unfaithful-prob", type=float, default=0.0, help="the embedded world model's error rate")
    cl.add_argument("--episodes-per-scene", type=int, default=1, help="episodes per scene (the GRPO validation: 16)")
    cl.add_argument("--episode-stride", type=int, default=12, help="frames between a scene's episode starts")
    cl.add_argument("--config", default=None, help="take the episodes (and preset) of this test config instead of the "
                    "data options: configs/eval.yaml (the development set) or configs/eval_test.yaml (the test set)")
    hr = sub.add_parser("headroom", help="for each greedy failure: is any sampled rollout or first-step candidate "
                        "safe, and is the failure at fault (docs/grpo.md)")
    hr.add_argument("--config", default="configs/eval.yaml", help="the test config whose episodes to search")
    hr.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt", help="pretrain / grpo checkpoint")
    hr.add_argument("--samples", type=int, default=16, help="sampled rollouts per failure")
    hr.add_argument("--temperature", type=float, default=1.0, help="sampling temperature")
    hr.add_argument("--batch-size", type=int, default=8, help="episodes per greedy rollout batch")
    hr.add_argument("--seed", type=int, default=0, help="seed of the sampling generator")
    hr.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    fq = sub.add_parser("filter-quality", help="the AVFE filter's verdicts on policy-driven sessions against the world "
                        "model's own error draw, per error kind (docs/avfe.md)")
    fq.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt", help="AVFE stage checkpoint")
    fq.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt", help="pretrain / grpo checkpoint")
    fq.add_argument("--config", default="configs/eval.yaml", help="the held-out set whose episodes to drive")
    fq.add_argument("--episodes", type=int, default=None, help="the first N episodes (default: all)")
    fq.add_argument("--group-size", type=int, default=4, help="sessions per episode, sampled")
    fq.add_argument("--temperature", type=float, default=1.0, help="sampling temperature")
    fq.add_argument("--unfaithful-prob", type=float, default=0.5, help="share of unfaithful sessions (every kind)")
    fq.add_argument("--eta", type=float, default=0.75, help="the filter's threshold on S_g (Eq. 22)")
    fq.add_argument("--sampler-steps", type=int, default=10, help="Euler steps of the AVFE sampler")
    fq.add_argument("--reference-steps", type=int, default=None, help="also judge every session with this many Euler "
                    "steps and print the share of eligible sessions whose verdict agrees")
    fq.add_argument("--batch-size", type=int, default=8, help="episodes per rollout batch")
    fq.add_argument("--seed", type=int, default=0, help="seed of the sampling, the error draws and the AVFE noise")
    fq.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    mains = {"action-following": _action_following_main, "closed-loop": _closed_loop_main, "headroom": _headroom_main,
             "filter-quality": _filter_quality_main}
    with readable_errors(debug, argparse_options(args)):
        mains[args.command](args)


if __name__ == "__main__":
    main()
