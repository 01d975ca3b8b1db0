"""Evaluation metrics (torchmetrics, DDP-synchronised)."""

from roxdrive.metrics.trajectory import DisplacementError, RotationError, displacement_errors, rotation_errors

__all__ = ["DisplacementError", "RotationError", "displacement_errors", "rotation_errors"]
