"""Where should an induced group branch on a greedy failure? Group outcomes by branch point (docs/grpo.md,
"Groups at policy-induced states").

Usage: ``python benchmarks/branch_points.py [--batches 3] [--planner runs/pretrain/checkpoints/last.ckpt]``

The planner drives 64 streamed training windows per batch greedily (as ``selection.scenes: greedy_failures`` mines
them); on (up to 8 per batch of) its failures, a group of G = 8 distinct decisions at T = 0.5, followed greedily, is
rolled out at the logged start (``first``) and at the induced states ``failure_lead`` 0, 1, 2 decisions before
the failing one (``induced``), in the faithful embedded world model. Prints how many groups are mixed (a safe and a
failed rollout: the only groups that teach safety), all failed or all safe, and the branch steps.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roxdrive.datamodules import DrivingDataModule  # noqa: E402

from roxdrive import grpo  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.rollout import group_mode, rollout  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel  # noqa: E402

BRANCH_POINTS = (("logged start (first)", "first", 0), ("failing decision (failure_lead 0)", "induced", 0),
                 ("one before (failure_lead 1)", "induced", 1), ("two before (failure_lead 2)", "induced", 2))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, default=3)
    parser.add_argument("--planner", default=str(REPO / "runs/pretrain/checkpoints/last.ckpt"))
    parser.add_argument("--root", default=str(REPO / "data/synthetic"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    dm = DrivingDataModule(source="synthetic", root=args.root, task="closed_loop", batch_size=64, num_workers=0,
                           rollout_frames=84, train_stream=True, stream_windows_per_scene=2)
    policy = load_planner(args.planner).eval()
    world_model = EmbeddedWorldModel(dm.camera_config(), chunk_frames=12, frame_rate=dm.frame_rate,
                                     context_frames=9, observed_history=(3, 4))
    scorer = ScorerConfig.nuscenes()
    counts = {name: {"mixed": 0, "all failed": 0, "all safe": 0, "windows": 0, "k": []} for name, _, _ in BRANCH_POINTS}
    batches = iter(dm.train_dataloader())
    for b in range(args.batches):
        batch = next(batches)
        greedy = rollout(policy, world_model, batch.scenes, batch.start_frame, 1, 4, scorer, "argmax")
        failed = torch.nonzero(greedy.is_failed[:, 0]).flatten()[:8].tolist()
        scenes, starts = [batch.scenes[i] for i in failed], batch.start_frame[failed]
        for name, mode, lead in BRANCH_POINTS:
            group = group_mode(mode, 8, (0, 1, 2), lead)(policy, world_model, scenes, starts, 4, scorer, 0.5,
                                                         torch.Generator().manual_seed(b), 3, 4)
            is_failed = group.record.is_failed
            out = grpo.group_outcomes(is_failed, torch.ones_like(is_failed))
            c = counts[name]
            c["mixed"] += int(out.is_mixed_group.sum())
            c["all failed"] += int(out.is_all_failed_group.sum())
            c["all safe"] += int(out.is_all_safe_group.sum())
            c["windows"] += len(failed)
            c["k"] += [0] * len(failed) if group.branch_step is None else group.branch_step.tolist()
    print("| branch point | mixed | all failed | all safe | branch steps k |\n|---|---|---|---|---|")
    for name, c in counts.items():
        ks = sorted(set(c["k"]))
        print(f"| {name} | {c['mixed']} / {c['windows']} | {c['all failed']} | {c['all safe']} | "
              f"{ks[0]}-{ks[-1]} |" if ks else f"| {name} | 0 / 0 | | | |")


if __name__ == "__main__":
    main()
