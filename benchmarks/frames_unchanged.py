"""Do the default checkpoints give the same metrics on the fused renderer's frames as on the old renderer's?

Usage: ``python benchmarks/frames_unchanged.py [--avfe-config configs/avfe.yaml] [--eval-config configs/eval.yaml]
[--planner runs/pretrain/checkpoints/last.ckpt] [--avfe runs/avfe/checkpoints/last.ckpt] [--episodes N]
[--json benchmarks/results/frames_unchanged.json]``

Issue 14's correctness check of ``roxdrive.render.front_views`` (the fused renderer every stage draws with)
against ``roxdrive.render_reference.reference_front`` (the renderer it replaced). Each part runs twice, once per
renderer (``reference_frames`` swaps both entry points, ``SceneRenderer.front`` and the world model's
``front_views``, and restores them):

1. the AVFE checkpoint validated by its stage (``train.py validate --config configs/avfe.yaml``), a fresh
   DataModule per renderer so no frame is cached across them: ``val/ade_3s`` and the other ``val/*`` metrics;
2. the pretrained planner driven greedily on the held-out episodes of ``configs/eval.yaml`` against the faithful
   embedded world model: the closed-loop metrics row per renderer, and the episodes paired across the two
   (failed on one, safe on the other) with the exact sign test.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import torch
from torch import Tensor

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import roxdrive.world_model  # noqa: E402
import train  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.evaluation import (  # noqa: E402
    closed_loop_outcomes,
    config_episodes,  # noqa: E402
    paired_flips,
)
from roxdrive.render import SceneRenderer  # noqa: E402
from roxdrive.render_reference import reference_front  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.tables import format_table  # noqa: E402
from roxdrive.world_model import embedded_world_model  # noqa: E402

RENDERERS = ("fused", "reference")


def reference_front_views(renderers: Sequence[SceneRenderer], scene_index: Tensor, ego_xyyaw: Tensor,
                          frame: Tensor) -> Tensor:
    """``front_views`` drawn by the reference renderer, one ``reference_front`` call per scene."""
    scene_index = torch.as_tensor(scene_index).long()
    cam = renderers[0].camera
    out = torch.empty(len(scene_index), 3, cam.height, cam.width)
    for s in scene_index.unique().tolist():
        rows = scene_index == s
        out[rows] = reference_front(renderers[s], ego_xyyaw[rows], frame[rows])
    return out


@contextlib.contextmanager
def reference_frames(active: bool = True) -> Iterator[dict[str, int]]:
    """Inside, every front view (datasets, world model) is drawn by the reference renderer; restored after.

    Yields the number of frames the reference renderer drew through ``SceneRenderer.front`` (datasets, the world
    model's context frames) and through the world model's ``front_views``, so a run shows that the swap took effect.
    """
    drawn = {"front": 0, "front_views": 0}
    if not active:
        yield drawn
        return

    def front(renderer: SceneRenderer, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
        images = reference_front(renderer, ego_xyyaw, frame)
        drawn["front"] += len(images)
        return images

    def views(renderers: Sequence[SceneRenderer], scene_index: Tensor, ego_xyyaw: Tensor, frame: Tensor) -> Tensor:
        images = reference_front_views(renderers, scene_index, ego_xyyaw, frame)
        drawn["front_views"] += len(images)
        return images

    saved = SceneRenderer.front, roxdrive.world_model.front_views
    SceneRenderer.front, roxdrive.world_model.front_views = front, views
    try:
        yield drawn
    finally:
        SceneRenderer.front, roxdrive.world_model.front_views = saved


def avfe_metrics(config: str, checkpoint: str, limit_val_batches: float) -> dict[str, float]:
    """The AVFE stage's ``validate`` of ``checkpoint`` (a fresh CLI and DataModule, no logger, no workers)."""
    cli = train.main(["--config", config, "--trainer.logger", "false", "--trainer.enable_progress_bar",
                      "false", "--trainer.limit_val_batches", str(limit_val_batches),
                      "--data.init_args.num_workers", "0"], run=False)
    (metrics,) = cli.trainer.validate(cli.model, datamodule=cli.datamodule, ckpt_path=checkpoint, verbose=False)
    return {k: float(v) for k, v in metrics.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--avfe-config", default="configs/avfe.yaml")
    parser.add_argument("--eval-config", default="configs/eval.yaml")
    parser.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt")
    parser.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt")
    parser.add_argument("--episodes", type=int, default=None, help="the first N held-out episodes (default: all)")
    parser.add_argument("--limit-val-batches", type=float, default=1.0)
    parser.add_argument("--json", type=Path, default=REPO / "benchmarks/results/frames_unchanged.json")
    args = parser.parse_args()

    dm, scenes, starts, steps, chunk = config_episodes(args.eval_config)
    scenes, starts = scenes[:args.episodes], starts[:args.episodes]
    planner = load_planner(args.planner)
    avfe, closed, seconds, drawn = {}, {}, {}, {}
    for name in RENDERERS:
        with reference_frames(name == "reference") as drawn[name]:
            t0 = time.perf_counter()
            avfe[name] = avfe_metrics(args.avfe_config, args.avfe, args.limit_val_batches)
            closed[name] = closed_loop_outcomes(planner, embedded_world_model(dm, chunk), scenes, starts, steps,
                                                ScorerConfig.nuscenes(), history_frames=dm.history_frames,
                                                history_stride=dm.history_stride)
            seconds[name] = time.perf_counter() - t0
    flips = paired_flips(closed["reference"], closed["fused"])
    print(format_table(avfe, title="AVFE val, frames by"))
    print(format_table({k: o.metrics for k, o in closed.items()}, title="pretrained planner, frames by"))
    print(f"{len(scenes)} held-out episodes, fused vs reference frames: {flips['closed_loop/fewer_failures']:.0f} "
          f"fewer / {flips['closed_loop/more_failures']:.0f} more failures, sign test p "
          f"{flips['closed_loop/sign_test_p']:.3g}; wall time " + ", ".join(f"{k} {v:.0f} s" for k, v in seconds.items()))
    print(f"the reference renderer drew {drawn['reference']['front']} frames through SceneRenderer.front and "
          f"{drawn['reference']['front_views']} through front_views")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"episodes": len(scenes), "avfe": avfe,
                                     "closed_loop": {k: o.metrics for k, o in closed.items()},
                                     "paired": flips, "wall_s": seconds, "reference_frames_drawn": drawn["reference"]},
                                    indent=1))


if __name__ == "__main__":
    main()
