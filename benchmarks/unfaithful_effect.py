"""What does each kind of world-model error do to the decisions an induced group trains? (docs/grpo.md, "Groups
at policy-induced states"; issue: GRPO at policy-induced states.)

Usage: ``python benchmarks/unfaithful_effect.py [--batches 2] [--windows 16] [--planner runs/pretrain/...]``

The same streamed training windows are rolled out as ``induced`` groups (G = 8 distinct decisions at T = 0.5,
``branch_steps`` [0, 1, 2], ``failure_lead`` 2, the same random draws) once in the faithful embedded world model and
once per error kind in a world model whose every session is unfaithful with that kind. The embedded model's lies are
in the pictures only (the commanded poses are scored against the log), so a kind changes the trained decisions
through what the policy sees: the greedy prefix and the branch point, the branch observation, the continuation.
Per kind, the rows give: the windows whose branch step moved; among the windows that branch at the same step
with the same G decisions, how often a decision's advantage (its return minus the group mean, Eq. 9's sign) has
the faithful world's sign, and how often the group's best decision is the faithful world's best.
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
from roxdrive.rollout import group_mode  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import ERROR_KINDS, EmbeddedWorldModel  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, default=2)
    parser.add_argument("--windows", type=int, default=16, help="windows per batch")
    parser.add_argument("--planner", default=str(REPO / "runs/pretrain/checkpoints/last.ckpt"))
    parser.add_argument("--root", default=str(REPO / "data/synthetic"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    dm = DrivingDataModule(source="synthetic", root=args.root, task="closed_loop", batch_size=args.windows,
                           num_workers=0, rollout_frames=84, train_stream=True, stream_windows_per_scene=2)
    policy = load_planner(args.planner).eval()
    scorer, mode = ScorerConfig.nuscenes(), group_mode("induced", 8, (0, 1, 2), 2)
    kinds = ("faithful", *ERROR_KINDS)
    groups: dict[str, list] = {kind: [] for kind in kinds}
    batches = iter(dm.train_dataloader())
    for b in range(args.batches):
        batch = next(batches)
        for kind in kinds:
            world = EmbeddedWorldModel(dm.camera_config(), chunk_frames=12, frame_rate=dm.frame_rate, context_frames=9,
                                       unfaithful_prob=0.0 if kind == "faithful" else 1.0,
                                       error_kinds=ERROR_KINDS if kind == "faithful" else (kind,), seed=b,
                                       observed_history=(3, 4))
            group = mode(policy, world, batch.scenes, batch.start_frame, 4, scorer, 0.5,
                         torch.Generator().manual_seed(b), 3, 4)
            returns = grpo.discounted_returns(group.record.reward, group.record.is_valid, 0.99)  # (B, G)
            groups[kind] += [(int(k), group.record.index[w, :, 0].tolist(), returns[w]) for w, k in
                             enumerate(group.branch_step.tolist())]
    print("| world model | windows | branch step moved | compared groups | advantage sign as faithful | best "
          "decision as faithful |\n|---|---|---|---|---|---|")
    for kind in kinds:
        moved, same_sign, signs, same_best, compared = 0, 0, 0, 0, 0
        for (k0, d0, r0), (k, d, r) in zip(groups["faithful"], groups[kind], strict=True):
            if k != k0:
                moved += 1
                continue
            if sorted(d) != sorted(d0):
                continue
            order0, order = torch.tensor(d0).argsort(), torch.tensor(d).argsort()
            a0, a = (r0 - r0.mean())[order0], (r - r.mean())[order]  # by decision index
            compared += 1
            informative = a0.abs() > 1e-6
            same_sign += int(((a0 > 0) == (a > 0))[informative].sum())
            signs += int(informative.sum())
            same_best += int(a0.argmax() == a.argmax())
        n = len(groups[kind])
        print(f"| {kind} | {n} | {moved} | {compared} | {same_sign} / {signs} "
              f"({100 * same_sign / max(signs, 1):.0f} %) | {same_best} / {compared} |")


if __name__ == "__main__":
    main()
