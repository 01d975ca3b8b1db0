"""The AVFE's accuracy levers side by side (issue 28, docs/avfe.md "Levers"): named variants of
``configs/avfe.yaml``, each trained with the same seed, data order and budget, then validated on the validation
split with the seeded Euler sampler.

    python benchmarks/avfe_levers.py --variants today correlation no_motion_norm [--max-steps 400] [--out runs/levers]

A variant is a set of overrides of the config's ``velocity_field`` / ``model`` / ``data`` init_args (``VARIANTS``);
``today`` is the config as it is. Prints one row per variant (3 s / 4 s ADE, 4 s FDE, rotation errors, optimizer
steps' throughput and the whole fit's seconds) and with ``--out`` writes each variant's checkpoint
(``<out>/<variant>.ckpt``, an ``avfe`` checkpoint the filter-quality command reads) and the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import lightning.pytorch as pl
import yaml
from roxdrive.datamodules import DrivingDataModule

from callbacks import StageTimer
from roxdrive.avfe import InverseDynamicsVelocityField
from roxdrive.stages.avfe import AVFEModule

REPO = Path(__file__).resolve().parents[1]
#: variant -> {"field" | "model" | "data": init_args overrides}
VARIANTS: dict[str, dict[str, dict]] = {
    "today": {},
    "correlation": {"field": {"motion": "correlation"}},
    "no_motion_norm": {"field": {"motion_norm": False}},
    "no_motion_norm+perturbed": {"field": {"motion_norm": False}, "data": {"perturb_prob": 0.5}},
    "correlation+perturbed": {"field": {"motion": "correlation"}, "data": {"perturb_prob": 0.5}},
    "perturbed": {"data": {"perturb_prob": 0.5}},
    "64x128": {"data": {"image_height": 64, "image_width": 128}},
    "64x128 ground": {"model": {"crop_top": 0.5}, "data": {"image_height": 64, "image_width": 128}},
    "32x64 ground": {"model": {"crop_top": 0.5}},
    "64x128 ground view": {"field": {"motion": "ground"}, "data": {"image_height": 64, "image_width": 128}},
    "32x64 ground view": {"field": {"motion": "ground"}},
    "32x64 ground view+perturbed": {"field": {"motion": "ground"}, "data": {"perturb_prob": 0.5}},
    "32x64 ground view+perturbed with slip": {"field": {"motion": "ground"},
                                              "data": {"perturb_prob": 0.5, "perturb_lateral_std": 0.3}},
    "32x64 ground view+flipped": {"field": {"motion": "ground"}, "data": {"flip_prob": 0.5}},
}


def stage_settings(config: Path) -> tuple[dict, dict]:
    """``(model init_args, data init_args)`` of a stage YAML."""
    cfg = yaml.safe_load(config.read_text())
    return dict(cfg["model"].get("init_args", {})), dict(cfg["data"].get("init_args", {}))


def run(name: str, args: argparse.Namespace) -> dict:
    """Train variant ``name`` for ``--max-steps`` and validate it; returns the ``val/*`` metrics and timings."""
    model_kw, data_kw = stage_settings(args.config)
    overrides = VARIANTS[name]
    field_kw = dict(model_kw.pop("velocity_field", {}).get("init_args", {}), **overrides.get("field", {}))
    model_kw.update(plot_windows=0, **overrides.get("model", {}))
    data_kw.update(root=args.root, **overrides.get("data", {}))
    pl.seed_everything(args.seed, verbose=False)
    data = DrivingDataModule(**data_kw)
    module = AVFEModule(InverseDynamicsVelocityField(**field_kw), **model_kw)
    timer = StageTimer()
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=args.max_steps, max_epochs=-1, logger=False,
                         enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                         num_sanity_val_steps=0, limit_val_batches=0, callbacks=[timer])
    start = time.perf_counter()
    trainer.fit(module, data)
    fit_seconds = time.perf_counter() - start
    pl.seed_everything(args.seed, verbose=False)
    evaluator = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                           enable_model_summary=False)
    (metrics,) = evaluator.validate(module, data, verbose=False)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        evaluator.save_checkpoint(args.out / f"{name}.ckpt")
    row = {**metrics, "step_windows_per_s": timer.samples / timer.seconds["step"], "fit_seconds": fit_seconds}
    print(f"{name}: 3 s ADE {row['val/ade_3s']:.3f} m, fit {fit_seconds:.0f} s", flush=True)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=REPO / "configs/avfe.yaml")
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--variants", nargs="+", default=["today"], choices=sorted(VARIANTS))
    parser.add_argument("--max-steps", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write <out>/<variant>.ckpt and <out>/levers.json")
    args = parser.parse_args()
    rows = {name: run(name, args) for name in args.variants}
    print(f"AVFE levers on {args.root}: {args.max_steps} steps, seed {args.seed}, settings of {args.config.name}")
    print("| variant | 3 s ADE | 4 s ADE | 4 s FDE | rot mean / final (deg) | windows/s (steps) | fit (s) |\n"
          "|---|---|---|---|---|---|---|")
    for name, m in rows.items():
        print(f"| {name} | {m['val/ade_3s']:.3f} | {m['val/ade_4s']:.3f} | {m['val/fde_4s']:.3f} | "
              f"{m['val/rot_mean_deg']:.2f} / {m['val/rot_final_deg']:.2f} | {m['step_windows_per_s']:.1f} | "
              f"{m['fit_seconds']:.0f} |")
    if args.out is not None:
        (args.out / "levers.json").write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
