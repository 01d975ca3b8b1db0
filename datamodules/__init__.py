"""The shared DrivingDataModule and its typed batches, installed as ``roxdrive.datamodules``."""

from roxdrive.deprecated_paths import redirect

redirect(__name__, "roxdrive.datamodules")  # imported as ``datamodules`` (the repository root on sys.path): the old name

from roxdrive.datamodules.driving import SOURCES, DrivingDataModule  # noqa: E402

from roxdrive.batches import ClosedLoopBatch, ImitationBatch, InverseDynamicsBatch, Observation  # noqa: E402

__all__ = ["SOURCES", "ClosedLoopBatch", "DrivingDataModule", "ImitationBatch", "InverseDynamicsBatch", "Observation"]
