"""How much of a GRPO batch can teach safety? Group statistics of a planner on the training stream (docs/grpo.md).

Usage: ``python benchmarks/grpo_diagnosis.py [--planner runs/pretrain/checkpoints/last.ckpt]
[--avfe runs/avfe/checkpoints/last.ckpt] [--windows 64] [--group-size 4] [--unfaithful-prob 0.3] [--eta 0.75]``

Rolls the planner out as ``configs/grpo_paper.yaml`` does (G sampled sessions per window at T = 1, 4 x 12 frames, the
embedded world model with ``--unfaithful-prob`` unfaithful sessions) on the first ``--windows`` windows of the
synthetic training stream (``roxdrive.datamodules.driving.SceneStream``), filters with the AVFE at ``--eta`` (Algorithm 2),
and prints, with and without the filter:

* the share of groups whose kept rollouts are mixed (a failure and a safe one), all safe, all failed, skipped;
* for each advantage scale of Eq. 9 (``group``, ``batch``, ``none``), the share of the total |A| that all-safe
  groups carry (advantages that rank progress and comfort, not safety) and that mixed groups carry;
* the AVFE's keep rate on faithful and on unfaithful sessions (the world model's own error draw) among the
  eligible ones.
The same statistics are logged per update by ``GRPOModule`` (``train/*_group_fraction``,
``train/*_advantage_share``, ``train/avfe_*``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from roxdrive.callbacks import AVFEFilter  # noqa: E402
from roxdrive.datamodules import DrivingDataModule  # noqa: E402
from roxdrive.datamodules.driving import SceneStream, collate  # noqa: E402

from roxdrive import grpo  # noqa: E402
from roxdrive.avfe import AVFE  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.rollout import rollout  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel  # noqa: E402

STEPS, CHUNK = 4, 12  # configs/grpo_paper.yaml


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt")
    parser.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt")
    parser.add_argument("--windows", type=int, default=64)
    parser.add_argument("--group-size", type=int, default=4)
    parser.add_argument("--unfaithful-prob", type=float, default=0.3)
    parser.add_argument("--eta", type=float, default=0.75)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    dm = DrivingDataModule(task="closed_loop", num_workers=0)
    stream = iter(SceneStream(dm.synthetic_seed, dm.synthetic_scenes, dm.stream_windows_per_scene, args.batch_size,
                              dm.window_spec(), dm.synthetic_duration_s))
    policy = load_planner(args.planner).eval()
    world_model = EmbeddedWorldModel(dm.camera_config(), chunk_frames=CHUNK, unfaithful_prob=args.unfaithful_prob,
                                     context_frames=(dm.history_frames - 1) * dm.history_stride + 1, seed=args.seed)
    avfe = AVFEFilter.from_estimator(AVFE.from_checkpoint(args.avfe).estimate_trajectory, eta=args.eta, seed=args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    scorer = ScorerConfig.nuscenes()
    parts: dict[str, list[torch.Tensor]] = {k: [] for k in ("returns", "failed", "ran", "faithful", "eligible", "truth")}
    for _ in range(0, args.windows, args.batch_size):
        batch = collate([next(stream) for _ in range(args.batch_size)])
        with torch.no_grad():
            record = rollout(policy, world_model, batch.scenes, batch.start_frame, args.group_size, STEPS, scorer,
                             "sample", 1.0, generator, dm.history_frames, dm.history_stride)
        verdict = avfe.filter(record)
        parts["returns"].append(grpo.discounted_returns(record.reward, record.is_valid))
        parts["failed"].append(record.is_failed)
        parts["ran"].append(~record.is_session_failed)
        parts["faithful"].append(verdict.is_faithful)
        parts["eligible"].append(verdict.is_eligible)
        parts["truth"].append(record.is_faithful)
    returns, failed, ran, faithful, eligible, truth = (torch.cat(parts[k]) for k in
                                                       ("returns", "failed", "ran", "faithful", "eligible", "truth"))
    print(f"{len(returns)} training-stream windows x G = {args.group_size} sampled sessions ({args.planner}; "
          f"{args.unfaithful_prob:.0%} unfaithful sessions, AVFE eta {args.eta})")
    print("| kept group | mixed | all safe | all failed | skipped (<= 1 kept) | all-safe share of |A|: group / "
          "batch / none | mixed share of |A|: group / batch / none |")
    print("|---|---|---|---|---|---|---|")
    for name, keep in (("every rollout", ran), ("AVFE filter", ran & faithful)):
        outcomes = grpo.group_outcomes(failed, keep)
        skipped = keep.sum(-1) <= 1
        shares = {scale: grpo.group_advantages(returns, keep, scale=scale).advantage for scale in grpo.ADVANTAGE_SCALES}
        safe = " / ".join(f"{grpo.advantage_share(a, outcomes.is_all_safe_group):.2f}" for a in shares.values())
        mixed = " / ".join(f"{grpo.advantage_share(a, outcomes.is_mixed_group):.2f}" for a in shares.values())
        print(f"| {name} | {outcomes.is_mixed_group.float().mean():.2f} | {outcomes.is_all_safe_group.float().mean():.2f} "
              f"| {outcomes.is_all_failed_group.float().mean():.2f} | {skipped.float().mean():.2f} | {safe} | {mixed} |")
    judged = ran & eligible
    print(f"\nAVFE keep rate among eligible sessions: faithful {faithful[judged & truth].float().mean():.2f} "
          f"({int((judged & truth).sum())}), unfaithful {faithful[judged & ~truth].float().mean():.2f} "
          f"({int((judged & ~truth).sum())}); eligible {eligible[ran].float().mean():.2f} of the sessions that ran; "
          f"sampled failure rate {failed[ran].float().mean():.3f}")


if __name__ == "__main__":
    main()
