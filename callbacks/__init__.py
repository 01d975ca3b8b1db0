"""Lightning callbacks: the GRPO stage's AVFE rollout filter and hard-scene queue (their rules live in
``roxdrive.faithfulness`` and ``roxdrive.grpo``), and the timing summary every stage gets."""

from callbacks.avfe_filter import AVFEFilter
from callbacks.hard_scene_queue import HardScene, HardSceneQueue
from callbacks.timing import StageTimer

__all__ = ["AVFEFilter", "HardScene", "HardSceneQueue", "StageTimer"]
