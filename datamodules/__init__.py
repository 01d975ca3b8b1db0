"""The shared DrivingDataModule and its typed batches."""

from datamodules.driving import SOURCES, DrivingDataModule
from roxdrive.batches import ClosedLoopBatch, ImitationBatch, InverseDynamicsBatch, Observation

__all__ = ["SOURCES", "ClosedLoopBatch", "DrivingDataModule", "ImitationBatch", "InverseDynamicsBatch", "Observation"]
