"""Lightning callbacks: the GRPO stage's AVFE rollout filter and hard-scene queue, and every stage's run summary."""

from callbacks.avfe_filter import AVFEFilter, FilterResult, avfe_eligible, judged_frames
from callbacks.hard_scene_queue import HardScene, HardSceneQueue, is_hard_scene, rollout_progress
from callbacks.run_summary import RunSummary

__all__ = ["AVFEFilter", "FilterResult", "HardScene", "HardSceneQueue", "avfe_eligible", "is_hard_scene",
           "judged_frames", "rollout_progress", "RunSummary"]
