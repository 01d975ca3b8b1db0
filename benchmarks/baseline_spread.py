"""How wide is the pretrained baseline's spread? Pretraining seeds x thread counts on the development set.

Usage: ``python benchmarks/baseline_spread.py [--seeds 0 1 2] [--threads 1 2] [--eval-config configs/eval.yaml]
[--reference runs/pretrain/checkpoints/last.ckpt]``

Trains ``configs/pretrain.yaml`` once per (seed, thread count) with ``OMP_NUM_THREADS=<threads> python train.py fit
--config configs/pretrain.yaml --seed_everything <seed>`` into ``runs/spread/pretrain_s<seed>_t<threads>/`` (one run
after the other, each alone; a run whose ``last.ckpt`` exists is not trained again), every run on the default
chain's vocabulary (``runs/pretrain/vocabulary.npz``: the spread is the training's, not the k-means'). Then drives
each checkpoint greedily on the held-out set (``evaluation.HeldOutSet``) and prints one line per run: its weights hash,
failures, progress and DS, and its paired statistics against ``--reference`` (the default chain's checkpoint):
episode and scene flips with their sign tests, the scene-bootstrap interval of the failure-rate difference.
The table is written to ``benchmarks/results/baseline_spread.md``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roxdrive.evaluation import HeldOutSet, paired_flips  # noqa: E402


def run_override(run_dir: Path, vocabulary: str) -> dict:
    """The config fragment that moves a pretraining run's checkpoints and logger into ``run_dir``."""
    return {"model": {"init_args": {"vocabulary": vocabulary}},
            "trainer": {"logger": {"class_path": "lightning.pytorch.loggers.WandbLogger",
                                   "init_args": {"project": "roxdrive", "name": run_dir.name, "save_dir": str(run_dir),
                                                 "offline": True}},
                        "callbacks": [{"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                       "init_args": {"dirpath": str(run_dir / "checkpoints"), "save_last": True,
                                                     "enable_version_counter": False}}]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--eval-config", type=Path, default=REPO / "configs/eval.yaml")
    parser.add_argument("--reference", default="runs/pretrain/checkpoints/last.ckpt")
    parser.add_argument("--vocabulary", default="runs/pretrain/vocabulary.npz")
    parser.add_argument("--runs", type=Path, default=REPO / "runs/spread")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks/results")
    args = parser.parse_args()
    if not (REPO / args.reference).exists() or not (REPO / args.vocabulary).exists():
        parser.error(f"{args.reference} / {args.vocabulary}: run `python train.py fit --config configs/pretrain.yaml` "
                     "first (the default chain)")
    runs = {}
    for threads in args.threads:
        for seed in args.seeds:
            run_dir = args.runs / f"pretrain_s{seed}_t{threads}"
            runs[(seed, threads)] = run_dir / "checkpoints" / "last.ckpt"
            if runs[(seed, threads)].exists():
                continue
            run_dir.mkdir(parents=True, exist_ok=True)
            (run_dir / "override.yaml").write_text(yaml.safe_dump(run_override(run_dir, args.vocabulary)))
            start = time.perf_counter()
            with open(run_dir / "fit.log", "w") as log:
                subprocess.run([sys.executable, str(REPO / "train.py"), "fit", "--config", "configs/pretrain.yaml",
                                "--config", str(run_dir / "override.yaml"), "--seed_everything", str(seed)],
                               check=True, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                               env=os.environ | {"OMP_NUM_THREADS": str(threads), "WANDB_MODE": "offline"})
            print(f"trained seed {seed} at {threads} thread(s) in {(time.perf_counter() - start) / 60:.1f} min",
                  flush=True)
    held_out = HeldOutSet(args.eval_config, args.results / "baseline_spread")
    ref_hash, ref = held_out.outcomes(REPO / args.reference)
    lines = [f"# Pretrained baseline spread on {args.eval_config.relative_to(REPO)}", "",
             f"{held_out.describe()}; each run paired with the default chain's checkpoint `{args.reference}` "
             f"[weights {ref_hash}]: {ref.metrics['closed_loop/failures']:.0f} failures, progress "
             f"{ref.metrics['closed_loop/progress']:.3f}, DS {ref.metrics['closed_loop/driving_score']:.3f}.", "",
             "| seed | threads | weights | failures | progress | DS | episode flips fewer / more, p | scene flips fewer / "
             "more, p | failure-rate diff [95 % CI] |", "|" + "---|" * 9]
    for (seed, threads), checkpoint in runs.items():
        key, out = held_out.outcomes(checkpoint)
        p = {k.split("/")[-1]: v for k, v in paired_flips(ref, out).items()}
        m = out.metrics
        lines.append(f"| {seed} | {threads} | {key} | {m['closed_loop/failures']:.0f} | {m['closed_loop/progress']:.3f} "
                     f"| {m['closed_loop/driving_score']:.3f} | {p['fewer_failures']:.0f} / {p['more_failures']:.0f}, "
                     f"{p['sign_test_p']:.2g} | {p['scenes_fewer_failures']:.0f} / {p['scenes_more_failures']:.0f}, "
                     f"{p['scene_sign_test_p']:.2g} | {p['failure_rate_diff']:+.3f} [{p['failure_rate_diff_low']:+.3f}, "
                     f"{p['failure_rate_diff_high']:+.3f}] |")
    for threads in args.threads:
        failures = [held_out.outcomes(runs[(s, threads)])[1].metrics["closed_loop/failures"] for s in args.seeds]
        lines.append(f"\nAt {threads} thread(s), {len(failures)} seeds: failures {min(failures):.0f}-{max(failures):.0f} "
                     f"(mean {sum(failures) / len(failures):.1f}).")
    out = args.results / "baseline_spread.md"
    out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines) + f"\nwrote {out}")


if __name__ == "__main__":
    main()
