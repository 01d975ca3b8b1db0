"""The shared DrivingDataModule and its typed batches."""

from datamodules.batches import ClosedLoopBatch, ImitationBatch, InverseDynamicsBatch, Observation
from datamodules.driving import SOURCES, DrivingDataModule

__all__ = ["SOURCES", "ClosedLoopBatch", "DrivingDataModule", "ImitationBatch", "InverseDynamicsBatch", "Observation"]
