"""Does closed-loop GRPO lower held-out failures? One command: train, then the paired before/after table.

Usage: ``python benchmarks/grpo_gain.py [--config configs/grpo.yaml] [--eval-config configs/eval.yaml]
[--skip-train] [-- FIT OVERRIDES ...]``

1. Trains GRPO with ``python train.py fit --config <config>`` (default ``configs/grpo.yaml``, the configuration
   that lowers held-out failures; ``configs/grpo_paper.yaml`` has the paper's settings; the pretrain and AVFE
   checkpoints of the default configs must exist: run ``configs/pretrain.yaml`` and ``configs/avfe.yaml`` first;
   docs/grpo.md has the measured tables); arguments after ``--`` go to
   ``fit`` (``-- --trainer.max_steps 20``). ``--skip-train`` evaluates the checkpoint already there.
2. Builds the held-out benchmark exactly as ``configs/eval.yaml`` does (its ``data`` block and its
   ``episodes_per_scene`` / ``episode_stride``): 25 scenes of generator seed 1, a seed no stage draws from (the
   dataset and the GRPO training stream use seed 0), same generator settings, 16 episodes each = 400 episodes.
3. Drives the pretrained planner (the GRPO config's ``planner_checkpoint``) and the post-trained one (its
   ``ModelCheckpoint``'s ``last.ckpt``) greedily on those episodes against the faithful embedded world model
   (``evaluation.compare_planners``) and prints the table: failures, collisions and lane violations, at-fault
   collisions and failures, progress, DS, the episodes turned failed -> safe (``fewer_failures``) and back, and
   the exact sign test of those flips; then the wall time of each part.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.evaluation import compare_planners  # noqa: E402
from roxdrive.reports import config_episodes, embedded_world_model, format_table  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402


def grpo_checkpoints(config: dict) -> tuple[str, str]:
    """The GRPO config's starting checkpoint and the ``last.ckpt`` its ``ModelCheckpoint`` writes."""
    start = config["model"]["init_args"].get("planner_checkpoint", "runs/pretrain/checkpoints/last.ckpt")
    for callback in config["trainer"].get("callbacks", []):
        if callback["class_path"].endswith("ModelCheckpoint"):
            return start, str(Path(callback["init_args"]["dirpath"]) / "last.ckpt")
    raise ValueError("the GRPO config has no ModelCheckpoint callback: nothing to evaluate after training")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/grpo.yaml")
    parser.add_argument("--eval-config", default="configs/eval.yaml")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("fit_overrides", nargs="*", help="arguments for `train.py fit` (after --)")
    args = parser.parse_args()
    config = yaml.safe_load(open(REPO / args.config))
    start, trained = grpo_checkpoints(config)
    times = {}
    t0 = time.perf_counter()
    if not args.skip_train:
        subprocess.run([sys.executable, str(REPO / "train.py"), "fit", "--config", str(REPO / args.config),
                        *args.fit_overrides], check=True, cwd=REPO)
    times["GRPO training"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    dm, scenes, starts, steps, chunk = config_episodes(REPO / args.eval_config)
    planners = {f"pretrained ({start})": load_planner(REPO / start), f"GRPO ({trained})": load_planner(REPO / trained)}
    rows = compare_planners(planners, lambda: embedded_world_model(dm, chunk), scenes, starts, steps,
                            ScorerConfig.nuscenes(),
                            history_frames=dm.history_frames, history_stride=dm.history_stride)
    times["held-out evaluation"] = time.perf_counter() - t1
    print(f"\nHeld-out closed loop: {len(scenes)} greedy episodes ({dm.root}, generator seed {dm.synthetic_seed}, "
          f"{steps} x {chunk} frames, faithful embedded world model); fewer/more_failures and sign_test_p pair the "
          "GRPO policy with the pretrained planner")
    print(format_table(rows, "planner"))
    print("\n" + ", ".join(f"{name} {seconds / 60:.1f} min" for name, seconds in times.items())
          + f"; total {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
