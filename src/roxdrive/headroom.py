"""How much of a planner's closed-loop failure could any choice it can make avoid? (a diagnosis for Sec. 4.3)

GRPO can only turn a failed episode into a safe one if a safe choice exists in the policy's own action space.
``headroom`` measures that for every failed greedy episode of a planner, from the same start in the same world
model:

* **sampled**: ``samples`` rollouts of the same policy at ``temperature`` (Algorithm 1 line 9), all L steps
  sampled; the episode has sampled headroom if any of them is safe;
* **one-step search**: every one of the K vocabulary candidates as the first decision, then the greedy policy
  (``rollout.first_decision_rollout`` with K branches: a search over the vocabulary at the decision that starts
  the episode); the episode has search headroom if any of the K branches is safe.

Each failure is also classified as at fault or not (``evaluation.at_fault_collisions``, NAVSIM's rule): a
boundary contact is always the ego's fault, an agent contact only when the ego was moving and the agent was not
behind it. A failure without any safe branch in either search is one no choice of this vocabulary, at that
decision, avoids.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from roxdrive.evaluation import at_fault_collisions
from roxdrive.planner import Planner
from roxdrive.rollout import RolloutRecord, first_decision_rollout, rollout
from roxdrive.scenes import Scene
from roxdrive.scoring import ScorerConfig


@dataclass
class Headroom:
    """``headroom`` per failed greedy episode ``[F]``: at fault, any safe sampled rollout, any safe first-step
    candidate, and the number of safe ones of each; ``episodes`` the episodes searched (F of them failed)."""

    episodes: int
    is_at_fault: Tensor
    is_obj_collision: Tensor
    has_safe_sample: Tensor
    has_safe_candidate: Tensor
    safe_samples: Tensor
    safe_candidates: Tensor

    def summary(self) -> dict[str, int]:
        """Counts for the headroom table."""
        either = self.has_safe_sample | self.has_safe_candidate
        return {"episodes": self.episodes, "failures": len(self.is_at_fault),
                "at_fault": int(self.is_at_fault.sum()), "not_at_fault": int((~self.is_at_fault).sum()),
                "obj_collisions": int(self.is_obj_collision.sum()),
                "safe_sample": int(self.has_safe_sample.sum()), "safe_candidate": int(self.has_safe_candidate.sum()),
                "avoidable": int(either.sum()), "unavoidable": int((~either).sum()),
                "unavoidable_at_fault": int((~either & self.is_at_fault).sum())}


def _safe(record: RolloutRecord) -> Tensor:
    return ~record.is_failed & ~record.is_session_failed  # (B, G)


def headroom(planner: Planner, make_world_model, scenes: list[Scene], start_frames: Tensor, steps: int,
             scorer_config: ScorerConfig | None = None, samples: int = 16, temperature: float = 1.0,
             batch_size: int = 8, seed: int = 0, history_frames: int = 3, history_stride: int = 4) -> Headroom:
    """The headroom of ``planner``'s failed greedy episodes (module docstring), each search against a fresh
    ``make_world_model()`` from the same start.

    ``scenes`` / ``start_frames [E]`` are the episodes (``evaluation.episode_starts``); ``samples`` sampled
    rollouts per failure at ``temperature`` with a generator seeded ``seed``; the one-step search runs K sessions
    per failure (K = ``planner.num_anchors``).
    """
    cfg = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    planner.eval()
    window = dict(history_frames=history_frames, history_stride=history_stride)
    failed, at_fault, collision = [], [], []
    for lo in range(0, len(scenes), batch_size):
        batch, starts = scenes[lo:lo + batch_size], start_frames[lo:lo + batch_size]
        record = rollout(planner, make_world_model(), batch, starts, 1, steps, cfg, "argmax", **window)
        is_failed = ~_safe(record)[:, 0] & ~record.is_session_failed[:, 0]
        failed += [lo + i for i in torch.nonzero(is_failed).flatten().tolist()]
        driven = record.is_terminal & record.is_valid  # (B, 1, L) the terminal step of a failed episode
        at_fault.append(((driven & record.is_lane_violation).any(-1) | at_fault_collisions(record, batch, cfg))[:, 0]
                        [is_failed])
        collision.append((driven & record.is_collision).any(-1)[:, 0][is_failed])
    generator = torch.Generator().manual_seed(seed)
    search_order = torch.Generator().manual_seed(seed)  # the K first decisions' order (the count ignores it)
    safe_samples, safe_candidates = [], []
    for i in failed:
        sampled = rollout(planner, make_world_model(), [scenes[i]], start_frames[i:i + 1], samples, steps, cfg,
                          "sample", temperature, generator, **window)
        safe_samples.append(int(_safe(sampled).sum()))
        searched, _, _ = first_decision_rollout(planner, make_world_model(), [scenes[i]], start_frames[i:i + 1],
                                                planner.num_anchors, steps, cfg, temperature, search_order, **window)
        safe_candidates.append(int(_safe(searched).sum()))
    safe_samples_t, safe_candidates_t = torch.tensor(safe_samples, dtype=torch.long), torch.tensor(safe_candidates,
                                                                                               dtype=torch.long)
    return Headroom(episodes=len(scenes), is_at_fault=torch.cat(at_fault) if at_fault else torch.zeros(0, dtype=bool),
                    is_obj_collision=torch.cat(collision) if collision else torch.zeros(0, dtype=bool),
                    has_safe_sample=safe_samples_t > 0, has_safe_candidate=safe_candidates_t > 0,
                    safe_samples=safe_samples_t, safe_candidates=safe_candidates_t)

