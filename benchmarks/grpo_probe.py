"""Bare closed-loop GRPO loop on the training stream, paired with the pretrained planner on the held-out benchmark.

Usage (the rows of docs/grpo.md "Diagnosis"): ``python benchmarks/grpo_probe.py --updates 60 --eval-every 20
[--scale group|batch|none] [--mixed 1] [--mine 1] [--temp 0.5] [--lr 3e-4] [--beta 0.05] [--G 8] [--B 8]``

A quick experiment harness for the knobs of ``GRPOModule`` without Lightning, the AVFE filter or the hard-scene
queue (faithful world model): every update draws ``--B`` windows from the synthetic training stream (seed 0,
train-split indices from 64 on, ``--wps`` windows per scene: ``roxdrive.datamodules.driving.SceneStream``'s scenes), rolls
out ``--G`` sampled sessions each (4 x 12 frames), optionally keeps only groups with mixed failure outcomes
(``--mixed``, dynamic sampling) or only windows the current greedy policy fails (``--mine``), and takes one AdamW
step on Eqs. 9-11 with the advantage divisor ``--scale``, ``--beta`` KL(pi_theta || pi_ref) and ``--lam``
entropy, all at softmax(z / ``--temp``) as the stage computes them; ``--c-fail`` sets the training reward's
terminal cost (the evaluation keeps the paper's -5). The pretrained planner and the policy (every ``--eval-every`` updates and at the end) drive the
held-out episodes of ``configs/eval.yaml`` (the development set: generator seed 1, 200 scenes x 3 episodes) greedily
against the faithful embedded world model; each line pairs them: failures, collisions, lane violations, progress,
DS, flips and the exact sign test.
"""
import argparse
import copy
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from roxdrive import grpo  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.evaluation import episode_starts, episode_summary  # noqa: E402
from roxdrive.metrics.paired import sign_test_pvalue  # noqa: E402
from roxdrive.planner import parameter_groups  # noqa: E402
from roxdrive.render import CameraConfig  # noqa: E402
from roxdrive.rollout import first_decision_rollout, observation_rows, rollout  # noqa: E402
from roxdrive.scenes.synthetic import generate_scene, scene_split  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel  # noqa: E402

STEPS, CHUNK, SPAN, START0 = 4, 12, 48, 8  # the embedded preset; 8 = the first frame with a full history


def arguments() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt")
    p.add_argument("--updates", type=int, default=100)
    p.add_argument("--B", type=int, default=8, help="groups per update")
    p.add_argument("--G", type=int, default=8, help="sessions per group")
    p.add_argument("--lr", type=float, default=3e-4, help="heads; the rest at --bb times this")
    p.add_argument("--bb", type=float, default=0.1)
    p.add_argument("--beta", type=float, default=0.05)
    p.add_argument("--lam", type=float, default=1e-3)
    p.add_argument("--scale", default="group", choices=grpo.ADVANTAGE_SCALES)
    p.add_argument("--mixed", type=int, default=0, help="dynamic sampling: keep only groups with mixed outcomes")
    p.add_argument("--mine", type=int, default=0, help="keep only windows the current greedy policy fails")
    p.add_argument("--mine-chunk", type=int, default=16, help="windows per greedy mining batch")
    p.add_argument("--mine-groups", type=int, default=None, help="with --mine: this many mined groups per update, "
                   "the rest plain windows (default: all --B)")
    p.add_argument("--wps", type=int, default=2, help="windows per streamed scene")
    p.add_argument("--temp", type=float, default=1.0)
    p.add_argument("--eval-scenes", type=int, default=200, help="held-out scenes (the development set: 200)")
    p.add_argument("--eval-episodes", type=int, default=3, help="episodes per held-out scene, --eval-stride apart")
    p.add_argument("--eval-stride", type=int, default=90, help="frames between a scene's episode starts")
    p.add_argument("--eval-seed", type=int, default=1)
    p.add_argument("--eval-every", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--out", default=None, help="save the policy's state_dict here")
    p.add_argument("--eval-only", type=int, default=0)
    p.add_argument("--first-branch", type=int, default=0,
                   help="the G sessions of a window take G distinct first decisions (Gumbel top-G of softmax(z / T))")
    p.add_argument("--cont", default="sample", choices=("sample", "argmax"), help="decisions after the first")
    p.add_argument("--first-only", type=int, default=0, help="the loss reads only the first decision's log-prob")
    p.add_argument("--c-fail", type=float, default=-5.0, help="terminal cost of the training reward (Eq. 8)")
    return p.parse_args()


def evaluate(policy, episodes, scorer) -> dict[str, torch.Tensor]:
    """Greedy outcome of every held-out episode (faithful embedded world model)."""
    scenes, starts = episodes
    policy.eval()
    wm = EmbeddedWorldModel(CameraConfig(), chunk_frames=CHUNK, unfaithful_prob=0.0, seed=0, renderer_cache=64)
    out = {k: [] for k in ("fail", "coll", "lane", "prog", "ds")}
    for lo in range(0, len(scenes), 25):
        e = episode_summary(rollout(policy, wm, scenes[lo:lo + 25], starts[lo:lo + 25], 1, STEPS, scorer, "argmax"))
        for key, field in (("fail", "is_safe"), ("coll", "obj_collision"), ("lane", "lane_violation"),
                           ("prog", "progress"), ("ds", "driving_score")):
            value = e[field].flatten()
            out[key].append(~value if key == "fail" else value)
    policy.train()
    return {k: torch.cat(v) for k, v in out.items()}


def summary(r: dict[str, torch.Tensor], ref: dict[str, torch.Tensor] | None = None) -> str:
    s = (f"fail {int(r['fail'].sum())} coll {int(r['coll'].sum())} lane {int(r['lane'].sum())} "
         f"prog {r['prog'].mean():.3f} DS {r['ds'].mean():.3f}")
    if ref is not None:
        fewer, more = int((ref["fail"] & ~r["fail"]).sum()), int((~ref["fail"] & r["fail"]).sum())
        s += f" | fewer {fewer} more {more} p {sign_test_pvalue(fewer, more):.4f}"
    return s


def stream(args, rng):
    """Training windows: new train-split scenes of seed 0 from index 64 on, ``--wps`` random windows each."""
    index = 64 + args.seed * 100000
    while True:
        if scene_split(0, index) == "train":
            scene = generate_scene(0, index, "train")
            for _ in range(args.wps):
                yield scene, int(rng.integers(START0, scene.num_frames - 1 - SPAN))
        index += 1


def draw_groups(args, policy, wm, windows, scorer, generator) -> tuple[list, int]:
    """``--B`` groups (record, scene row, returns, failed) and the number of windows drawn for them."""
    groups, drawn = [], 0
    while len(groups) < args.B and drawn < 6 * args.B:
        if args.mine:
            chunk = []
            while len(chunk) < (args.B if args.mine_groups is None else args.mine_groups) and drawn < 20 * args.B:
                candidates = [next(windows) for _ in range(args.mine_chunk)]
                drawn += args.mine_chunk
                policy.eval()
                with torch.no_grad():
                    greedy = rollout(policy, wm, [c[0] for c in candidates], torch.tensor([c[1] for c in candidates]),
                                     1, STEPS, scorer, "argmax")
                policy.train()
                failed = greedy.is_failed[:, 0]
                chunk += [c for c, f in zip(candidates, failed.tolist(), strict=True) if f]
            mined = args.B if args.mine_groups is None else args.mine_groups
            chunk = chunk[:mined] + [next(windows) for _ in range(args.B - min(mined, len(chunk)))]
            drawn += args.B - min(mined, len(chunk))
        else:
            chunk = [next(windows) for _ in range(args.B)]
            drawn += args.B
        scenes, starts = [c[0] for c in chunk], torch.tensor([c[1] for c in chunk])
        with torch.no_grad():
            if args.first_branch:  # G distinct first decisions, then ``--cont`` (the stage's ``first`` mode)
                rec, _, _ = first_decision_rollout(policy, wm, scenes, starts, args.G, STEPS, scorer, args.temp,
                                                   generator, history_frames=3, history_stride=4, then=args.cont)
            else:
                rec = rollout(policy, wm, scenes, starts, args.G, STEPS, scorer, "sample", args.temp, generator)
        failed = rec.is_failed  # (B, G)
        returns = grpo.discounted_returns(rec.reward, rec.is_valid, args.gamma)
        for b in range(len(chunk)):
            if not args.mixed or bool(failed[b].any() and (~failed[b]).any()):
                groups.append((rec, b, returns[b], failed[b]))
            if len(groups) >= args.B:
                break
        if not args.mixed:
            break
    return groups, drawn


def main() -> None:
    args = arguments()
    print(vars(args), flush=True)
    torch.manual_seed(args.seed)
    scorer = ScorerConfig.nuscenes()
    train_scorer = ScorerConfig.nuscenes(c_fail=args.c_fail)
    t0 = time.time()
    eval_scenes = [generate_scene(args.eval_seed, i, scene_split(args.eval_seed, i)) for i in range(args.eval_scenes)]
    episodes = episode_starts(eval_scenes, torch.full((len(eval_scenes),), START0), args.eval_episodes,
                              args.eval_stride, SPAN)
    print(f"{len(episodes[0])} held-out episodes (seed {args.eval_seed})", flush=True)
    policy = load_planner(args.planner)
    reference = copy.deepcopy(policy).requires_grad_(False).eval()
    base = evaluate(policy, episodes, scorer)
    print(f"pretrained: {summary(base)}", flush=True)
    if args.eval_only:
        return
    windows = stream(args, np.random.default_rng(args.seed))
    wm = EmbeddedWorldModel(CameraConfig(), chunk_frames=CHUNK, unfaithful_prob=0.0, seed=args.seed, renderer_cache=16)
    optimizer = torch.optim.AdamW(parameter_groups(policy, args.lr, args.bb), lr=args.lr, weight_decay=0.01)
    generator = torch.Generator().manual_seed(args.seed)
    for update in range(1, args.updates + 1):
        tu = time.time()
        groups, drawn = draw_groups(args, policy, wm, windows, train_scorer, generator)
        returns = torch.stack([g[2] for g in groups]).float()  # (n, G)
        failed = torch.stack([g[3] for g in groups])
        keep = torch.ones_like(failed)
        advantage = grpo.group_advantages(returns, keep, scale=args.scale).advantage
        optimizer.zero_grad()
        kl_sum = 0.0
        for (rec, b, _, _), a in zip(groups, advantage, strict=True):
            valid = rec.is_valid[b].clone()  # (G, L)
            if args.first_only:
                valid[:, 1:] = False
            G, L = valid.shape
            rows = torch.arange(b * G * L, (b + 1) * G * L)[valid.flatten()]
            obs = observation_rows(rec.observations(), rows)
            logits = policy(obs).logits / args.temp  # the stage's losses: softmax(z / T) throughout
            with torch.no_grad():
                ref_logits = reference(obs).logits / args.temp
            index = rec.index[b].flatten()[valid.flatten()]
            logp = torch.zeros(G * L).index_put((torch.nonzero(valid.flatten()).flatten(),),
                                                grpo.selected_logprob(logits, index))
            pg = -(a * grpo.rollout_logprob(logp.view(G, L), valid)).mean()
            kl = grpo.categorical_kl(logits, ref_logits).mean()
            loss = (pg + args.beta * kl - args.lam * grpo.categorical_entropy(logits).mean()) / len(groups)
            loss.backward()
            kl_sum += kl.item()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 10.0)
        optimizer.step()
        mixed = float((failed.any(1) & (~failed).any(1)).float().mean())
        print(f"upd {update} groups {len(groups)} drawn {drawn} fail {failed.float().mean():.3f} mixed {mixed:.2f} "
              f"R {returns.mean():.3f} |A| {advantage.abs().mean():.3f} kl {kl_sum / len(groups):.4f} "
              f"{time.time() - tu:.1f}s", flush=True)
        if args.eval_every and update % args.eval_every == 0 and update < args.updates:
            print(f"after {update}: {summary(evaluate(policy, episodes, scorer), base)}", flush=True)
    final = evaluate(policy, episodes, scorer)
    print(f"FINAL after {args.updates}: {summary(final, base)}  total {time.time() - t0:.0f}s", flush=True)
    if args.out:
        torch.save(policy.state_dict(), args.out)


if __name__ == "__main__":
    main()
