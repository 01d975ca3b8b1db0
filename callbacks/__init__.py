"""Lightning callbacks: the GRPO stage's AVFE rollout filter (and its oracle upper bound) and hard-scene queue (their rules live in
``roxdrive.faithfulness`` and ``roxdrive.grpo``), and the timing summary and run summary every stage gets."""

from callbacks.avfe_filter import AVFEFilter, OracleFilter
from callbacks.hard_scene_queue import HardScene, HardSceneQueue
from callbacks.run_summary import RunSummary
from callbacks.timing import StageTimer

__all__ = ["AVFEFilter", "OracleFilter", "HardScene", "HardSceneQueue", "RunSummary", "StageTimer"]
