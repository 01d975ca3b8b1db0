"""The AVFE filter-quality table (roxdrive.filter_quality) on hand-made verdicts and with stand-in estimators."""

import math

import pytest
import torch
from closed_loop_scenes import SPEED, TINY_CAMERA, straight_scene

from roxdrive.faithfulness import FilterResult
from roxdrive.filter_quality import filter_quality, filter_quality_rows
from roxdrive.planner import ConstantVelocityPlanner
from roxdrive.world_model import ERROR_KINDS, FAITHFUL, EmbeddedWorldModel

NAN = math.nan


def test_rows_by_hand():
    # faithful: 0.2, 0.5, 1.0 and one ineligible; heading_drift: 2.0, 0.6; speed_scale: 3.0; no other kind drawn
    score = torch.tensor([0.2, 0.5, 1.0, NAN, 2.0, 0.6, 3.0])
    kind = torch.tensor([FAITHFUL, FAITHFUL, FAITHFUL, FAITHFUL, 0, 0, 1])
    eligible = torch.tensor([True, True, True, False, True, True, True])
    rows = filter_quality_rows(FilterResult(score <= 0.75, eligible, score), kind, ERROR_KINDS, eta=0.75)
    assert rows["faithful"]["sessions"] == 3 and rows["faithful"]["kept"] == pytest.approx(2 / 3)
    assert rows["faithful"]["s_g_p50"] == pytest.approx(0.5)
    assert rows["faithful"]["s_g_p10"] == pytest.approx(0.2 + 0.2 * (0.5 - 0.2))  # position 0.1 x (3 - 1)
    assert rows["heading_drift"]["rejected"] == pytest.approx(1 / 2)
    # AUROC = P(unfaithful score > faithful score): 2.0 beats all three, 0.6 beats 0.2 and 0.5
    assert rows["heading_drift"]["auroc"] == pytest.approx(5 / 6)
    assert rows["speed_scale"]["rejected"] == 1.0 and rows["speed_scale"]["auroc"] == 1.0
    assert rows["lateral_drift"]["sessions"] == 0 and math.isnan(rows["lateral_drift"]["rejected"])
    assert rows["all unfaithful"]["sessions"] == 3 and rows["all unfaithful"]["rejected"] == pytest.approx(2 / 3)
    assert rows["all unfaithful"]["auroc"] == pytest.approx(8 / 9)
    assert "kept" not in rows["heading_drift"] and "auroc" not in rows["faithful"]


def standing_estimator(clips, steps=10, generator=None):
    """A stand-in AVFE that always reads a standing ego: every rollout that moved is far from its estimate."""
    return torch.zeros(len(clips), max(len(clip) for clip in clips) - 1, 3)


def test_policy_driven_table_with_a_stand_in_estimator():
    scenes = [straight_scene(f"s{i}", T=80) for i in range(4)]
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=6, unfaithful_prob=0.5, seed=1)
    rows = filter_quality(ConstantVelocityPlanner(horizon=12), standing_estimator, wm, scenes, torch.full((4,), 10),
                          steps=2, group_size=4, batch_size=2)
    # the ego drives at 5 m/s and is read as standing: every eligible session is rejected, faithful or not
    assert rows["faithful"]["kept"] == 0.0 and rows["all unfaithful"]["rejected"] == 1.0
    assert rows["faithful"]["sessions"] > 0 and rows["all unfaithful"]["sessions"] > 0
    assert rows["faithful"]["sessions"] + rows["all unfaithful"]["sessions"] == 16  # every session moved: eligible
    assert sum(rows[k]["sessions"] for k in ERROR_KINDS) == rows["all unfaithful"]["sessions"]
    with pytest.raises(ValueError, match="kept no front video"):
        observed = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=6, unfaithful_prob=0.5, observed_history=(3, 4))
        filter_quality(ConstantVelocityPlanner(horizon=12), standing_estimator, observed, scenes,
                       torch.full((4,), 10), steps=2, group_size=2)


def test_reference_steps_row_counts_the_sessions_whose_verdict_agrees():
    """``reference_steps``: a stand-in that reads the ego as standing with 1 Euler step and as driving the commanded 6
    m/s (SPEED) straight with more steps keeps every eligible session at 10 steps and rejects every one at 1: agreement 0;
    judged at 10 steps against 10, agreement 1."""

    def steps_estimator(clips, steps=10, generator=None):
        t = max(len(c) for c in clips) - 1
        traj = torch.zeros(len(clips), t, 3)
        if steps > 1:
            traj[..., 0] = SPEED / 12 * torch.arange(1, t + 1)
        return traj

    scenes = [straight_scene(f"s{i}", T=80) for i in range(4)]
    for steps, agreement in ((1, 0.0), (10, 1.0)):
        wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=6, unfaithful_prob=0.5, seed=1)
        rows = filter_quality(ConstantVelocityPlanner(horizon=12), steps_estimator, wm, scenes, torch.full((4,), 10),
                              steps=2, group_size=4, batch_size=2, sampler_steps=steps, reference_steps=10)
        row = rows["same verdict as 10 steps"]
        assert row == {"sessions": 16.0, "agreement": agreement}
        assert rows["faithful"]["kept"] == (1.0 if steps == 10 else 0.0)
