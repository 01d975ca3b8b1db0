"""Does closed-loop GRPO lower held-out failures? One command: train a few seeds, then the paired tables.

Usage: ``python benchmarks/grpo_gain.py [--config configs/grpo.yaml] [--seeds 0 1 2]
[--eval-config configs/eval.yaml [configs/eval_test.yaml]] [--skip-train] [--no-along-training]
[-- FIT OVERRIDES ...]``

1. Trains GRPO once per seed S with ``python train.py fit --config runs/grpo_gain/seed<S>/config.yaml``: the
   config (default ``configs/grpo.yaml``; its pretrain checkpoint must exist: run ``configs/pretrain.yaml`` first)
   with ``seed_everything``, the rollout sampler's ``seed`` and the world model's ``seed`` set to S, writing into
   ``runs/grpo_gain/seed<S>/``; arguments after ``--`` go to every ``fit`` (``-- --trainer.max_steps 20``). A seed
   whose run finished with the same config is not trained again; ``--skip-train`` evaluates what is there.
2. Evaluates, on each eval config (default the development set ``configs/eval.yaml``; add ``configs/eval_test.yaml``
   only to report a finished recipe: docs/grpo.md "The benchmark protocol"), the reference checkpoint each run was
   trained from (the config's ``planner_checkpoint``, named by its weights hash) and each run's ``last.ckpt``,
   greedily on the same episodes against the faithful embedded world model; each run is paired with its reference:
   episode and scene flips, their exact sign tests, scene-bootstrap 95 % intervals of the failure-rate and DS
   differences (``roxdrive.metrics.paired``).
3. Along training (unless ``--no-along-training``): every intermediate checkpoint of each run
   (``ModelCheckpoint.every_n_train_steps``) on the first eval config, drawn as ``<figures>/grpo_gain_training.png``
   (failures and DS differences from the reference, with their intervals, against the updates, one line a seed);
   and ``<figures>/grpo_gain_flip.png``: the BEV of one episode the first seed turned from failed to safe, before
   and after.

Each evaluation is stored as ``<results>/<eval config stem>/<weights hash>.json`` (per-episode outcomes) and read
back instead of rerun; the summary table of each eval config is written to ``<results>/<stem>.md``.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import matplotlib
import torch
import yaml

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.evaluation import ClosedLoopEvaluator, HeldOutSet, PlannerOutcomes, paired_flips  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.tables import format_comparison, rollout_pictures  # noqa: E402
from roxdrive.world_model import embedded_world_model  # noqa: E402


def grpo_checkpoints(config: dict) -> tuple[str, str]:
    """The GRPO config's starting checkpoint and the folder its ``ModelCheckpoint`` writes."""
    start = config["model"]["init_args"].get("planner_checkpoint", "runs/pretrain/checkpoints/last.ckpt")
    for callback in config["trainer"].get("callbacks", []):
        if callback["class_path"].endswith("ModelCheckpoint"):
            return start, callback["init_args"]["dirpath"]
    raise ValueError("the GRPO config has no ModelCheckpoint callback: nothing to evaluate after training")


def seed_config(config: dict, run_dir: Path, seed: int) -> dict:
    """``config`` with every seed set to ``seed`` (``seed_everything``, the rollout sampler's ``seed``, the world
    model's error draws) and its checkpoints and logger moved into ``run_dir`` (one folder a seed)."""
    config = yaml.safe_load(yaml.safe_dump(config))
    config["seed_everything"] = seed
    model = config["model"]["init_args"]
    model["seed"] = seed
    if isinstance(model.get("world_model"), dict):
        model["world_model"].setdefault("init_args", {})["seed"] = seed
    for callback in config["trainer"]["callbacks"]:
        if callback["class_path"].endswith("ModelCheckpoint"):
            callback["init_args"]["dirpath"] = str(run_dir / "checkpoints")
    logger = config["trainer"].get("logger")
    if isinstance(logger, dict):
        logger.setdefault("init_args", {})["save_dir"] = str(run_dir)
    return config


def checkpoints_along(folder: Path) -> list[tuple[int, Path]]:
    """``(updates, path)`` of a run's step checkpoints (``...step=N.ckpt``), in order of updates."""
    found = []
    for path in folder.glob("*.ckpt"):
        match = re.search(r"step=(\d+)", path.name)
        if match:
            found.append((int(match[1]), path))
    return sorted(found)


def summary_table(runs: dict[int, dict]) -> list[str]:
    """One line per seed: the reference and GRPO failures, progress and DS, the paired statistics."""
    lines = ["| seed | failures (reference -> GRPO) | progress | DS | episode flips fewer / more, p | scene flips "
             "fewer / more, p | failure-rate diff [95 % CI] | DS diff [95 % CI] |", "|" + "---|" * 8]
    for seed, run in runs.items():
        ref, out, pair = run["reference"].metrics, run["grpo"].metrics, run["paired"]

        def arrow(key: str, digits: int, ref=ref, out=out) -> str:
            return f"{ref[f'closed_loop/{key}']:.{digits}f} -> {out[f'closed_loop/{key}']:.{digits}f}"

        p = {k.split("/")[-1]: v for k, v in pair.items()}
        lines.append(f"| {seed} | {arrow('failures', 0)} | {arrow('progress', 3)} | {arrow('driving_score', 3)} | "
                     f"{p['fewer_failures']:.0f} / {p['more_failures']:.0f}, {p['sign_test_p']:.2g} | "
                     f"{p['scenes_fewer_failures']:.0f} / {p['scenes_more_failures']:.0f}, "
                     f"{p['scene_sign_test_p']:.2g} | {p['failure_rate_diff']:+.3f} [{p['failure_rate_diff_low']:+.3f}, "
                     f"{p['failure_rate_diff_high']:+.3f}] | {p['driving_score_diff']:+.3f} "
                     f"[{p['driving_score_diff_low']:+.3f}, {p['driving_score_diff_high']:+.3f}] |")
    return lines


def training_figure(curves: dict[int, list[tuple[int, dict]]], path: Path, title: str) -> None:
    """Failure-rate and DS differences from the reference (scene-bootstrap 95 % bands) against the updates."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for (key, label), ax in zip((("failure_rate_diff", "failure rate - reference"),
                                 ("driving_score_diff", "DS - reference")), axes, strict=True):
        for seed, points in curves.items():
            updates = [0] + [u for u, _ in points]
            mid = [0.0] + [p[f"closed_loop/{key}"] for _, p in points]
            low = [0.0] + [p[f"closed_loop/{key}_low"] for _, p in points]
            high = [0.0] + [p[f"closed_loop/{key}_high"] for _, p in points]
            (line,) = ax.plot(updates, mid, marker="o", label=f"seed {seed}")
            ax.fill_between(updates, low, high, color=line.get_color(), alpha=0.15)
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_xlabel("GRPO updates")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def flip_picture(held_out: HeldOutSet, reference: Path, trained: Path, before: PlannerOutcomes,
                 after: PlannerOutcomes, path: Path) -> str | None:
    """The BEV of the first episode ``before`` failed and ``after`` drove safely, the two side by side (the same
    episode and world model); returns its caption, or None when no episode flipped that way."""
    from PIL import Image, ImageDraw

    flipped = torch.nonzero(before.is_counted & after.is_counted & before.is_failed & ~after.is_failed).flatten()
    if not len(flipped):
        return None
    e = int(flipped[0])
    scenes, starts = held_out.scenes[e:e + 1], held_out.starts[e:e + 1]
    images = []
    for checkpoint, label in ((reference, "before (reference)"), (trained, "after (GRPO)")):
        evaluator = ClosedLoopEvaluator(embedded_world_model(held_out.dm, held_out.chunk), held_out.steps,
                                        ScorerConfig.nuscenes(), history_frames=held_out.dm.history_frames,
                                        history_stride=held_out.dm.history_stride)
        caption, image = rollout_pictures(evaluator(load_planner(checkpoint).eval(), scenes, starts), scenes, 1)[0]
        ImageDraw.Draw(image).text((4, image.height - 14), label, fill=(255, 255, 255))
        images.append((f"{label}: {caption}", image))
    canvas = Image.new("RGB", (sum(im.width for _, im in images) + 8, images[0][1].height), (255, 255, 255))
    canvas.paste(images[0][1], (0, 0))
    canvas.paste(images[1][1], (images[0][1].width + 8, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    canvas.save(path)
    return f"episode {e} (start frame {int(starts[0])}): " + " | ".join(c for c, _ in images)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/grpo.yaml")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--eval-config", nargs="+", default=["configs/eval.yaml"],
                        help="held-out sets (the development set by default; the test set only to report)")
    parser.add_argument("--skip-train", action="store_true")
    parser.add_argument("--no-along-training", action="store_true", help="evaluate only each run's last.ckpt")
    parser.add_argument("--runs", type=Path, default=REPO / "runs/grpo_gain")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks/results/grpo_gain")
    parser.add_argument("--figures", type=Path, default=REPO / "docs/figures")
    parser.add_argument("fit_overrides", nargs="*", help="arguments for `train.py fit` (after --)")
    args = parser.parse_args()
    args.runs, args.results, args.figures = (p.resolve() for p in (args.runs, args.results, args.figures))
    config = yaml.safe_load(open(REPO / args.config))
    start, _ = grpo_checkpoints(config)
    reference = REPO / start
    if not reference.exists():
        parser.error(f"{start} does not exist: run `python train.py fit --config configs/pretrain.yaml` first")
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    for seed in args.seeds:
        run_dir = args.runs / f"seed{seed}"
        run_config = seed_config(config, run_dir, seed)
        text = yaml.safe_dump(run_config | {"fit_overrides": args.fit_overrides}, sort_keys=False)
        done = (run_dir / "checkpoints" / "last.ckpt").exists() and (run_dir / "run.yaml").exists() and (
            (run_dir / "run.yaml").read_text() == text)
        if args.skip_train or done:  # a finished run of the same config is not trained again
            continue
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(yaml.safe_dump(run_config, sort_keys=False))
        t = time.perf_counter()
        with open(run_dir / "fit.log", "w") as log:
            subprocess.run([sys.executable, str(REPO / "train.py"), "fit", "--config", str(run_dir / "config.yaml"),
                            *args.fit_overrides], check=True, cwd=REPO,
                           stdout=log, stderr=subprocess.STDOUT, env=os.environ | {"WANDB_MODE": "offline"})
        (run_dir / "run.yaml").write_text(text)
        times[f"training seed {seed}"] = time.perf_counter() - t
        print(f"trained seed {seed} in {times[f'training seed {seed}'] / 60:.1f} min ({run_dir / 'fit.log'})",
              flush=True)

    for i, eval_config in enumerate(args.eval_config):
        t = time.perf_counter()
        held_out = HeldOutSet(REPO / eval_config, args.results)
        ref_hash, ref_out = held_out.outcomes(reference)
        runs, curves = {}, {}
        for seed in args.seeds:
            folder = args.runs / f"seed{seed}" / "checkpoints"
            trained = folder / "last.ckpt"
            grpo_hash, grpo_out = held_out.outcomes(trained)
            runs[seed] = {"reference": ref_out, "grpo": grpo_out, "paired": paired_flips(ref_out, grpo_out),
                          "hash": grpo_hash}
            rows = {f"reference {start} [{ref_hash}]": ref_out.metrics,
                    f"GRPO seed {seed} {trained.relative_to(REPO)} [{grpo_hash}]": grpo_out.metrics | runs[seed]["paired"]}
            print(f"\n{eval_config}, seed {seed}: {held_out.describe()}")
            print(format_comparison(rows))
            if i == 0 and not args.no_along_training:
                curves[seed] = [(updates, paired_flips(ref_out, held_out.outcomes(path)[1]))
                                for updates, path in checkpoints_along(folder)]
        lines = [f"# GRPO gain on {eval_config} (`python benchmarks/grpo_gain.py --config {args.config} --seeds "
                 f"{' '.join(map(str, args.seeds))}`)", "", f"{held_out.describe()}; reference {start} "
                 f"[weights {ref_hash}], every seed trained from it and paired with it.", "",
                 *summary_table(runs)]
        summary = args.results / f"{held_out.name}.md"
        summary.write_text("\n".join(lines) + "\n")
        print("\n" + "\n".join(lines[4:]) + f"\nwrote {summary}")
        if curves:
            figure = args.figures / "grpo_gain_training.png"
            training_figure(curves, figure, f"{args.config} on {eval_config} ({len(held_out.scenes)} episodes): "
                            f"paired with the reference [{ref_hash}], scene-bootstrap 95 % bands")
            caption = flip_picture(held_out, reference, args.runs / f"seed{args.seeds[0]}" / "checkpoints" / "last.ckpt",
                                   ref_out, runs[args.seeds[0]]["grpo"], args.figures / "grpo_gain_flip.png")
            print(f"wrote {figure}" + (f"; {args.figures / 'grpo_gain_flip.png'}: {caption}" if caption else ""))
        times[f"evaluation on {eval_config}"] = time.perf_counter() - t
    print("\n" + ", ".join(f"{name} {seconds / 60:.1f} min" for name, seconds in times.items())
          + f"; total {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
