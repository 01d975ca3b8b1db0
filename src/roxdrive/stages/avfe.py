"""Stage 1: train the Action-Vision Faithfulness Evaluator (paper Sec. 4.2, Eq. 3; Algorithm 1 line 2).

``python train.py fit --config configs/avfe.yaml`` trains on ``task: inverse_dynamics`` windows
(:class:`roxdrive.batches.InverseDynamicsBatch`) with

    L_AVFE = L_RF + lambda_geo * m(sigma) * L_geo,

validates with the Euler sampler (ADE / FDE at horizons, SE(3) and strict SE(2), rotation errors) and
writes an ``avfe``-stamped checkpoint that :meth:`roxdrive.avfe.AVFE.from_checkpoint` rebuilds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.accelerators import CPUAccelerator
from lightning.pytorch.loggers import WandbLogger
from lightning.pytorch.utilities import rank_zero_warn
from PIL import Image, ImageDraw
from torch import Tensor, nn

from roxdrive.avfe import AVFE, InverseDynamicsVelocityField, TokenNormalizer
from roxdrive.checkpoints import STAGE_COMMANDS, STAGE_KEY, CheckpointError, stamp
from roxdrive.flow import (
    clean_estimate,
    geo_gate,
    geo_loss,
    horizon_frames,
    rf_interpolate,
    rf_loss,
    rf_target,
    sample_sigma,
)
from roxdrive.geometry import compose_tokens
from roxdrive.metrics import DisplacementError, RotationError


def warmup_cosine(step: int, warmup_steps: int, total_steps: int, min_lr_ratio: float) -> float:
    """Learning-rate multiplier: linear warm-up ``(step + 1) / warmup_steps``, then cosine from 1 to
    ``min_lr_ratio`` at ``total_steps`` (held there afterwards)."""
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return min_lr_ratio + (1.0 - min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def mean_token_baseline(mean_token: Tensor, like: Tensor) -> Tensor:
    """The dataset-mean baseline: the mean training token ``[9]`` repeated for every token of ``like [B, L, 9]``.

    It knows the typical motion but nothing about the frames, so an estimator that reads motion from the
    images must beat it.
    """
    return mean_token.to(like).expand_as(like)


def draw_trajectories(
    predicted: np.ndarray, truth: np.ndarray, size: int = 256, captions: Sequence[str] | None = None
) -> np.ndarray:
    """Top-down panels of predicted (red) vs ground-truth (green) composed trajectories, one per window.

    Args:
        predicted, truth: ``[N, L, 2]`` positions (m) in each window's first-frame ego frame.
        size: panel side (pixels); x (forward) points up, y (left) points left, equal axis scale.
        captions: optional text per panel.

    Returns:
        ``[size, N * size, 3]`` uint8 RGB image.
    """
    if predicted.shape != truth.shape or predicted.ndim != 3 or predicted.shape[-1] != 2:
        raise ValueError(f"predicted {predicted.shape} and truth {truth.shape} must both be [N, L, 2]")
    n = predicted.shape[0]
    canvas = Image.new("RGB", (n * size, size), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    margin = 0.1 * size
    for i in range(n):
        points = np.concatenate([predicted[i], truth[i], np.zeros((1, 2))])  # origin always in view
        centre = (points.max(0) + points.min(0)) / 2.0
        extent = max(float((points.max(0) - points.min(0)).max()), 1.0)
        scale = (size - 2 * margin) / extent

        def to_pixels(xy: np.ndarray, offset: int = i * size, c: np.ndarray = centre, s: float = scale):
            u = offset + size / 2.0 - (xy[:, 1] - c[1]) * s  # y left -> image left
            v = size / 2.0 - (xy[:, 0] - c[0]) * s  # x forward -> image up
            return [(float(a), float(b)) for a, b in zip(u, v, strict=True)]

        origin = to_pixels(np.zeros((1, 2)))
        draw.line(origin + to_pixels(truth[i]), fill=(0, 160, 0), width=3)
        draw.line(origin + to_pixels(predicted[i]), fill=(220, 0, 0), width=2)
        (ox, oy), = origin
        draw.ellipse([ox - 3, oy - 3, ox + 3, oy + 3], fill=(0, 0, 0))
        draw.rectangle([i * size, 0, (i + 1) * size - 1, size - 1], outline=(180, 180, 180))
        if captions is not None:
            draw.text((i * size + 4, 4), captions[i], fill=(0, 0, 0))
    return np.asarray(canvas)


class AVFEModule(pl.LightningModule):
    """Trains the AVFE velocity field with ``L_AVFE = L_RF + lambda_geo m(sigma) L_geo`` (paper Sec. 4.2).

    Args:
        velocity_field: the network v_phi (subclass mode, ``class_path: roxdrive.avfe.InverseDynamicsVelocityField``
            with its width, depth, CNN channels and per-frame backbone; the paper uses a Cosmos3-Nano backbone).
        std_floor: floor of the token-normalisation std; near-constant dims (z, roll, pitch) use it (1e-3).
        lambda_geo: weight of L_geo (paper 1e-3); 0 gives the paper's plain RF fine-tuning baseline.
        lambda_psi: heading weight inside L_geo (paper 5.0).
        beta_p: position Smooth-L1 transition, metres (paper 1.0).
        beta_psi: heading Smooth-L1 transition, radians (paper 0.1).
        gate: ``[low, high]`` noise range where L_geo is on, ``m(sigma) = 1[low <= sigma <= high]`` (paper
            [0.2, 0.7]); L_RF uses every sigma.
        horizons_s: L_geo horizons in seconds (paper [0.5, 1, 2, 4, 6]); those beyond the window are dropped
            with a warning (a 49-frame window covers 4 s), and a window covering none is an error.
        sigma_shift: shift of the logit-normal sigma schedule, one sigma per sequence (paper 10).
        euler_steps: Euler steps of the validation / inference sampler from sigma = 1 to 0 (default 10).
        min_speed: low-speed suppression of ``AVFE.estimate_trajectory`` in m/s (paper 0.6).
        frame_rate: data rate in Hz (12); must equal the data module's.
        lr: AdamW peak learning rate (default 3e-4; the paper gives none for the AVFE).
        weight_decay: AdamW weight decay (default 0.01).
        warmup_steps: linear warm-up optimizer steps (default 100), then cosine decay to
            ``min_lr_ratio * lr`` at the last step of the run (``trainer.estimated_stepping_batches``).
        min_lr_ratio: final learning rate as a fraction of ``lr`` (default 0.1).
        val_seed: seed of the validation sampler's noise (batch ``i`` uses ``val_seed + i``).
        plot_windows: validation windows drawn in the ``val/trajectories`` image (0 = no plot).
        cpu_threads: torch intra-op threads while the module runs on CPU (``None`` = torch's default). Small
            convolutions gain little from a second thread, and on a 2-core machine 1 leaves the other core to
            the DataLoader worker that renders frames; oversubscribed cores spin-wait and run several times slower.
        crop_top: share of each frame's rows the AVFE cuts from the top before encoding (``AVFE.crop_top``, default 0;
            0.5 keeps the embedded camera's ground and drops its sky), in training and at inference.
        metric_horizons_s: ADE horizons (s) of the validation metrics, the FDE at the last of them (paper Table 1:
            3 and 6 s); set them to what the validation window covers (the embedded 4 s window: [3, 4]), else the
            uncovered ones are reported only over windows that cover them, with a warning.
    """

    #: the end-of-run summary (``roxdrive.callbacks.RunSummary``): (metric, unit, baseline metric, baseline name); the first
    #: is the progress bar's headline.
    summary_stage = "avfe"
    summary_metrics = (("val/ade_3s", "m", "val/mean_token_ade_3s", "mean-token baseline"),
                       ("val/se2_ade_3s", "m", None, ""), ("val/rot_mean_deg", "deg", None, ""))

    def __init__(
        self,
        velocity_field: InverseDynamicsVelocityField,
        std_floor: float = 1e-3,
        lambda_geo: float = 1e-3,
        lambda_psi: float = 5.0,
        beta_p: float = 1.0,
        beta_psi: float = 0.1,
        gate: tuple[float, float] = (0.2, 0.7),
        horizons_s: Sequence[float] = (0.5, 1.0, 2.0, 4.0, 6.0),
        sigma_shift: float = 10.0,
        euler_steps: int = 10,
        min_speed: float = 0.6,
        frame_rate: float = 12.0,
        lr: float = 3e-4,
        weight_decay: float = 0.01,
        warmup_steps: int = 100,
        min_lr_ratio: float = 0.1,
        val_seed: int = 0,
        plot_windows: int = 4,
        cpu_threads: int | None = None,
        metric_horizons_s: Sequence[float] = (3.0, 6.0),
        crop_top: float = 0.0,
    ):
        super().__init__()
        problems = []
        for name, value in (("lambda_geo", lambda_geo), ("lambda_psi", lambda_psi), ("weight_decay", weight_decay),
                            ("warmup_steps", warmup_steps), ("plot_windows", plot_windows)):
            if value < 0:
                problems.append(f"{name}={value}: must be >= 0")
        for name, value in (("beta_p", beta_p), ("beta_psi", beta_psi), ("sigma_shift", sigma_shift), ("lr", lr),
                            ("frame_rate", frame_rate)):
            if not value > 0:
                problems.append(f"{name}={value}: must be > 0")
        if len(gate) != 2 or not 0.0 <= gate[0] <= gate[1] <= 1.0:
            problems.append(f"gate={list(gate)}: must be [low, high] with 0 <= low <= high <= 1")
        if euler_steps < 1:
            problems.append(f"euler_steps={euler_steps}: must be >= 1")
        if cpu_threads is not None and cpu_threads < 1:
            problems.append(f"cpu_threads={cpu_threads}: must be None or >= 1")
        if not 0.0 <= min_lr_ratio <= 1.0:
            problems.append(f"min_lr_ratio={min_lr_ratio}: must be in [0, 1]")
        if not horizons_s or any(h <= 0 for h in horizons_s):
            problems.append(f"horizons_s={list(horizons_s)}: must be a non-empty list of positive seconds")
        else:
            try:
                horizon_frames(horizons_s, frame_rate, 1)
            except ValueError as err:
                problems.append(f"horizons_s={list(horizons_s)}: {err}")
        if not 0.0 <= crop_top < 1.0:
            problems.append(f"crop_top={crop_top}: must be in [0, 1)")
        if not metric_horizons_s or any(h <= 0 for h in metric_horizons_s):
            problems.append(f"metric_horizons_s={list(metric_horizons_s)}: must be a non-empty list of positive seconds")
        if not isinstance(velocity_field, InverseDynamicsVelocityField):
            problems.append(f"velocity_field: a roxdrive.avfe.InverseDynamicsVelocityField is needed, got "
                            f"{type(velocity_field).__name__}")
        if problems:
            raise ValueError("AVFEModule: " + "; ".join(problems))
        self.save_hyperparameters(ignore=["velocity_field"])
        self.avfe = AVFE(velocity_field, TokenNormalizer(std_floor=std_floor), frame_rate=frame_rate, min_speed=min_speed,
                         crop_top=crop_top)
        horizons = dict(ade_horizons_s=tuple(metric_horizons_s), fde_horizons_s=(max(metric_horizons_s),))
        self.val_metrics = nn.ModuleDict({
            "se3": DisplacementError(frame_rate, **horizons),
            "se2": DisplacementError(frame_rate, se2=True, prefix="se2_", **horizons),
            "rot": RotationError(),
            "baseline": DisplacementError(frame_rate, prefix="mean_token_", **horizons),
        })
        self._warned_horizons = False
        self._plot: tuple[np.ndarray, np.ndarray] | None = None

    # ------------------------------------------------------------------------------------------ setup
    def setup(self, stage: str) -> None:
        """Check the data rate and window, record the frame size, and install the training token statistics."""
        dm = self.trainer.datamodule if self._trainer is not None else None
        on_cpu = self._trainer is not None and isinstance(self.trainer.accelerator, CPUAccelerator)
        if self.hparams.cpu_threads is not None and on_cpu:
            torch.set_num_threads(self.hparams.cpu_threads)
        if dm is not None and abs(getattr(dm, "frame_rate", self.hparams.frame_rate) - self.hparams.frame_rate) > 1e-6:
            raise ValueError(f"AVFEModule: frame_rate={self.hparams.frame_rate} Hz but the data module runs at "
                             f"{dm.frame_rate} Hz; set model.init_args.frame_rate to match")
        if dm is not None and getattr(dm, "task", "inverse_dynamics") != "inverse_dynamics":
            raise ValueError(f"AVFEModule needs data.init_args.task: inverse_dynamics, got {dm.task!r}")
        if dm is not None and hasattr(dm, "window_frames"):
            self.horizon_tokens(dm.window_frames - 1)
        if dm is not None and hasattr(dm, "image_height"):
            self.avfe.image_size = (int(dm.image_height), int(dm.image_width))  # inference resizes to it
        if dm is not None and hasattr(dm, "token_statistics") and (stage == "fit" or not self.avfe.normalizer.fitted):
            self.avfe.normalizer.set_statistics(*dm.token_statistics())
        if stage == "fit" and not self.avfe.normalizer.fitted:
            raise ValueError("AVFEModule has no token statistics: train with a DrivingDataModule (task: "
                             "inverse_dynamics) or call module.avfe.normalizer.set_statistics(mean, std) first")

    def horizon_tokens(self, num_tokens: int) -> list[int]:
        """L_geo horizons as token counts inside a window of ``num_tokens`` (warns once about dropped ones)."""
        kept, dropped = horizon_frames(self.hparams.horizons_s, self.hparams.frame_rate, num_tokens)
        if not kept:
            raise ValueError(f"AVFEModule: no L_geo horizon {list(self.hparams.horizons_s)} s fits a window of "
                             f"{num_tokens} tokens ({num_tokens / self.hparams.frame_rate:g} s); lengthen "
                             f"data.init_args.window_frames or shorten model.init_args.horizons_s")
        if dropped and not self._warned_horizons:
            rank_zero_warn(f"AVFEModule: L_geo horizons {dropped} s exceed the {num_tokens}-token window "
                           f"({num_tokens / self.hparams.frame_rate:g} s) and are not supervised")
            self._warned_horizons = True
        return kept

    # --------------------------------------------------------------------------------------- training
    def avfe_loss(self, frames: Tensor, tokens: Tensor, eps: Tensor, sigma: Tensor) -> dict[str, Tensor]:
        """Eq. 3 for ``frames [B, T, 3, H, W]``, ``tokens [B, L, 9]`` (token units), given noise
        ``eps [B, L, 9]`` (normalised units) and ``sigma [B]``; returns every term (scalars)."""
        hp = self.hparams
        a = self.avfe.normalizer.normalize(tokens)  # (B, L, 9)
        a_sigma = rf_interpolate(a, eps, sigma)
        v = self.avfe(frames, a_sigma, sigma)  # (B, L, 9)
        loss_rf = rf_loss(v, rf_target(a, eps))
        a_hat = self.avfe.normalizer.denormalize(clean_estimate(a_sigma, sigma, v))  # back to metres
        gate = geo_gate(sigma, *hp.gate)  # (B,) 1 inside [low, high]: only those sequences get L_geo gradient
        per_seq = geo_loss(a_hat, tokens, self.horizon_tokens(tokens.shape[1]), hp.beta_p, hp.beta_psi, hp.lambda_psi)
        loss_geo = (gate * per_seq).mean()
        return {"loss": loss_rf + hp.lambda_geo * loss_geo, "loss_rf": loss_rf, "loss_geo": loss_geo,
                "gate_fraction": gate.mean()}

    def training_step(self, batch, batch_idx: int) -> Tensor:
        b = batch.tokens.shape[0]
        sigma = sample_sigma(b, self.hparams.sigma_shift, device=self.device)  # (B,) one level per sequence
        eps = torch.randn_like(batch.tokens)
        terms = self.avfe_loss(batch.frames, batch.tokens, eps, sigma)
        self.log("train/loss", terms["loss"], batch_size=b, prog_bar=True)
        self.log_dict({f"train/{k}": terms[k] for k in ("loss_rf", "loss_geo", "gate_fraction")}, batch_size=b)
        return terms["loss"]

    # ------------------------------------------------------------------------------------- validation
    def validation_step(self, batch, batch_idx: int) -> None:
        generator = torch.Generator(device=batch.frames.device).manual_seed(self.hparams.val_seed + batch_idx)
        predicted = self.avfe.estimate(batch.frames, self.hparams.euler_steps, generator)  # (B, L, 9)
        for name in ("se3", "se2", "rot"):
            self.val_metrics[name].update(predicted, batch.tokens)
        baseline = mean_token_baseline(self.avfe.normalizer.mean, batch.tokens)
        self.val_metrics["baseline"].update(baseline, batch.tokens)
        if batch_idx == 0 and self.hparams.plot_windows:
            k = self.hparams.plot_windows
            pred_xy, _ = compose_tokens(predicted[:k])
            true_xy, _ = compose_tokens(batch.tokens[:k])
            self._plot = (pred_xy.float().cpu().numpy(), true_xy.float().cpu().numpy())

    def on_validation_epoch_end(self) -> None:
        values: dict[str, Any] = {}
        for metric in self.val_metrics.values():
            values.update(metric.compute())
            metric.reset()
        logged = {f"val/{k}": v for k, v in values.items()}
        headline = self.summary_metrics[0][0]
        if headline in logged:
            self.log(headline, logged.pop(headline), prog_bar=True)
        self.log_dict(logged)
        if self._plot is not None and not self.trainer.sanity_checking and isinstance(self.logger, WandbLogger):
            pred, true = self._plot
            fde = np.linalg.norm(pred[:, -1] - true[:, -1], axis=-1)
            captions = [f"final error {e:.2f} m" for e in fde]
            image = draw_trajectories(pred, true, captions=captions)
            self.logger.log_image(key="val/trajectories", images=[image],
                                  caption=["red: AVFE estimate, green: ground truth"])
        self._plot = None

    # --------------------------------------------------------------------------------------- plumbing
    def configure_optimizers(self):
        hp = self.hparams
        optimizer = torch.optim.AdamW(self.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)
        total = int(self.trainer.estimated_stepping_batches)
        schedule = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: warmup_cosine(step, hp.warmup_steps, total, hp.min_lr_ratio)
        )
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Refuse a checkpoint another stage wrote (``--ckpt_path`` of a planner, say) with the command to run."""
        found = checkpoint.get(STAGE_KEY)
        if found != "avfe":
            raise CheckpointError(f"checkpoint was written by stage {found!r}, but an avfe checkpoint is needed "
                                  f"(produce one with `{STAGE_COMMANDS['avfe']}`)")

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        stamp(checkpoint, "avfe", avfe={"model": dict(self.avfe.model.config), "frame_rate": self.avfe.frame_rate,
                                        "min_speed": self.avfe.min_speed, "image_size": self.avfe.image_size,
                                        "crop_top": self.avfe.crop_top})
