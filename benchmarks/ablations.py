"""The paper's ablations on the embedded benchmark, each a paired comparison on held-out episodes (docs/results.md).

Usage: ``python benchmarks/ablations.py [--only ROW ...] [--seeds 0 1 2] [--updates 40] [--jobs 2] [--report]
[-- FIT OVERRIDES ...]`` (``--report`` only rewrites docs/results.md from the stored results)

One fixed protocol for every GRPO row:

* the pretrained planner and the AVFE of the default configs (``runs/pretrain``, ``runs/avfe``: run
  ``configs/pretrain.yaml`` and ``configs/avfe.yaml`` first);
* training: ``configs/grpo.yaml`` (the recipe that lowers held-out failures, docs/grpo.md) with the embedded world
  model drawing 30 % of its sessions unfaithful (``unfaithful_prob 0.3``, the paper's setting has a filter to
  test), ``--updates`` updates, no validation during training; a row's variant changes only its own knob;
* evaluation: the development set of ``configs/eval.yaml`` (600 greedy episodes on 200 scenes of generator seed 1,
  which no training path draws; docs/grpo.md "The benchmark protocol") against the faithful embedded world model,
  every trained policy paired with its row's reference variant of the same seed and with the pretrained planner it
  was trained from (named by its weights hash): episode and scene flips and their exact sign tests.

Each run (row variant x seed) writes ``<results>/<set>/<run id>.json`` (its metrics, its per-episode outcomes, its
wall time and its config; ``<set>`` is the eval data folder's name, ``eval_dev`` for the development set); a run
whose file exists is not trained again, so an interrupted sweep continues where it stopped, and a variant shared by
two rows (eta = inf is "all rollouts") is trained once. After every run ``docs/results.md`` is written again from
every file there: per set (the current one first, then the sets of older protocols, ``heldout``: 25 scenes x 16
episodes before it), one table per row with the mean and the spread over seeds, the per-seed paired tests, the
verdict on the paper's claim (``claim_verdict``), a figure of the per-seed failures (``docs/figures``) and each
run's command.

Rows (``--only``): ``filter`` (all rollouts / AVFE at eta 0.75 / the oracle filter), ``filter_budget`` (the same
with ``advantage.normaliser: budget``), ``group_mode`` (``first`` / ``induced`` / ``sample``), ``eta`` ({0.5, 0.75, 1.0,
1.5, inf}), ``group_size_budget`` (G in {2, 4, 6, 8} at 64 rollouts per update), ``group_size_scenes`` (G in
{2, 4, 6, 8} at 8 scenes per update), ``hard_scene`` (the hard-scene queue on / off, on stored training scenes),
``l_geo`` (the AVFE stage: RF only vs RF + L_geo, ``benchmarks/avfe_ablation.py`` per seed, its own budget
``--l-geo-steps``). Arguments after ``--`` are appended to every GRPO ``fit`` (the tiny test budget uses them).
"""

from __future__ import annotations

import argparse
import copy
import csv
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import matplotlib
import yaml

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from roxdrive.checkpoints import load_planner, weights_hash  # noqa: E402
from roxdrive.deprecated_paths import RENAMED  # noqa: E402
from roxdrive.evaluation import (  # noqa: E402
    PlannerOutcomes,
    closed_loop_outcomes,
    config_episodes,  # noqa: E402
    paired_flips,
)
from roxdrive.metrics.paired import sign_test_pvalue  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.world_model import embedded_world_model  # noqa: E402

#: the significance level of a direction claim (every seed's paired test must be below it).
ALPHA = 0.05
MIN_SEEDS = 3  # a direction needs the paired test of every one of at least this many seeds (issue protocol)
#: an L_geo budget has flattened when each method's mean 3 s ADE moves less than this over its last quarter.
FLAT_CHANGE = 0.05
#: the table columns: (closed_loop metric, header, decimals).
COLUMNS = (("failures", "failures", 1), ("at_fault_failures", "at-fault failures", 1), ("obj_collisions", "collisions", 1),
           ("lane_violations", "lane violations", 1), ("progress", "progress", 3), ("driving_score", "DS", 3))


@dataclass(frozen=True)
class Variant:
    """One arm of an ablation: ``changes`` maps dotted config paths to values (``callbacks`` adds callbacks)."""

    name: str
    changes: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Claim:
    """The paper says ``better`` has fewer held-out failures than ``worse`` (variant names of the row)."""

    better: str
    worse: str
    source: str


@dataclass(frozen=True)
class Row:
    """One ablation table: its variants, the one the others are paired with, and the paper's claims."""

    key: str
    title: str
    paper: str
    reference: str
    variants: tuple[Variant, ...]
    claims: tuple[Claim, ...]


def avfe_filter(eta: float) -> dict:
    return {"class_path": "roxdrive.callbacks.AVFEFilter", "init_args": {"eta": eta}}


HARD_SCENE_QUEUE = {"class_path": "roxdrive.callbacks.HardSceneQueue",
                    "init_args": {"size": 4, "every_n_updates": 4, "max_steps_per_scene": 10, "alpha": 1.0,
                                  "gradient_clip": 30.0}}
ALL_ROLLOUTS = Variant("all rollouts")
AVFE_075 = Variant("AVFE, eta 0.75", {"callbacks": [avfe_filter(0.75)]})
STORED = {"data.init_args.train_stream": False, "data.init_args.stream_renderers": False}


BUDGET = {"model.init_args.advantage.normaliser": "budget"}
INDUCED = {"model.init_args.group.mode": "induced", "data.init_args.rollout_frames": 84}  # k <= 3 before L = 4 steps


def group_size(G: int, scenes: int) -> Variant:
    return Variant(f"G = {G}", {"model.init_args.group.size": G, "model.init_args.selection.scenes_per_update": scenes})


ROWS = {row.key: row for row in (
    Row("filter", "AVFE filter vs all rollouts vs the oracle filter",
        "Table 'RL w. All Rollouts' / 'RL w. AVFE': failures 237 + 672 -> 189 + 562, DS 0.562 -> 0.588",
        "all rollouts",
        (ALL_ROLLOUTS, AVFE_075, Variant("oracle filter", {"callbacks": [{"class_path": "roxdrive.callbacks.OracleFilter"}]})),
        (Claim("AVFE, eta 0.75", "all rollouts", "paper: the AVFE filter lowers failures"),
         Claim("oracle filter", "all rollouts", "the upper bound: dropping exactly the unfaithful sessions"),
         Claim("oracle filter", "AVFE, eta 0.75", "what the AVFE's own errors cost"))),
    Row("filter_budget", "the filter row with the loss over the group budget (Dr. GRPO's constant normaliser)",
        "as 'filter'; a filter then changes which rollouts teach, not the step size", "all rollouts",
        (Variant("all rollouts", BUDGET), Variant("AVFE, eta 0.75", BUDGET | AVFE_075.changes),
         Variant("oracle filter", BUDGET | {"callbacks": [{"class_path": "roxdrive.callbacks.OracleFilter"}]})),
        (Claim("AVFE, eta 0.75", "all rollouts", "paper: the AVFE filter lowers failures"),
         Claim("oracle filter", "all rollouts", "the upper bound: dropping exactly the unfaithful sessions"),
         Claim("oracle filter", "AVFE, eta 0.75", "what the AVFE's own errors cost"))),
    Row("group_mode", "the group mode: decisions at policy-induced states vs at the logged start vs sampled groups",
        "Sec. 4.1: RL exposes the planner to the states its own decisions induce", "first",
        (Variant("first"), Variant("induced", INDUCED),
         Variant("sample", {"model.init_args.group.mode": "sample"})),
        (Claim("induced", "first", "ours: training where the policy's own actions lead"),
         Claim("first", "sample", "ours: one trained decision per group"))),
    Row("eta", "the AVFE threshold eta", "best near eta = 0.75", "AVFE, eta 0.75",
        (Variant("eta 0.5", {"callbacks": [avfe_filter(0.5)]}), AVFE_075,
         Variant("eta 1.0", {"callbacks": [avfe_filter(1.0)]}), Variant("eta 1.5", {"callbacks": [avfe_filter(1.5)]}),
         Variant("eta inf (= all rollouts)", ALL_ROLLOUTS.changes)),
        tuple(Claim("AVFE, eta 0.75", other, "paper: eta 0.75 is the best threshold")
              for other in ("eta 0.5", "eta 1.0", "eta 1.5", "eta inf (= all rollouts)"))),
    Row("group_size_budget", "group size G at a fixed rollout budget (scenes x G = 64 per update)",
        "DS 0.552 / 0.580 / 0.588 at G = 2 / 4 / 6; failures fall with G", "G = 8",
        (group_size(2, 32), group_size(4, 16), group_size(6, 11), group_size(8, 8)),
        (Claim("G = 6", "G = 2", "paper: failures fall with G"),)),
    Row("group_size_scenes", "group size G at a fixed number of scenes (8 per update)",
        "DS 0.552 / 0.580 / 0.588 at G = 2 / 4 / 6; failures fall with G", "G = 8",
        (group_size(2, 8), group_size(4, 8), group_size(6, 8), group_size(8, 8)),
        (Claim("G = 6", "G = 2", "paper: failures fall with G"),)),
    Row("hard_scene", "hard-scene revision (Eq. 12) on / off, on the stored training scenes",
        "part of the method (Sec. 4.3, Algorithm 1)", "queue off",
        (Variant("queue off", STORED), Variant("queue on", STORED | {"callbacks": [HARD_SCENE_QUEUE]})),
        (Claim("queue on", "queue off", "paper: hard-scene revision is part of the method"),)),
)}
L_GEO = "l_geo"
ROW_KEYS = (*ROWS, L_GEO)


# ------------------------------------------------------------------------------------------- configs
def set_path(config: dict, path: str, value: Any) -> None:
    """``config[a][b][c] = value`` for ``path = "a.b.c"``; a missing dict on the way is created (a grouped knob such
    as ``model.init_args.selection.scenes_per_update`` in a config that leaves the group at its defaults)."""
    *parents, leaf = path.split(".")
    node = config
    for key in parents:
        node = node.setdefault(key, {})
    node[leaf] = value


def run_config(base: dict, variant: Variant, seed: int, updates: int, run_dir: Path, planner: str, avfe: str) -> dict:
    """The ``train.py fit`` config of one run: ``base`` with the protocol's settings and the variant's changes."""
    config = copy.deepcopy(base)
    config["seed_everything"] = seed
    model = config["model"]["init_args"]
    model["planner_checkpoint"] = planner
    model["seed"] = seed
    model["world_model"]["init_args"] |= {"unfaithful_prob": 0.3, "seed": seed}
    config["trainer"] |= {"max_steps": updates, "limit_val_batches": 0, "max_time": None,
                          "logger": {"class_path": "lightning.pytorch.loggers.CSVLogger",
                                     "init_args": {"save_dir": str(run_dir), "name": "", "version": ""}}}
    callbacks = [copy.deepcopy(c) for c in variant.changes.get("callbacks", [])]
    for callback in callbacks:
        if callback["class_path"] == "roxdrive.callbacks.AVFEFilter":
            callback["init_args"]["checkpoint"] = avfe
            model["world_model"]["init_args"]["observed_history"] = None  # the filter reads every frame
    config["trainer"]["callbacks"] = callbacks + [
        {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
         "init_args": {"dirpath": str(run_dir / "checkpoints"), "save_last": True, "enable_version_counter": False,
                       "every_n_train_steps": updates}}]
    for path, value in variant.changes.items():
        if path != "callbacks":
            set_path(config, path, value)
    return config


#: loader knobs that change where the work runs, not one number of a run (the stream is the same for any worker
#: count and the streamed renderers draw the frames the world model would draw: tests/test_datamodule.py).
THROUGHPUT_ONLY = ("num_workers", "stream_renderers")
#: world-model knobs that change which frames are drawn, not the frames the planner sees (tests/test_world_model.py).
THROUGHPUT_ONLY_WORLD_MODEL = ("observed_history",)


def hashed_class_paths(node: Any) -> Any:
    """``node`` with every ``class_path`` under ``roxdrive.callbacks`` / ``roxdrive.datamodules`` written by its
    old top-level name (``roxdrive.deprecated_paths.RENAMED``), the name the stored runs were hashed with: a class
    is one run's class under either name."""
    if isinstance(node, list):
        return [hashed_class_paths(item) for item in node]
    if not isinstance(node, dict):
        return node
    out = {key: hashed_class_paths(value) for key, value in node.items()}
    path = out.get("class_path")
    for old, new in RENAMED.items():
        if isinstance(path, str) and path.startswith(new + "."):
            out["class_path"] = old + path[len(new):]
    return out


def run_id(config: dict, fit_overrides: list[str]) -> str:
    """A run's identity: the same ``train.py fit`` config (its run folder, logger and ``THROUGHPUT_ONLY`` loader
    and ``THROUGHPUT_ONLY_WORLD_MODEL`` knobs left out, class paths by ``hashed_class_paths``) and overrides are the
    same run, whichever row or variant name asks for it (G = 8 at 8 scenes is the base config's "all rollouts")."""
    config = hashed_class_paths(config)
    config["trainer"]["callbacks"][-1]["init_args"]["dirpath"] = None
    config["trainer"]["logger"] = None
    for knob in THROUGHPUT_ONLY:
        config["data"]["init_args"].pop(knob, None)
    for knob in THROUGHPUT_ONLY_WORLD_MODEL:
        config["model"]["init_args"]["world_model"].get("init_args", {}).pop(knob, None)
    key = json.dumps({"config": config, "overrides": fit_overrides}, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:12]


# ---------------------------------------------------------------------------------------- evaluation
class HeldOut:
    """The held-out episodes of an eval config (the first ``episodes`` of them, all by default)."""

    def __init__(self, eval_config: Path, episodes: int | None):
        self.dm, scenes, starts, self.steps, self.chunk = config_episodes(eval_config)
        self.scenes, self.starts = scenes[:episodes], starts[:episodes]

    def outcomes(self, checkpoint: str | Path) -> PlannerOutcomes:
        return closed_loop_outcomes(load_planner(checkpoint), embedded_world_model(self.dm, self.chunk), self.scenes,
                                    self.starts, self.steps, ScorerConfig.nuscenes(),
                                    history_frames=self.dm.history_frames, history_stride=self.dm.history_stride)


#: episodes per scene of the held-out set before the protocol (``data/heldout``: 25 scenes x 16 episodes 12 frames
#: apart, in scene order, every one of them driven), whose stored records carry no scene ids.
LEGACY_EPISODES_PER_SCENE = 16


def record_outcomes(record: dict) -> PlannerOutcomes:
    """A stored run's outcomes (``PlannerOutcomes.to_record``); a record of the old held-out set gets its scene
    ids from that set's layout (``LEGACY_EPISODES_PER_SCENE``) and has no per-episode DS."""
    if "scene" not in record:
        record = record | {"scene": [f"scene {i // LEGACY_EPISODES_PER_SCENE}"
                                     for i in range(len(record["is_counted"]))]}
    return PlannerOutcomes.from_record(record)


def eval_set_name(eval_config: Path) -> str:
    """The name of an eval config's held-out set: its data folder's name (``eval_dev``, ``eval_test``)."""
    config = yaml.safe_load(Path(eval_config).read_text())
    return Path(config["data"]["init_args"]["root"]).name


# -------------------------------------------------------------------------------------------- verdicts
def claim_verdict(pairs: list[tuple[int, int, int, int]], alpha: float = ALPHA, min_seeds: int = MIN_SEEDS) -> str:
    """The verdict on "better has fewer failures than worse" from per-seed flips ``(fewer, more, scenes fewer,
    scenes more)`` of ``better`` paired with ``worse``: ``reproduced`` when in every seed the exact sign tests of
    both the episode and the scene flips have p < alpha in the claimed direction (the scene is the unit of evidence,
    docs/grpo.md), ``not reproduced`` when in every seed both are significant against it, otherwise ``inconclusive
    (p >= 0.05)``; with fewer than ``min_seeds`` seeds no direction is claimed (``inconclusive (k of 3 seeds)``)."""
    if not pairs:
        return "not measured"
    if len(pairs) < min_seeds:
        return f"inconclusive ({len(pairs)} of {min_seeds} seeds)"
    significant = [sign_test_pvalue(f, m) < alpha and sign_test_pvalue(sf, sm) < alpha for f, m, sf, sm in pairs]
    if all(significant) and all(f > m and sf > sm for f, m, sf, sm in pairs):
        return "reproduced"
    if all(significant) and all(f < m and sf < sm for f, m, sf, sm in pairs):
        return "not reproduced"
    return f"inconclusive (p >= {alpha:g})"


def flip_counts(reference: PlannerOutcomes, other: PlannerOutcomes) -> tuple[int, int, int, int]:
    """``(fewer, more, scenes fewer, scenes more)``: ``other``'s episode and scene flips against ``reference``."""
    flips = paired_flips(reference, other, resamples=1)
    return tuple(int(flips[f"closed_loop/{k}"]) for k in ("fewer_failures", "more_failures", "scenes_fewer_failures",
                                                          "scenes_more_failures"))


def shown_flips(counts: tuple[int, int, int, int]) -> str:
    """Episode and scene flips with their p-values: ``f / m, p (episodes); sf / sm, p (scenes)``."""
    f, m, sf, sm = counts
    return f"{f} / {m}, {sign_test_pvalue(f, m):.2g}; scenes {sf} / {sm}, {sign_test_pvalue(sf, sm):.2g}"


def spread(values: list[float], decimals: int) -> str:
    """``mean (min-max)`` over seeds, or the value alone for one seed."""
    if not values:
        return "-"
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.{decimals}f}"
    return f"{mean:.{decimals}f} ({min(values):.{decimals}f}-{max(values):.{decimals}f})"


# ---------------------------------------------------------------------------------------------- report
def grpo_table(row: Row, results: dict[tuple[str, int], dict], pretrained: PlannerOutcomes | None,
               seeds: list[int], updates: int, figure: Path | None = None) -> list[str]:
    """One row's markdown: the variants (mean and spread over seeds), the per-seed pairings, the claims, and (with
    ``figure``) the per-seed failures drawn there (``row_figure``) and embedded."""
    lines = [f"## {row.title} (`--only {row.key}`)", "", f"Paper: {row.paper}. Every variant is paired, seed by "
             f"seed, with **{row.reference}** of the same seed (flips: episodes, then scenes, it turns failed -> "
             "safe / safe -> failed, each with its exact sign test) and with the pretrained planner.", "",
             "| variant | knob | seeds | " + " | ".join(h for _, h, _ in COLUMNS)
             + " | failures per seed | vs reference: fewer / more, p | vs pretrained: fewer / more, p "
             "| rollouts kept in training | wall time per seed |", "|" + "---|" * (len(COLUMNS) + 8)]
    if pretrained is not None:
        lines.append("| pretrained planner | - | - | " + " | ".join(
            f"{pretrained.metrics[f'closed_loop/{k}']:.{d}f}" for k, _, d in COLUMNS) + " | - | - | - | - | - |")
    reference = {s: record_outcomes(results[(row.reference, s)]) for s in seeds if (row.reference, s) in results}
    for variant in row.variants:
        runs = {s: results[(variant.name, s)] for s in seeds if (variant.name, s) in results}
        if not runs:
            lines.append(f"| {variant.name} | {knob(variant)} | not run | " + " | ".join("-" for _ in COLUMNS)
                         + " | - | - | - | - | - |")
            continue
        outs = {s: record_outcomes(r) for s, r in runs.items()}
        cells = [spread([o.metrics[f"closed_loop/{k}"] for o in outs.values()], d) for k, _, d in COLUMNS]

        def pairing(base: dict[int, PlannerOutcomes], outs: dict[int, PlannerOutcomes] = outs) -> str:
            return " \\| ".join(f"s{s}: {shown_flips(flip_counts(base[s], o))}" for s, o in outs.items()
                                 if s in base) or "-"

        vs_ref = "(reference)" if variant.name == row.reference else pairing(reference)
        vs_pre = pairing({s: pretrained for s in outs}) if pretrained is not None else "-"
        per_seed = ", ".join(f"{o.metrics['closed_loop/failures']:.0f} (s{s})" for s, o in outs.items())
        kept = [r["train"]["train/kept_fraction"] for r in runs.values() if "train/kept_fraction" in r.get("train", {})]
        wall = ", ".join(f"{r['wall_s'] / 60:.1f} min" for r in runs.values())
        lines.append(f"| {variant.name} | {knob(variant)} | {', '.join(map(str, runs))} | " + " | ".join(cells)
                     + f" | {per_seed} | {vs_ref} | {vs_pre} | {spread(kept, 2)}"
                     + (f" ({len(kept)} of {len(runs)} seeds logged)" if kept and len(kept) < len(runs) else "")
                     + f" | {wall} |")
    lines += ["", "| claim | source | per-seed flips of the better one vs the other (fewer / more, p) | verdict |",
              "|---|---|---|---|"]
    for claim in row.claims:
        pairs = [flip_counts(record_outcomes(results[(claim.worse, s)]), record_outcomes(results[(claim.better, s)]))
                 for s in seeds if (claim.better, s) in results and (claim.worse, s) in results]
        shown = " \\| ".join(shown_flips(pair) for pair in pairs) or "-"
        lines.append(f"| {claim.better} < {claim.worse} | {claim.source} | {shown} | **{claim_verdict(pairs)}** |")
    if figure is not None and row_figure(row, results, pretrained, seeds, figure):
        lines += ["", f"![{row.title}: failures per seed]({os.path.relpath(figure, REPO / 'docs')})"]
    lines += ["", f"Command: `python benchmarks/ablations.py --only {row.key} --seeds {' '.join(map(str, seeds))} "
              f"--updates {updates}`; each run's config is `runs/ablations/<run id>/config.yaml`.", ""]
    return lines


def row_figure(row: Row, results: dict[tuple[str, int], dict], pretrained: PlannerOutcomes | None,
               seeds: list[int], path: Path) -> bool:
    """Each variant's held-out failures as one point a seed around their mean (a bar), the pretrained planner as a
    line; written to ``path`` (PNG). False when no variant of the row has a run."""
    names = [v.name for v in row.variants if any((v.name, s) in results for s in seeds)]
    if not names:
        return False
    fig, ax = plt.subplots(figsize=(1.6 + 1.5 * len(names), 3.4))
    for x, name in enumerate(names):
        values = [record_outcomes(results[(name, s)]).metrics["closed_loop/failures"] for s in seeds
                  if (name, s) in results]
        ax.bar(x, sum(values) / len(values), width=0.6, color="#9ecae1")
        ax.scatter([x + 0.12 * (i - (len(values) - 1) / 2) for i in range(len(values))], values, color="#08519c",
                   zorder=3, s=18)
    if pretrained is not None:
        ax.axhline(pretrained.metrics["closed_loop/failures"], color="#d62728", linestyle="--",
                   label="pretrained planner")
        ax.legend(fontsize=7)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=7)
    ax.set_ylabel("held-out failures")
    ax.set_title(f"{row.title} (points: seeds; bars: mean)", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return True


def knob(variant: Variant) -> str:
    """The variant's changes to the protocol's base config, in short."""
    parts = [f"{path.split('init_args.')[-1]} {value}" for path, value in variant.changes.items()
             if path != "callbacks" and path.split(".")[-1] not in THROUGHPUT_ONLY]
    for callback in variant.changes.get("callbacks", []):
        eta = callback.get("init_args", {}).get("eta")
        parts.append(callback["class_path"].split(".")[-1] + (f" eta {eta}" if eta is not None else ""))
    return ", ".join(parts) or "(base)"


def validation_curve_table(results: list[dict], methods: list[str]) -> list[str]:
    """Mean 3 s ADE over seeds at every validated step, and its change over the last quarter of the budget."""
    curves = {m: [r["metrics"][m].get("val_curve", []) for r in results] for m in methods}
    steps = sorted({point[0] for runs in curves.values() for run in runs for point in run})
    if not steps:
        return ["No validation curve recorded (`--l-geo-args --val-every 0`)."]
    at = {m: {step: [p[1] for run in runs for p in run if p[0] == step] for step in steps} for m, runs in curves.items()}
    lines = ["Validation curve, 3 s ADE (m), mean over seeds:", "",
             "| step | " + " | ".join(methods) + " |", "|---|" + "---|" * len(methods)]
    lines += [f"| {step} | " + " | ".join(spread(at[m][step], 3) for m in methods) + " |" for step in steps]
    change = {m: found for m in methods if (found := last_quarter_change(results, m)) is not None}
    if change:
        quarter, last, _ = next(iter(change.values()))
        lines += ["", f"Change of the mean 3 s ADE from step {quarter} to step {last}: "
                  + ", ".join(f"{m} {100 * c:+.2f} %" for m, (_, _, c) in change.items()) + "."]
    return lines


def last_quarter_change(results: list[dict], method: str) -> tuple[int, int, float] | None:
    """``(quarter step, last step, relative change)`` of ``method``'s mean (over seeds) 3 s ADE over the last
    quarter of the validation curve: from the validated step nearest 3/4 of the last one to the last one (None
    without two such steps)."""
    points = [p for r in results for p in r["metrics"][method].get("val_curve", [])]
    if not points:
        return None
    last = max(p[0] for p in points)
    quarter = min({p[0] for p in points}, key=lambda step: abs(step - 0.75 * last))

    def mean_at(step: int) -> float:
        values = [p[1] for p in points if p[0] == step]
        return sum(values) / len(values)

    return (quarter, last, mean_at(last) / mean_at(quarter) - 1) if quarter < last else None


def l_geo_verdict(results: list[dict], rf: str, geo: str) -> tuple[int, str]:
    """How many seeds L_geo's 3 s ADE is below RF only's, and the verdict (a direction needs every one of at
    least ``MIN_SEEDS`` seeds)."""
    lower = sum(r["metrics"][geo]["val/ade_3s"] < r["metrics"][rf]["val/ade_3s"] for r in results)
    if len(results) < MIN_SEEDS:
        return lower, f"inconclusive ({len(results)} of {MIN_SEEDS} seeds)"
    return lower, ("reproduced" if lower == len(results) else "not reproduced" if lower == 0 else "inconclusive")


def l_geo_budget_table(by_budget: dict[int, list[dict]]) -> list[str]:
    """Every stored L_geo budget side by side: the final 3 s ADE per method, the verdict, and whether the mean
    validation curve has flattened (every method's mean 3 s ADE moved less than ``FLAT_CHANGE`` over the last
    quarter of the budget)."""
    lines = ["Every budget run (mean over seeds; `flattened`: each method's mean 3 s ADE changed by less than "
             f"{100 * FLAT_CHANGE:g} % over the last quarter of its budget):", "",
             "| steps | seeds | 3 s ADE, RF only | 3 s ADE, RF + L_geo | L_geo lower | verdict | last-quarter change "
             "(RF only / RF + L_geo) | flattened |", "|---|---|---|---|---|---|---|---|"]
    for steps, results in sorted(by_budget.items()):
        rf, geo = list(results[0]["metrics"])[:2]
        lower, verdict = l_geo_verdict(results, rf, geo)
        mean_change = {m: found[2] for m in (rf, geo) if (found := last_quarter_change(results, m)) is not None}
        shown = " / ".join(f"{100 * mean_change[m]:+.2f} %" if m in mean_change else "-" for m in (rf, geo))
        flat = ("-" if len(mean_change) < 2 else
                "yes" if all(abs(c) < FLAT_CHANGE for c in mean_change.values()) else "no")
        lines.append(f"| {steps} | {', '.join(str(r['seed']) for r in results)} | "
                     f"{spread([r['metrics'][rf]['val/ade_3s'] for r in results], 3)} | "
                     f"{spread([r['metrics'][geo]['val/ade_3s'] for r in results], 3)} | {lower} of {len(results)} | "
                     f"{verdict} | {shown} | {flat} |")
    return lines + [""]


def l_geo_table(results: list[dict], by_budget: dict[int, list[dict]] | None = None) -> list[str]:
    """The AVFE ablation (Table 1) over seeds at one budget: ADE / FDE of RF only and RF + L_geo, the validation
    curve, the verdict, and (``by_budget``) every stored budget side by side."""
    lines = ["## L_geo vs RF only (`--only l_geo`)", "",
             "Paper (Table 1): 3 s ADE -22.4 %, 6 s ADE -25.2 % with L_geo. Validation split of the embedded dataset, "
             "SE(3) composition, seeded sampler.", ""]
    if not results:
        return lines + ["Not run yet at `--l-geo-steps`.", "", *(l_geo_budget_table(by_budget) if by_budget else [])]
    keys = (("val/ade_3s", "3 s ADE"), ("val/ade_6s", "6 s ADE"), ("val/fde_6s", "6 s FDE"))
    lines += [f"At {results[0]['steps']} AVFE steps per run (`--l-geo-steps`: this row's own budget, chosen for the "
              "validation curve to flatten, not matched to the GRPO rows' time):", "",
              "| method | seeds | " + " | ".join(h for _, h in keys) + " | wall time per seed |", "|---|---|---|---|---|---|"]
    methods = list(results[0]["metrics"])
    for method in methods:
        cells = [spread([r["metrics"][method][k] for r in results], 3) for k, _ in keys]
        wall = ", ".join(f"{r['metrics'][method]['fit_seconds'] / 60:.1f} min" for r in results)
        lines.append(f"| {method} | {', '.join(str(r['seed']) for r in results)} | " + " | ".join(cells) + f" | {wall} |")
    lines += ["", *validation_curve_table(results, methods)]
    rf, geo = methods[0], methods[1]
    lower, verdict = l_geo_verdict(results, rf, geo)
    lines += ["", f"Claim: L_geo lowers the 3 s ADE in every seed: {lower} of {len(results)} seeds -> **{verdict}** "
              f"(a direction needs all of at least {MIN_SEEDS} seeds).", ""]
    if by_budget and len(by_budget) > 1:
        lines += l_geo_budget_table(by_budget)
    lines += ["Commands: " + "; ".join(f"`{r['command']}`" for r in results), ""]
    return lines


def compute_line(results: dict[str, dict[tuple[str, int], dict]], l_geo_by_budget: dict[int, list[dict]],
                 jobs: int) -> list[str]:
    """The run time of every run in the report, summed: what ``python benchmarks/ablations.py`` (all rows) costs."""
    runs = {id(record): record for row in results.values() for record in row.values()}.values()
    grpo_h = sum(record["wall_s"] for record in runs) / 3600
    avfe = {steps: sum(m["fit_seconds"] for r in seeds for m in r["metrics"].values()) / 3600
            for steps, seeds in sorted(l_geo_by_budget.items())}
    if not runs and not avfe:
        return []
    parts = [f"{len(runs)} GRPO runs, {grpo_h:.1f} h (training and held-out evaluation)"]
    parts += [f"L_geo at {steps} steps, {hours:.1f} h" for steps, hours in avfe.items()]
    return [f"Run time of every run in this report, summed: {'; '.join(parts)}; about "
            f"{(grpo_h + sum(avfe.values())) / max(1, jobs):.1f} h of wall time at `--jobs {jobs}` (each run's own time "
            "is in its table; times on a shared machine)."]


#: what the report says of each held-out set a stored result was read on (by its folder name).
SET_TITLES = {
    "eval_dev": "the development set (`configs/eval.yaml`: 200 scenes of generator seed 1 x 3 time-disjoint episodes)",
    "eval_test": "the test set (`configs/eval_test.yaml`: 200 scenes of generator seed 2 x 3 time-disjoint episodes)",
    "heldout": ("the old held-out set, before the benchmark protocol (25 scenes of generator seed 1 x 16 episodes 1 s "
                "apart; its knobs were chosen on it, so it is a development set; scene ids from its layout, no "
                "per-episode DS)"),
}


def set_sections(args: argparse.Namespace, folder: Path) -> tuple[list[str], dict]:
    """The report's GRPO rows read on the held-out set whose results are in ``folder`` (its ``pretrained.json`` and
    run records), and the rows' stored results (for the run-time line)."""
    pretrained = json.loads((folder / "pretrained.json").read_text())
    episodes = pretrained["episodes"]
    stored = {path.stem: record for path in sorted(folder.glob("*.json"))
              if (record := json.loads(path.read_text())).get("kind") == "grpo" and record["updates"] == args.updates
              and record["episodes"] == episodes}
    base = yaml.safe_load(args.base_config.read_text())
    seeds = sorted({record["seed"] for record in stored.values()})

    def row_results(row: Row) -> dict[tuple[str, int], dict]:
        """``(variant name, seed) -> record`` of the runs of ``row`` that are stored."""
        found = {}
        for variant in row.variants:
            for seed in seeds:
                config = run_config(base, variant, seed, args.updates, args.runs, args.planner_checkpoint,
                                    args.avfe_checkpoint)
                record = stored.get(run_id(config, args.fit_overrides))
                if record is not None:
                    found[(variant.name, seed)] = record
        return found

    results = {key: row_results(row) for key, row in ROWS.items()}
    pre = record_outcomes(pretrained)
    lines = [f"# Read on {SET_TITLES.get(folder.name, folder.name)}", "",
             f"{episodes} greedy episodes on {len(set(pre.scene))} scenes, `{repo_relative(folder)}`; the pretrained "
             f"planner `{pretrained['planner']}`" + (f" [weights {pretrained['planner_hash']}]"
                                                   if "planner_hash" in pretrained else "") + ".", ""]
    present = {key for record in stored.values() for key in record["row_keys"]}
    for key in (k for k in ROWS if k in present or k in args.only):
        lines += grpo_table(ROWS[key], results[key], pre, seeds, args.updates,
                            args.figures / f"ablation_{key}_{folder.name}.png")
    return lines, results


def write_report(args: argparse.Namespace) -> None:
    """Write ``args.doc`` from every result file in ``args.results``: the GRPO rows of each held-out set folder
    with a ``pretrained.json`` (the current set first), then the L_geo row (``<results>/l_geo_*.json``).

    Each (row, variant, seed) finds its run by the run's identity (``run_id`` of its ``run_config``), so two rows
    whose variants share a name (G = 2 at a fixed budget and at fixed scenes) never read each other's runs."""
    l_geo_by_budget: dict[int, list[dict]] = {}
    for path in sorted(args.results.glob("*.json")):
        record = json.loads(path.read_text())
        if record.get("kind") == L_GEO:
            l_geo_by_budget.setdefault(record["steps"], []).append(record)
    l_geo_by_budget = {steps: sorted(runs, key=lambda r: r["seed"]) for steps, runs in l_geo_by_budget.items()}
    l_geo = l_geo_by_budget.get(args.l_geo_steps, [])
    folders = sorted((f.parent for f in args.results.glob("*/pretrained.json")),
                     key=lambda f: (f.name != args.set_name, f.name))
    sections, all_results = [], {}
    for folder in folders:
        lines, results = set_sections(args, folder)
        sections += lines
        all_results |= {f"{folder.name}/{key}": row for key, row in results.items()}
    lines = ["# Ablations on the embedded benchmark", "",
             "Written by `python benchmarks/ablations.py` (docs of the protocol: its docstring). Training: "
             f"`configs/grpo.yaml`, {args.updates} updates, the embedded world model with 30 % unfaithful sessions; "
             "evaluation: greedy episodes of a held-out set (each section names the set it was read on) against the "
             "faithful embedded world model. Failures are all failures (collision or lane violation), not only "
             "at-fault ones. Failures and the other columns give the mean over seeds and (min-max); a claim is "
             f"reproduced only when the exact sign tests of every seed's paired flips, episodes and scenes alike, "
             f"over at least {MIN_SEEDS} seeds, have p < {ALPHA:g} in its direction, not reproduced when every "
             "seed's are significant against it, inconclusive otherwise.", "",
             "The rows `filter_budget` and `group_mode` have no runs yet; one-seed probes of the `induced` group mode "
             "and of the oracle filter in it are in docs/grpo.md, \"Groups at policy-induced states\".", "",
             *compute_line(all_results, l_geo_by_budget, args.jobs), "", *sections]
    if l_geo or L_GEO in args.only:
        lines += ["# The AVFE stage (no held-out set: the validation split of the training data)", "",
                  *l_geo_table(l_geo, l_geo_by_budget)]
    args.doc.parent.mkdir(parents=True, exist_ok=True)
    args.doc.write_text("\n".join(lines).rstrip() + "\n")


# ------------------------------------------------------------------------------------------------ runs
def train_and_evaluate(job: dict, args: argparse.Namespace, threads: int) -> dict:
    """Train one GRPO run (``train.py fit`` in a subprocess) and evaluate its last checkpoint on the held-out
    episodes (a second subprocess, so that every run is timed alone); returns the result record."""
    run_dir = Path(job["run_dir"])
    run_dir.mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "config.yaml"
    config_path.write_text(yaml.safe_dump(job["config"], sort_keys=False))
    env = os.environ | {"OMP_NUM_THREADS": str(threads), "WANDB_MODE": "offline"}
    start = time.perf_counter()
    evaluated = run_dir / "outcomes.json"
    with open(run_dir / "log.txt", "w") as log:
        subprocess.run([sys.executable, str(REPO / "train.py"), "fit", "--config", str(config_path),
                        *args.fit_overrides], check=True, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        train_s = time.perf_counter() - start
        subprocess.run([sys.executable, __file__, "--evaluate", str(run_dir / "checkpoints" / "last.ckpt"),
                        str(evaluated), "--eval-config", str(args.eval_config),
                        *(["--episodes", str(args.episodes)] if args.episodes else [])],
                       check=True, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    return job["record"] | json.loads(evaluated.read_text()) | {
        "train": training_means(run_dir / "metrics.csv"), "train_s": train_s, "wall_s": time.perf_counter() - start}


#: the per-update training statistics a run's record keeps (means over its updates).
TRAIN_STATS = ("train/kept_fraction", "train/faithful_fraction", "train/avfe_rejected_faithful",
               "train/avfe_caught_unfaithful", "train/return_mean")


def training_means(metrics_csv: Path) -> dict[str, float]:
    """The mean over updates of each of ``TRAIN_STATS`` in a run's CSVLogger file (the keys it logged; none when
    the run logged nothing, e.g. fewer updates than ``log_every_n_steps``)."""
    if not metrics_csv.exists():
        return {}
    with open(metrics_csv, newline="") as fh:
        rows = list(csv.DictReader(fh))
    out = {}
    for key in TRAIN_STATS:
        values = [float(r[key]) for r in rows if r.get(key) not in (None, "")]
        if values:
            out[key] = sum(values) / len(values)
    return out


def l_geo_run(seed: int, args: argparse.Namespace, threads: int) -> dict:
    """Both AVFE variants of one seed (``benchmarks/avfe_ablation.py``)."""
    out = args.runs / f"l_geo_seed{seed}.json"
    command = [sys.executable, str(REPO / "benchmarks/avfe_ablation.py"), "--seed", str(seed), "--max-steps",
               str(args.l_geo_steps), "--json", str(out), *args.l_geo_args]
    args.runs.mkdir(parents=True, exist_ok=True)
    with open(args.runs / f"l_geo_seed{seed}.log", "w") as log:
        subprocess.run(command, check=True, cwd=REPO, env=os.environ | {"OMP_NUM_THREADS": str(threads)}, stdout=log,
                       stderr=subprocess.STDOUT)
    return {"kind": L_GEO, "seed": seed, "steps": args.l_geo_steps, "metrics": json.loads(out.read_text()),
            "command": f"python benchmarks/avfe_ablation.py --seed {seed} --max-steps {args.l_geo_steps}"}


def repo_relative(path: str | Path) -> str:
    """``path`` relative to the repository when it lies inside it (result files stay valid in another clone)."""
    path = Path(path)
    return str(path.resolve().relative_to(REPO)) if path.resolve().is_relative_to(REPO) else str(path)


def evaluate_main(checkpoint: str, out: str, args: argparse.Namespace) -> None:
    """``--evaluate CKPT OUT``: the held-out outcomes of one checkpoint, written as JSON."""
    Path(out).write_text(json.dumps(HeldOut(args.eval_config, args.episodes).outcomes(checkpoint).to_record()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--only", nargs="+", choices=ROW_KEYS, default=list(ROW_KEYS), help="rows to run")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--updates", type=int, default=40, help="GRPO updates of every run")
    parser.add_argument("--jobs", type=int, default=2, help="runs trained at once (each at cores / jobs threads)")
    parser.add_argument("--base-config", type=Path, default=REPO / "configs/grpo.yaml")
    parser.add_argument("--eval-config", type=Path, default=REPO / "configs/eval.yaml")
    parser.add_argument("--episodes", type=int, default=None, help="first N held-out episodes (default: all)")
    parser.add_argument("--planner-checkpoint", default="runs/pretrain/checkpoints/last.ckpt")
    parser.add_argument("--avfe-checkpoint", default="runs/avfe/checkpoints/last.ckpt")
    parser.add_argument("--l-geo-steps", type=int, default=8000,
                        help="AVFE optimizer steps of each L_geo run (docs/results.md sets every budget run side by side)")
    parser.add_argument("--l-geo-args", nargs="*", default=[], help="extra arguments of benchmarks/avfe_ablation.py")
    parser.add_argument("--results", type=Path, default=REPO / "benchmarks/results/ablations")
    parser.add_argument("--runs", type=Path, default=REPO / "runs/ablations")
    parser.add_argument("--doc", type=Path, default=REPO / "docs/results.md")
    parser.add_argument("--figures", type=Path, default=REPO / "docs/figures", help="folder of the rows' figures")
    parser.add_argument("--report", action="store_true", help="only write --doc from the stored results")
    parser.add_argument("--evaluate", nargs=2, metavar=("CKPT", "OUT"), help=argparse.SUPPRESS)
    parser.add_argument("fit_overrides", nargs="*", help="arguments appended to every GRPO `train.py fit` (after --)")
    args = parser.parse_args()
    if args.evaluate:
        evaluate_main(*args.evaluate, args)
        return
    args.set_name = eval_set_name(args.eval_config)
    set_results = args.results / args.set_name
    pretrained_file = set_results / "pretrained.json"
    if args.report:
        if not list(args.results.glob("*/pretrained.json")) and not list(args.results.glob("l_geo_*.json")):
            parser.error(f"--report: no results in {args.results} (no ablation has run into --results)")
        write_report(args)
        print(f"{args.doc} written from {args.results}")
        return
    t0 = time.perf_counter()
    for path in (args.planner_checkpoint, *([args.avfe_checkpoint] if {"filter", "eta"} & set(args.only) else [])):
        if not (REPO / path).exists() and not Path(path).exists():
            parser.error(f"{path} does not exist: run `python train.py fit --config configs/pretrain.yaml` and "
                         "`python train.py fit --config configs/avfe.yaml` first")
    set_results.mkdir(parents=True, exist_ok=True)
    base = yaml.safe_load(args.base_config.read_text())
    held_out = HeldOut(args.eval_config, args.episodes)
    args.n_episodes = len(held_out.scenes)
    pretrained = json.loads(pretrained_file.read_text()) if pretrained_file.exists() else None
    identity = {"episodes": args.n_episodes, "planner": repo_relative(args.planner_checkpoint),
                "planner_hash": weights_hash(load_planner(args.planner_checkpoint)),
                "eval_config": repo_relative(args.eval_config)}
    if pretrained is None or any(pretrained.get(k) != v for k, v in identity.items()):
        pretrained = held_out.outcomes(args.planner_checkpoint).to_record() | identity
        pretrained_file.write_text(json.dumps(pretrained))

    jobs: dict[str, dict] = {}
    for key in (k for k in args.only if k != L_GEO):
        row = ROWS[key]
        for seed in args.seeds:
            for variant in row.variants:
                config = run_config(base, variant, seed, args.updates, args.runs, args.planner_checkpoint,
                                    args.avfe_checkpoint)
                rid = run_id(config, args.fit_overrides)
                if rid not in jobs:
                    jobs[rid] = {"id": rid, "run_dir": str(args.runs / rid), "record": {
                        "kind": "grpo", "id": rid, "seed": seed, "updates": args.updates, "episodes": args.n_episodes,
                        "variant_names": [], "row_keys": [], "changes": variant.changes},
                        "config": run_config(base, variant, seed, args.updates, args.runs / rid,
                                             args.planner_checkpoint, args.avfe_checkpoint)}
                for names, name in (("variant_names", variant.name), ("row_keys", key)):
                    if name not in jobs[rid]["record"][names]:
                        jobs[rid]["record"][names].append(name)
    done = {p.stem for p in set_results.glob("*.json")} | {p.stem for p in args.results.glob("l_geo_*.json")}
    pending = [job for rid, job in jobs.items() if rid not in done]
    for rid in set(jobs) & done:  # a run another row already trained: it now answers to this row's names too
        path, record = set_results / f"{rid}.json", jobs[rid]["record"]
        stored = json.loads(path.read_text())
        for names in ("variant_names", "row_keys"):
            stored[names] = list(dict.fromkeys(stored[names] + record[names]))
        path.write_text(json.dumps(stored, indent=1))
    l_geo_seeds = [s for s in args.seeds if L_GEO in args.only and f"l_geo_seed{s}_{args.l_geo_steps}" not in done]
    threads = max(1, (os.cpu_count() or 1) // max(1, args.jobs))
    lock = threading.Lock()
    print(f"{len(pending)} GRPO runs and {len(l_geo_seeds)} L_geo seeds to run ({len(jobs) - len(pending)} GRPO runs "
          f"already in {args.results}), {args.jobs} at a time at {threads} thread(s) each", flush=True)

    def finish(name: str, record: dict) -> None:
        with lock:
            folder = args.results if record.get("kind") == L_GEO else set_results
            (folder / f"{name}.json").write_text(json.dumps(record, indent=1))
            write_report(args)
            print(f"done {name}: {record.get('variant_names', ['l_geo'])} seed {record['seed']} "
                  f"({(time.perf_counter() - t0) / 60:.1f} min)", flush=True)

    failed: list[str] = []

    def attempt(name: str, work) -> None:
        try:
            finish(name, work())
        except Exception as error:  # one broken run must not lose the others, nor fail unreported
            failed.append(name)
            print(f"FAILED {name}: {type(error).__name__}: {error}; its log is in {args.runs}", flush=True)

    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for job in pending:
            pool.submit(attempt, job["id"], lambda job=job: train_and_evaluate(job, args, threads))
        for seed in l_geo_seeds:
            pool.submit(attempt, f"l_geo_seed{seed}_{args.l_geo_steps}", lambda seed=seed: l_geo_run(seed, args, threads))
    write_report(args)
    print(f"{args.doc} written; total wall time {(time.perf_counter() - t0) / 60:.1f} min")
    if failed:
        sys.exit(f"{len(failed)} run(s) failed: {', '.join(failed)}")


if __name__ == "__main__":
    main()
