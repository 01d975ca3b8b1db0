"""AVFE ablation in the shape of the paper's Table 1: plain RF fine-tuning (lambda_geo = 0) against
RF + geometry-aware supervision (lambda_geo = 1e-3), same seed, data order and budget.

    python benchmarks/avfe_ablation.py [--root data/synthetic] [--max-steps 1000] [--window-frames 73] [--val-every 400]

Both runs use the model and data settings of ``configs/avfe.yaml`` (read from it), except the window and
the horizons: 73 frames = 72 action tokens = 6 s, with the paper's L_geo horizons (0.5, 1, 2, 4, 6 s) and
Table 1's metrics (3 s / 6 s ADE, 6 s FDE). Each run seeds everything with ``--seed``, trains
``--max-steps`` optimizer steps with the stage's own ``AVFEModule`` / ``DrivingDataModule`` / Lightning
``Trainer``, validating every ``--val-every`` steps (the recorded validation curve shows whether the budget
has flattened; both variants validate at the same steps, so they still see the same data order), then
validates once more on the validation split with the seeded Euler sampler. Prints one row per method
(SE(3) composition, strict SE(2), rotation errors) plus the dataset-mean token baseline, and the training
throughput: windows/s of the optimizer steps alone, and of the whole fit including data loading,
first-time rendering and the validations along the curve.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import lightning.pytorch as pl
import lightning.pytorch.callbacks as plc
import yaml
from roxdrive.callbacks import StageTimer
from roxdrive.datamodules import DrivingDataModule

from roxdrive.avfe import InverseDynamicsVelocityField
from roxdrive.stages.avfe import AVFEModule

REPO = Path(__file__).resolve().parents[1]
PAPER_HORIZONS_S = [0.5, 1.0, 2.0, 4.0, 6.0]  # L_geo horizons of Eq. 7 (Sec. 5.1), all inside the 6 s window
PAPER_METRIC_HORIZONS_S = [3.0, 6.0]  # Table 1: ADE at 3 s and 6 s, FDE at 6 s


def stage_settings(config: Path) -> tuple[dict, dict]:
    """``(model init_args, data init_args)`` of a stage YAML."""
    cfg = yaml.safe_load(config.read_text())
    return dict(cfg["model"].get("init_args", {})), dict(cfg["data"].get("init_args", {}))


class ValidationCurve(plc.Callback):
    """Records ``(step, 3 s ADE, 6 s ADE)`` after every validation during ``fit`` and prints it with the time
    since the fit started (a long run's log shows how far it is)."""

    def __init__(self) -> None:
        self.points: list[list[float]] = []
        self.start = time.perf_counter()

    def on_fit_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self.start = time.perf_counter()

    def on_validation_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if not trainer.sanity_checking:
            metrics = trainer.callback_metrics
            self.points.append([trainer.global_step, float(metrics["val/ade_3s"]), float(metrics["val/ade_6s"])])
            print(f"lambda_geo {pl_module.hparams.lambda_geo:g} step {trainer.global_step}: 3 s ADE "
                  f"{self.points[-1][1]:.3f} m, 6 s ADE {self.points[-1][2]:.3f} m, "
                  f"{time.perf_counter() - self.start:.0f} s", flush=True)


def run(lambda_geo: float, args: argparse.Namespace) -> dict:
    """Train one variant and validate it; returns the ``val/*`` metrics, the throughput and the validation curve."""
    model_kw, data_kw = stage_settings(args.config)
    data_kw.update(root=args.root, window_frames=args.window_frames, batch_size=args.batch_size,
                   num_workers=args.num_workers)
    model_kw.update(lambda_geo=lambda_geo, plot_windows=0, horizons_s=PAPER_HORIZONS_S,
                    metric_horizons_s=PAPER_METRIC_HORIZONS_S)
    pl.seed_everything(args.seed, verbose=False)
    data = DrivingDataModule(**data_kw)
    network = model_kw.pop("velocity_field", {}).get("init_args", {})
    module = AVFEModule(InverseDynamicsVelocityField(**network), **model_kw)
    timer, curve = StageTimer(), ValidationCurve()
    validation = (dict(check_val_every_n_epoch=None, val_check_interval=args.val_every,
                       limit_val_batches=args.limit_val_batches) if args.val_every > 0 else dict(limit_val_batches=0))
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=args.max_steps, max_epochs=-1, logger=False,
                        enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                        num_sanity_val_steps=0, callbacks=[timer, curve], **validation)
    start = time.perf_counter()
    trainer.fit(module, data)
    fit_seconds = time.perf_counter() - start
    pl.seed_everything(args.seed, verbose=False)
    evaluator = pl.Trainer(accelerator="cpu", devices=1, logger=False, enable_progress_bar=False,
                          enable_model_summary=False, limit_val_batches=args.limit_val_batches)
    (metrics,) = evaluator.validate(module, data, verbose=False)
    return {**metrics, "step_windows_per_s": timer.samples / timer.seconds["step"],
            "fit_windows_per_s": timer.samples / fit_seconds, "fit_seconds": fit_seconds, "val_curve": curve.points}


def table(results: dict[str, dict]) -> str:
    cols = [("ade_3s", "3s ADE"), ("ade_6s", "6s ADE"), ("fde_6s", "6s FDE")]

    def cell(m: dict, key: str) -> str:
        return f"{m[key]:7.3f}" if key in m else "      -"

    head = (f"{'method':<24}| {'SE(3)':^23} | {'strict SE(2)':^23} | {'rotation (deg)':^15} | windows/s\n"
            f"{'':<24}|" + "".join(f" {n:>7}" for _, n in cols) + " |" + "".join(f" {n:>7}" for _, n in cols)
            + f" | {'mean':>7}{'final':>8} | steps / fit\n")
    first = next(iter(results.values()))
    rows = [f"{'mean-token baseline':<24}|" + "".join(f" {cell(first, f'val/mean_token_{k}')}" for k, _ in cols)
            + " |" + "        " * 3 + " |" + " " * 16 + " |"]
    for name, m in results.items():
        rows.append(f"{name:<24}|" + "".join(f" {cell(m, f'val/{k}')}" for k, _ in cols) + " |"
                    + "".join(f" {cell(m, f'val/se2_{k}')}" for k, _ in cols)
                    + f" | {cell(m, 'val/rot_mean_deg')}{cell(m, 'val/rot_final_deg')} |"
                    + f" {m['step_windows_per_s']:5.1f} / {m['fit_windows_per_s']:4.1f}")
    return head + "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, default=REPO / "configs/avfe.yaml")
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--window-frames", type=int, default=73)
    parser.add_argument("--max-steps", type=int, default=1000)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--num-workers", type=int, default=1)
    parser.add_argument("--limit-val-batches", type=float, default=1.0)
    parser.add_argument("--val-every", type=int, default=400,
                        help="also validate every N optimizer steps and record the curve (0: only at the end)")
    parser.add_argument("--lambda-geo", type=float, default=1e-3, help="L_geo weight of the second run (paper 1e-3)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="also write every metric to this file")
    args = parser.parse_args()
    results = {
        "RF only (lambda_geo=0)": run(0.0, args),
        f"RF + L_geo ({args.lambda_geo:g})": run(args.lambda_geo, args),
    }
    print(f"AVFE ablation on {args.root}: {args.max_steps} steps x batch {args.batch_size}, "
          f"{args.window_frames}-frame windows, seed {args.seed}, settings of {args.config.name}")
    print(table(results))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
