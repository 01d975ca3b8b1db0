"""The end-of-run summary (hand-built lines) and the embedded AVFE config training without a horizon warning."""

import warnings
from pathlib import Path

import yaml
from roxdrive.callbacks.run_summary import NEXT_COMMANDS, Headline, summary_lines

from roxdrive.avfe import InverseDynamicsVelocityField
from roxdrive.stages.avfe import AVFEModule
from roxdrive.stages.grpo import GRPOModule
from roxdrive.stages.pretrain import PlannerPretrainModule

REPO = Path(__file__).resolve().parents[1]


def test_summary_lines_by_hand():
    heads = [Headline("val/ade_3s", "m", "val/mean_token_ade_3s", "mean-token baseline"),
             Headline("val/rot_mean_deg", "deg"), Headline("val/absent", "m")]
    metrics = {"val/ade_3s": 1.4321, "val/mean_token_ade_3s": 3.98, "val/rot_mean_deg": 3.4, "other": 1.0}
    assert summary_lines("avfe", "fit", heads, metrics, "runs/avfe/checkpoints/last.ckpt", "0") == [
        "avfe fit summary:",
        "  val/ade_3s 1.43 m (mean-token baseline 3.98 m)",
        "  val/rot_mean_deg 3.4 deg",
        "  checkpoint: runs/avfe/checkpoints/last.ckpt",
        "  seed: 0",
        "  next: python train.py fit --config configs/pretrain.yaml",
    ]
    assert summary_lines("grpo", "fit", [], {}, "runs/grpo_seed1/checkpoints/last.ckpt", None)[-1] == (
        "  next: python train.py test --config configs/eval.yaml --model.init_args.planner "
        "runs/grpo_seed1/checkpoints/last.ckpt")  # the checkpoint this fit wrote, not the default path
    assert summary_lines("grpo", "validate", heads[:1], {"val/ade_3s": float("nan")}, None, None, note="run X") == [
        "grpo validate summary:", "  no validation metrics (validation did not run)", "  baseline: run X",
        "  checkpoint: none written"]


def test_every_stage_names_its_summary():
    assert list(NEXT_COMMANDS) == ["avfe", "pretrain", "grpo"]
    for module, stage in ((AVFEModule, "avfe"), (PlannerPretrainModule, "pretrain"), (GRPOModule, "grpo")):
        assert module.summary_stage == stage
        assert all(len(h) == 4 for h in module.summary_metrics)
    assert PlannerPretrainModule.summary_metrics[0] == ("val/l2_3s", "m", "val/cv_l2_3s", "constant velocity")


def test_embedded_avfe_config_fits_its_horizons_in_its_window():
    config = yaml.safe_load((REPO / "configs/avfe.yaml").read_text())
    init_args = {k: v for k, v in config["model"]["init_args"].items() if k != "velocity_field"}
    small = InverseDynamicsVelocityField(d_model=16, num_layers=1, num_heads=2, channels=(8,))
    model = AVFEModule(small, **init_args)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        kept = model.horizon_tokens(config["data"]["init_args"]["window_frames"] - 1)
    assert kept == [6, 12, 24, 48]  # 0.5, 1, 2, 4 s at 12 Hz
