"""Does the GRPO gradient improve the policy on the states it is computed on? (a learning check, not a result)

Usage: ``python benchmarks/grpo_fixed_states.py [--planner runs/pretrain/checkpoints/last.ckpt] [--scenes 8]
[--group-size 16] [--updates 12] [--lr 3e-4] [--eval-sessions 24] [--seed 3]``

Draws ``--scenes`` training windows of the embedded default once, then runs ``--updates`` GRPO updates on exactly
those windows (fresh rollouts each update; Eqs. 9-11 with the pretrained planner's parameter groups and AdamW, no
KL, entropy, filter or revision: the bare policy gradient), and reports the mean return and the failure rate
(any terminal event) of ``--eval-sessions`` sampled rollouts per window before and after, drawn with the same
random stream. A correct policy gradient raises the return and lowers the failures on these states within a few
updates; whether that transfers to unseen states is what ``configs/grpo_paper.yaml``'s closed-loop validation measures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from roxdrive.datamodules import DrivingDataModule  # noqa: E402

from roxdrive import grpo  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.planner import parameter_groups  # noqa: E402
from roxdrive.rollout import RolloutRecord, observation_rows, rollout  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel  # noqa: E402

STEPS, CHUNK = 4, 12  # the embedded preset: 4 decision steps x 12 frames


def outcome(record: RolloutRecord) -> tuple[float, float]:
    """Mean discounted return and failure rate (a terminal event) of a record's rollouts."""
    returns = grpo.discounted_returns(record.reward, record.is_valid)
    failed = record.is_failed
    return returns.mean().item(), failed.float().mean().item()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt")
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--group-size", type=int, default=16)
    parser.add_argument("--updates", type=int, default=12)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--eval-sessions", type=int, default=24)
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args()

    dm = DrivingDataModule(task="closed_loop", num_workers=0)
    dm.setup("fit")
    picks = torch.randperm(len(dm.train_dataset), generator=torch.Generator().manual_seed(args.seed))[:args.scenes]
    items = [dm.train_dataset[int(i)] for i in picks]
    scenes, starts = [it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items])
    policy = load_planner(args.planner)
    world_model = EmbeddedWorldModel(dm.camera_config(), chunk_frames=CHUNK, unfaithful_prob=0.0, seed=0)
    scorer = ScorerConfig.nuscenes()

    def evaluate() -> tuple[float, float]:
        with torch.no_grad():
            return outcome(rollout(policy, world_model, scenes, starts, args.eval_sessions, STEPS, scorer, "sample",
                                   1.0, torch.Generator().manual_seed(args.seed + 1)))

    before = evaluate()
    optimizer = torch.optim.AdamW(parameter_groups(policy, args.lr, 0.1), lr=args.lr, weight_decay=0.01)
    generator = torch.Generator().manual_seed(args.seed)
    for update in range(args.updates):
        with torch.no_grad():
            record = rollout(policy, world_model, scenes, starts, args.group_size, STEPS, scorer, "sample", 1.0,
                             generator)
        keep = torch.ones(record.index.shape[:2], dtype=torch.bool)  # (B, G)
        advantage = grpo.group_advantages(grpo.discounted_returns(record.reward, record.is_valid), keep).advantage
        rows = torch.nonzero(record.is_valid.flatten()).flatten()
        logits = policy(observation_rows(record.observations(), rows)).logits  # (N, K)
        logp = torch.zeros(record.is_valid.numel()).index_put(
            (rows,), grpo.selected_logprob(logits, record.index.flatten()[rows]))
        loss = grpo.cl_grpo_loss(advantage.float(), grpo.rollout_logprob(logp.view(record.is_valid.shape),
                                                                         record.is_valid), keep)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optimizer.step()
        batch_return, batch_failed = outcome(record)
        print(f"update {update:3d}: batch return {batch_return:6.3f}  failure rate {batch_failed:.3f}", flush=True)
    after = evaluate()
    print(f"{args.scenes} fixed training windows x {args.eval_sessions} sampled rollouts each:")
    print(f"  before: mean return {before[0]:.3f}, failure rate {before[1]:.3f}")
    print(f"  after {args.updates} updates: mean return {after[0]:.3f}, failure rate {after[1]:.3f}")


if __name__ == "__main__":
    main()
