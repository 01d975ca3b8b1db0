"""Scene selection: which of a batch's windows one GRPO update learns from (ours; docs/grpo.md "What makes GRPO
work here"). The paper learns from every scene (``AllScenes``); the two others act at the two ends of the rollout:

* ``GreedyFailureMining`` (``greedy_failures``), BEFORE the group rollout: the current policy drives every candidate
  window greedily once, and the windows where it fails (topped up with other windows) are rolled out as groups;
* ``DynamicSampling`` (``mixed``, DAPO's dynamic sampling), AFTER it: only the groups whose kept rollouts include a
  failure and a safe one stay in G*; the others carry no safety signal.

Both draw from the DataModule's training windows only; its ``batch_size`` is the candidate windows per update.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from roxdrive import grpo
from roxdrive.batches import ClosedLoopBatch
from roxdrive.rollout import rollout
from roxdrive.scoring import ScorerConfig
from roxdrive.timing import Timer, section
from roxdrive.world_model import WorldModel


class SceneSelection:
    """``windows`` picks the windows to roll out as groups, ``groups`` the groups that stay in G*; the base class
    keeps everything (the paper's rule). ``scenes_per_update`` caps the selected scenes (None: all)."""

    name = "all"

    def __init__(self, scenes_per_update: int | None = None):
        self.scenes_per_update = scenes_per_update

    def windows(self, batch: ClosedLoopBatch, policy: nn.Module, world_model: WorldModel, steps: int,
                scorer_config: ScorerConfig, history_frames: int, history_stride: int,
                timer: Timer | None = None) -> tuple[ClosedLoopBatch, Tensor | None]:
        """The windows to roll out, and ``is_greedy_failure [candidates]`` when the rule measured it (else None)."""
        return batch, None

    def groups(self, outcomes: grpo.GroupOutcomes) -> Tensor:
        """``[B]`` bool, the groups that stay in G* given their kept rollouts' failure mix."""
        return torch.ones_like(outcomes.is_mixed_group)


class AllScenes(SceneSelection):
    """``all`` (the paper's): every window is rolled out and every group stays."""


class DynamicSampling(SceneSelection):
    """``mixed``: after the rollout, the first ``scenes_per_update`` groups with mixed failure outcomes stay in G*
    (``roxdrive.grpo.first_selected``)."""

    name = "mixed"

    def groups(self, outcomes: grpo.GroupOutcomes) -> Tensor:
        return grpo.first_selected(outcomes.is_mixed_group, self.scenes_per_update)


class GreedyFailureMining(SceneSelection):
    """``greedy_failures``: one greedy rollout of the current policy per candidate window (timed as ``mining``);
    at most ``mined_share * scenes_per_update`` failed windows, the update filled up to ``scenes_per_update`` with
    the first other windows (with no cap: every failure, or every window when none failed)."""

    name = "greedy_failures"

    def __init__(self, scenes_per_update: int | None = None, mined_share: float = 1.0):
        super().__init__(scenes_per_update)
        self.mined_share = mined_share

    @torch.no_grad()
    def windows(self, batch, policy, world_model, steps, scorer_config, history_frames, history_stride,
                timer=None) -> tuple[ClosedLoopBatch, Tensor]:
        with section(timer, "mining"):
            was_training = policy.training
            policy.eval()
            greedy = rollout(policy, world_model, batch.scenes, batch.start_frame.cpu(), 1, steps, scorer_config,
                             "argmax", history_frames=history_frames, history_stride=history_stride)
            policy.train(was_training)
        is_greedy_failure = greedy.is_failed[:, 0]  # (B,)
        limit = self.scenes_per_update
        mined = None if limit is None else int(round(self.mined_share * limit))
        chosen = grpo.first_selected(is_greedy_failure, mined)
        if limit is not None:  # the rest of the update: the first other windows
            chosen |= grpo.first_selected(~chosen, limit - int(chosen.sum()))
        elif not chosen.any():  # nothing failed: every window, so that the update still runs
            chosen = torch.ones_like(chosen)
        index = torch.nonzero(chosen).flatten().tolist()
        return ClosedLoopBatch(scenes=[batch.scenes[i] for i in index], start_frame=batch.start_frame[index],
                               scene_id=[batch.scene_id[i] for i in index]), is_greedy_failure


#: the scene selections by name (``GRPOModule``'s ``selection.scenes``)
SCENE_SELECTIONS: dict[str, type[SceneSelection]] = {rule.name: rule for rule in (AllScenes, DynamicSampling,
                                                                                  GreedyFailureMining)}
