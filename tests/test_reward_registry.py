"""The reward-term registry (``scoring.REWARD_TERMS``) is the one list of reward terms: a toy term added to the
registry and computed by the scorer reaches the rollout record (sampled and tree groups) and the GRPO log, with
no other change."""

import math

import pytest
import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene
from grpo_world import CHUNK, STEPS, planner_checkpoint

from roxdrive import rollout, scoring
from roxdrive.checkpoints import load_planner
from roxdrive.scoring import RewardTerm, RewardTerms, SceneScorer, ScorerConfig
from roxdrive.stages.grpo_logging import reward_term_statistics
from roxdrive.world_model import EmbeddedWorldModel


class ToyScorer(SceneScorer):
    """The scorer, plus ``q_toy``: the x of each executed chunk's last point (m, global frame)."""

    def term_values(self, traj, start_frame, start_xyyaw, start_speed):
        values, terminal_index = super().term_values(traj, start_frame, start_xyyaw, start_speed)
        return values | {"q_toy": traj[:, -1, 0]}, terminal_index


@pytest.fixture
def toy_term(monkeypatch):
    monkeypatch.setitem(scoring.REWARD_TERMS, "q_toy", RewardTerm("q_toy", "toy: the chunk's final x", logged="mean"))
    monkeypatch.setattr(rollout, "SceneScorer", ToyScorer)  # the scorer the engine builds per scene


def test_a_registered_toy_term_reaches_the_record_and_the_log(toy_term, tmp_path):
    planner = load_planner(planner_checkpoint(tmp_path / "planner.ckpt"))
    scenes, starts = [straight_scene("free"), straight_scene("car", car_x=12.0)], torch.tensor([8, 8])
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    sampled = rollout.rollout(planner, wm, scenes, starts, 2, STEPS, ScorerConfig.nuscenes(), "sample",
                              generator=torch.Generator().manual_seed(0))
    tree, _, _ = rollout.tree_rollout(planner, wm, scenes, starts, 2, STEPS, ScorerConfig.nuscenes(), 1.0,
                                      torch.Generator().manual_seed(0), 3, 4)
    for record in (sampled, tree):
        valid = record.is_valid
        assert record.q_toy.shape == valid.shape and record.q_toy.dtype == torch.float64
        final_x = record.executed[..., -1, 0]  # (B, G, L) computed independently from the executed poses
        torch.testing.assert_close(record.q_toy[valid], final_x[valid])
        assert record.q_toy[~valid].isnan().all()
        stats = reward_term_statistics(record, "clearance")
        assert stats["train/q_toy"].item() == pytest.approx(final_x[valid].mean().item())
        assert "train/q_ctr" not in stats  # logged with the centering term only
    assert sampled.is_valid.any() and tree.is_valid.any()  # the checks above ran over driven steps


def test_reward_terms_must_be_exactly_the_registered_ones():
    values = {name: [0.0] for name in scoring.REWARD_TERMS}
    assert RewardTerms([-1], **values).q_prog == [0.0]
    with pytest.raises(ValueError, match=r"missing \['reward'\], unregistered \['q_new'\]"):
        RewardTerms([-1], **{k: v for k, v in values.items() if k != "reward"}, q_new=[math.nan])
    with pytest.raises(AttributeError, match="no term 'q_new'"):
        _ = RewardTerms([-1], **values).q_new
