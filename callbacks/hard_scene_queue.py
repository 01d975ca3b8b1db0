"""HardSceneQueue: scenes where no valid rollout succeeded, replayed with expert-guided revision (paper
Sec. 4.3 (hard-scene revision), Eq. 12; Algorithm 1 lines "if no valid rollout ... add xi to
D_hard"; App. F: queue size 4, revision every four updates, at most 10 steps
per hard scene, alpha 1.0, gradient clipping 30.0).

Decisions taken here, once:

* The safety-progress criterion is judged on RAW outcomes, not the shaped reward: a rollout succeeds iff it
  had no terminal event (collision or boundary contact) and its raw progress (the ungated q_prog of every
  valid step, summed) reaches ``min_progress_ratio`` (0.5) of what the logged expert makes over the same
  frames (``rollout_progress``). Relative to the expert, so a scene the log drives slowly (or stops in) is
  not hard merely for being slow.
* A scene is hard iff it has rollouts and none of them succeeds (appendix: "scenes in which all sampled
  rollouts fail to satisfy the safety-progress criterion"). The rollouts judged are those that ran: a session
  the world model failed, or a duplicate leaf of tree mode, is not one; the AVFE verdict is not used, since the
  outcomes are scored on the commanded trajectory, not on the pictures (with the filter's verdict a scene whose
  rollouts were merely judged unfaithful would be sent to imitation, and with a strict filter most would be).
* The queue is first-in first-out with ``size`` slots; a scene already queued (same scene id and start
  frame) is not queued twice; admitting into a full queue evicts the oldest scene.
* A revision consumes the queue: every queued scene is revised once, then the queue is emptied (a scene
  that stays hard is admitted again by a later rollout).
* "At most 10 steps per hard scene": a hard scene contributes the logged (expert) states of its first
  ``max_steps_per_scene`` decision steps, frames ``start + l * decision_frames`` (only those with a full
  history and a full expert future), each an imitation sample (observation + expert future) for L_hard.
* The queue holds scene ids and start frames only; the samples are re-read through the DataModule when a revision
  runs (``roxdrive.grpo.RevisionData``: the training scenes by id, the revision samples of their logged states), so
  ``state_dict`` is small and a resumed run continues with the same queue. A scene of the training stream
  (``train_stream``) is not stored: the DataModule generates it again from its id (``streamed_scene``). Under DDP each rank keeps its own queue (its scenes stay on it); ``state_dict`` gathers every
  rank's queue into the checkpoint and ``load_state_dict`` deals the saved entries out again round-robin
  over the ranks of the resumed run (the same queues when the world size is unchanged).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import lightning.pytorch as pl
import torch.distributed as dist
from torch import Tensor

from roxdrive.batches import ImitationBatch
from roxdrive.grpo import RevisionData, rank_entries, revision_frames


@dataclass(frozen=True)
class HardScene:
    """A queued scene: its id and the frame its rollout started from."""

    scene_id: str
    start_frame: int


class HardSceneQueue(pl.Callback):
    """The hard-scene queue D_hard and its revision schedule (a ``roxdrive.grpo.HardSceneReplay``); in ``setup``
    it attaches itself to the GRPO module (``pl_module.hard_queue``), ``teardown`` detaches it.

    Args:
        size: queue slots (paper 4).
        every_n_updates: a revision runs after every this many RL updates (paper 4).
        max_steps_per_scene: logged decision states revised per hard scene (paper 10).
        alpha: weight of L_hard (paper 1.0).
        gradient_clip: gradient-norm clipping of the revision step (paper 30.0).
        min_progress_ratio: the share of the expert's raw progress a successful rollout needs (see the module
            docstring; the paper names the criterion but not its numbers).
    """

    def __init__(self, size: int = 4, every_n_updates: int = 4, max_steps_per_scene: int = 10, alpha: float = 1.0,
                 gradient_clip: float = 30.0, min_progress_ratio: float = 0.5):
        super().__init__()
        problems = [f"{name}={value}: must be >= 1" for name, value in
                    (("size", size), ("every_n_updates", every_n_updates), ("max_steps_per_scene", max_steps_per_scene))
                    if value < 1]
        if alpha < 0 or not gradient_clip > 0:
            problems.append(f"alpha={alpha} must be >= 0 and gradient_clip={gradient_clip} > 0")
        if not 0 <= min_progress_ratio <= 1:
            problems.append(f"min_progress_ratio={min_progress_ratio}: must lie in [0, 1]")
        if problems:
            raise ValueError("HardSceneQueue: " + "; ".join(problems))
        self.size, self.every_n_updates, self.max_steps_per_scene = size, every_n_updates, max_steps_per_scene
        self.alpha, self.gradient_clip = float(alpha), float(gradient_clip)
        self.min_progress_ratio = float(min_progress_ratio)
        self.queue: deque[HardScene] = deque(maxlen=size)
        self.admitted = 0
        self.revisions = 0

    def __len__(self) -> int:
        return len(self.queue)

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if not hasattr(pl_module, "hard_queue"):
            raise ValueError(f"HardSceneQueue is a callback of the GRPO stage; {type(pl_module).__name__} has no "
                             "hard_queue to attach to")
        pl_module.hard_queue = self

    def teardown(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        pl_module.hard_queue = None

    def admit(self, scene_id: list[str], start_frame: Tensor, is_hard: Tensor) -> int:
        """Queue the scenes flagged ``is_hard [B]``; returns how many entered (duplicates do not)."""
        entered = 0
        for sid, start, hard in zip(scene_id, start_frame.tolist(), is_hard.tolist(), strict=True):
            scene = HardScene(sid, int(start))
            if hard and scene not in self.queue:
                self.queue.append(scene)
                entered += 1
        self.admitted += entered
        return entered

    def is_due(self, update: int) -> bool:
        """A revision runs after update ``update`` (1-based count of RL updates) every ``every_n_updates``."""
        return update > 0 and update % self.every_n_updates == 0

    def revision_frames(self, start_frame: int, num_frames: int, decision_frames: int, before: int,
                        future_frames: int) -> list[int]:
        """Logged decision frames revised for one hard scene: ``start + l * decision_frames`` for
        ``l < max_steps_per_scene`` with ``before`` history frames and ``future_frames`` expert frames."""
        return revision_frames(start_frame, num_frames, decision_frames, before, future_frames,
                               self.max_steps_per_scene)

    def pop_batch(self, datamodule: RevisionData, decision_frames: int) -> ImitationBatch | None:
        """Empty the queue into one imitation batch of logged states (None when there is nothing to revise).

        ``datamodule`` is the running DataModule (``roxdrive.grpo.RevisionData``): it re-reads the stored scenes, and
        its history / future settings shape the samples (they must match the planner's).
        """
        num_frames = {h.scene_id: datamodule.stored_scene_frames(h.scene_id) for h in self.queue}
        missing = [sid for sid, n in num_frames.items() if n is None]
        if missing:
            raise ValueError(f"hard scenes {missing} are not in the training split of the DataModule; the queue was "
                             "saved with another dataset")
        before = (datamodule.history_frames - 1) * datamodule.history_stride
        states = [(h.scene_id, t) for h in self.queue
                  for t in self.revision_frames(h.start_frame, num_frames[h.scene_id], decision_frames, before,
                                                datamodule.future_frames)]
        self.queue.clear()
        if not states:
            return None
        self.revisions += 1
        return datamodule.revision_samples(states)

    def state_dict(self) -> dict[str, Any]:
        """The queue of every rank (``queues``, one list per rank; gathered under DDP) and the counters.

        Lightning builds the checkpoint on every rank, so the gather is a collective every rank joins.
        """
        mine = [[h.scene_id, h.start_frame] for h in self.queue]
        queues = [mine]
        if dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1:
            queues = [None] * dist.get_world_size()
            dist.all_gather_object(queues, mine)
        return {"queues": queues, "admitted": self.admitted, "revisions": self.revisions}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        """Restore this rank's queue: its own saved queue when the world size is unchanged, else the saved
        entries dealt out round-robin over the ranks (at most ``size`` kept per rank, the newest)."""
        rank, world = 0, 1
        if dist.is_available() and dist.is_initialized():
            rank, world = dist.get_rank(), dist.get_world_size()
        entries = rank_entries(state_dict["queues"], rank, world)
        self.queue = deque((HardScene(str(sid), int(start)) for sid, start in entries), maxlen=self.size)
        self.admitted, self.revisions = int(state_dict["admitted"]), int(state_dict["revisions"])
