"""Stage 0: open-loop imitation pre-training of a planner over a trajectory vocabulary (paper Alg. 1 line 1,
"pre-train pi_theta on D in the open-loop manner"; App. F).

``python train.py fit --config configs/pretrain.yaml`` builds the vocabulary from the training split when its
file does not exist, trains with ``imitation_loss`` (the form of Eq. 12) and writes a
``pretrain``-stamped checkpoint whose planner ``roxdrive.checkpoints.load_planner`` rebuilds.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Literal

import lightning.pytorch as pl
import torch
from torch import Tensor

from roxdrive.checkpoints import planner_meta, same_anchors, stamp
from roxdrive.losses import imitation_loss
from roxdrive.metrics.open_loop import OpenLoopMetrics
from roxdrive.planner import ConstantVelocityPlanner, Planner, parameter_groups
from roxdrive.vocabulary import Vocabulary, VocabularyError, build_from_datamodule, load_vocabulary


class PlannerPretrainModule(pl.LightningModule):
    """Imitation pre-training: ``imitation_loss`` on the expert future, open-loop metrics in validation.

    Args:
        planner: the planner (subclass mode, e.g. ``class_path: roxdrive.planner.CameraPlanner``); its
            ``num_anchors`` is the K the vocabulary is built with, its ``horizon`` must equal the data's
            ``future_frames``.
        vocabulary: the vocabulary file (.npz). Missing: built in ``setup`` by k-means on the training split's
            expert futures (K = ``planner.num_anchors``) and written here; present: loaded and checked
            against the data's frame rate and horizon and the planner's K.
        kmeans_seed, kmeans_n_init: k-means seed and restarts when the vocabulary is built (0, 4).
        lr: AdamW peak learning rate of the heads (default 1e-3).
        backbone_lr_scale: the backbone's learning rate as a fraction of ``lr`` (1 here; the RL stage uses 0.1).
        weight_decay: AdamW weight decay (default 0.01, the paper's RL value).
        warmup_fraction: fraction of the run spent warming up linearly, then cosine decay (one-cycle schedule,
            ``torch.optim.lr_scheduler.OneCycleLR``) to ``lr / final_lr_divisor``.
        final_lr_divisor: ratio of the peak to the final learning rate (default 100).
        classification_weight, regression_weight: weights of the cross-entropy and L1 terms (1 and 1, the
            paper's L_hard).
        metric_mode: ``per_step`` (the default variant) or ``average`` L2 / collision (``OpenLoopMetrics``).
        log_baseline: also log the constant-velocity baseline's metrics as ``val/cv_<metric>``.
    """

    #: the end-of-run summary (``roxdrive.callbacks.RunSummary``): (metric, unit, baseline metric, baseline name); the first
    #: is the progress bar's headline.
    summary_stage = "pretrain"
    summary_metrics = tuple((f"val/{k}", unit, f"val/cv_{k}", "constant velocity")
                            for k, unit in (("l2_3s", "m"), ("l2_1s", "m"), ("l2_2s", "m"), ("collision_rate_2s", "")))

    def __init__(self, planner: Planner, vocabulary: str = "runs/pretrain/vocabulary.npz", kmeans_seed: int = 0,
                 kmeans_n_init: int = 4, lr: float = 1e-3, backbone_lr_scale: float = 1.0, weight_decay: float = 0.01,
                 warmup_fraction: float = 0.05, final_lr_divisor: float = 100.0, classification_weight: float = 1.0,
                 regression_weight: float = 1.0, metric_mode: Literal["per_step", "average"] = "per_step",
                 log_baseline: bool = True):
        super().__init__()
        problems = []
        if not isinstance(planner, Planner):
            problems.append(f"planner: a roxdrive.planner.Planner is needed, got {type(planner).__name__} (wrap "
                            "other modules in roxdrive.planner.ModulePlanner)")
        for name, value in (("lr", lr), ("backbone_lr_scale", backbone_lr_scale),
                            ("final_lr_divisor", final_lr_divisor)):
            if not value > 0:
                problems.append(f"{name}={value}: must be > 0")
        for name, value in (("weight_decay", weight_decay), ("classification_weight", classification_weight),
                            ("regression_weight", regression_weight)):
            if value < 0:
                problems.append(f"{name}={value}: must be >= 0")
        if not 0.0 < warmup_fraction < 1.0:
            problems.append(f"warmup_fraction={warmup_fraction}: must be in (0, 1)")
        if metric_mode not in ("per_step", "average"):
            problems.append(f"metric_mode={metric_mode!r}: choose per_step or average")
        if problems:
            raise ValueError("PlannerPretrainModule: " + "; ".join(problems))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="Attribute 'planner' is an instance of `nn.Module`")
            self.save_hyperparameters()
        given = self.hparams.get("planner")
        if not isinstance(given, dict):  # built in Python, not by LightningCLI: keep the module out of hparams
            self.remove_ignored_hparams(["planner"])
        #: the {"class_path", "init_args"} that rebuilds the planner: LightningCLI's config, else the planner's own
        self.planner_config = given if isinstance(given, dict) else planner.config()
        self.planner = planner
        self.val_metrics = OpenLoopMetrics(mode=metric_mode)
        self.baseline = ConstantVelocityPlanner(horizon=planner.horizon) if log_baseline else None
        self.baseline_metrics = OpenLoopMetrics(mode=metric_mode) if log_baseline else None
        self.vocabulary_info: Vocabulary | None = None

    # ------------------------------------------------------------------------------------------ setup
    def setup(self, stage: str) -> None:
        """Check the data, then load (or build, on global rank 0) the vocabulary and install it in the planner."""
        dm = self.trainer.datamodule
        needed = ("frame_rate", "future_frames", "expert_futures")
        if dm is None or not all(hasattr(dm, a) for a in needed):
            raise ValueError("PlannerPretrainModule needs a DrivingDataModule (data.class_path: "
                             "roxdrive.datamodules.DrivingDataModule) with task: imitation")
        problems = []
        if getattr(dm, "task", "imitation") != "imitation":
            problems.append(f"data.init_args.task is {dm.task!r}; set it to imitation")
        if dm.future_frames != self.planner.horizon:
            problems.append(f"data.init_args.future_frames={dm.future_frames} but the planner's horizon is "
                            f"{self.planner.horizon}; make them equal")
        if problems:
            raise ValueError("PlannerPretrainModule: " + "; ".join(problems))
        path = Path(self.hparams.vocabulary)
        if not path.is_file() and self.trainer.is_global_zero:
            build_from_datamodule(dm, k=self.planner.num_anchors, out=path, seed=self.hparams.kmeans_seed,
                                  n_init=self.hparams.kmeans_n_init)
        self.trainer.strategy.barrier("vocabulary")
        self.vocabulary_info = load_vocabulary(path, dm.frame_rate, dm.future_frames, k=self.planner.num_anchors)
        self.planner.set_vocabulary(self.vocabulary_info)

    # --------------------------------------------------------------------------------------- training
    def training_step(self, batch, batch_idx: int) -> Tensor:
        out = self.planner(batch)  # trajectories (B, K, n, 3), logits (B, K)
        loss, parts = imitation_loss(out.logits, out.trajectories, batch.future, anchors=self.planner.vocabulary,
                                     classification_weight=self.hparams.classification_weight,
                                     regression_weight=self.hparams.regression_weight)
        b = len(batch.future)
        self.log("train/loss", loss, batch_size=b, prog_bar=True)
        self.log_dict({"train/classification": parts["classification"], "train/regression": parts["regression"],
                       "train/top1_is_matched": (out.logits.argmax(-1) == parts["matched_index"]).float().mean()},
                      batch_size=b)
        return loss

    # ------------------------------------------------------------------------------------- validation
    def validation_step(self, batch, batch_idx: int) -> None:
        out = self.planner(batch)
        loss, _ = imitation_loss(out.logits, out.trajectories, batch.future, anchors=self.planner.vocabulary,
                                 classification_weight=self.hparams.classification_weight,
                                 regression_weight=self.hparams.regression_weight)
        self.log("val/loss", loss, batch_size=len(batch.future))
        self.val_metrics.update(out.best(), batch.future, batch.agents, batch.agents_valid)
        if self.baseline is not None:
            cv = self.baseline(batch).best()  # (B, n, 3)
            self.baseline_metrics.update(cv, batch.future, batch.agents, batch.agents_valid)

    def on_validation_epoch_end(self) -> None:
        values = {f"val/{k}": v for k, v in self.val_metrics.compute().items()}
        self.val_metrics.reset()
        if self.baseline_metrics is not None:
            values.update({f"val/cv_{k}": v for k, v in self.baseline_metrics.compute().items()})
            self.baseline_metrics.reset()
        headline = self.summary_metrics[0][0]
        if headline in values:
            self.log(headline, values.pop(headline), prog_bar=True)
        self.log_dict(values)

    # --------------------------------------------------------------------------------------- plumbing
    def configure_optimizers(self):
        hp = self.hparams
        groups = parameter_groups(self.planner, hp.lr, hp.backbone_lr_scale, hp.weight_decay)
        optimizer = torch.optim.AdamW(groups)
        schedule = torch.optim.lr_scheduler.OneCycleLR(
            optimizer, max_lr=[g["lr"] for g in groups], total_steps=max(int(self.trainer.estimated_stepping_batches), 2),
            pct_start=hp.warmup_fraction, final_div_factor=hp.final_lr_divisor / 25.0, cycle_momentum=False)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        if self.vocabulary_info is None:
            raise ValueError("PlannerPretrainModule: no vocabulary was installed (setup did not run)")
        stamp(checkpoint, "pretrain", **planner_meta(self.planner, self.vocabulary_info, self.planner_config,
                                                      state_prefix="planner."))

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """On resume, refuse a checkpoint trained on other anchors than the configured vocabulary file."""
        saved = checkpoint.get("roxdrive_meta", {}).get("vocabulary")
        if saved is None or self.vocabulary_info is None:
            return
        current = self.vocabulary_info.anchors
        if not same_anchors(saved["anchors"], current):
            raise VocabularyError(f"the checkpoint was trained on another vocabulary than {self.hparams.vocabulary}; "
                                  "point model.init_args.vocabulary at the checkpoint's file or start a new run")
