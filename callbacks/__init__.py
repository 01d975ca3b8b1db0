"""Lightning callbacks of the GRPO stage: the AVFE rollout filter and the hard-scene queue."""

from callbacks.avfe_filter import AVFEFilter, FilterResult, avfe_eligible, judged_frames
from callbacks.hard_scene_queue import HardScene, HardSceneQueue, is_hard_scene, rollout_progress

__all__ = ["AVFEFilter", "FilterResult", "HardScene", "HardSceneQueue", "avfe_eligible", "is_hard_scene",
           "judged_frames", "rollout_progress"]
