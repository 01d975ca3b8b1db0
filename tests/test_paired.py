"""The benchmark protocol's paired statistics (roxdrive.metrics.paired), on hand-built outcomes."""

import math

import numpy as np
import pytest
import torch

from roxdrive.evaluation import PlannerOutcomes, paired_flips
from roxdrive.metrics.paired import bootstrap_indices, paired_statistics, sign_test_pvalue


def test_sign_test_on_hand_numbers_and_by_enumeration():
    assert sign_test_pvalue(0, 0) == 1.0
    assert sign_test_pvalue(1, 6) == pytest.approx(2 * (1 + 7) / 2**7)  # 0.125
    assert sign_test_pvalue(0, 5) == pytest.approx(2 / 32) and sign_test_pvalue(5, 0) == sign_test_pvalue(0, 5)
    assert sign_test_pvalue(3, 3) == 1.0
    assert sign_test_pvalue(9, 2) == pytest.approx(2 * (math.comb(11, 0) + math.comb(11, 1) + math.comb(11, 2)) / 2**11)
    for n in range(1, 11):  # brute force: every sign pattern of n flips, the share at least as lopsided
        patterns = np.array(np.meshgrid(*[[0, 1]] * n)).reshape(n, -1).sum(axis=0)  # "fewer" count of each
        for fewer in range(n + 1):
            extreme = np.abs(patterns - n / 2) >= abs(fewer - n / 2)
            assert sign_test_pvalue(fewer, n - fewer) == pytest.approx(extreme.mean()), (n, fewer)
    with pytest.raises(ValueError, match=">= 0"):
        sign_test_pvalue(-1, 2)


# three scenes of three episodes: A loses two failures, B gains one, C keeps its one (a tie)
SCENE = np.array(["A"] * 3 + ["B"] * 3 + ["C"] * 3)
REF_FAILED = np.array([1, 1, 0, 0, 0, 0, 1, 0, 0], dtype=bool)
OTHER_FAILED = np.array([0, 0, 0, 1, 0, 0, 1, 0, 0], dtype=bool)
REF_DS = np.array([0.0, 0.0, 0.6, 0.7, 0.7, 0.7, 0.0, 0.5, 0.5])
OTHER_DS = np.array([0.6, 0.6, 0.6, 0.0, 0.7, 0.7, 0.0, 0.8, 0.5])


def test_episode_and_scene_flips_by_hand():
    stats = paired_statistics(SCENE, np.ones(9, bool), REF_FAILED, OTHER_FAILED, REF_DS, OTHER_DS, resamples=50)
    assert (stats.paired_episodes, stats.paired_scenes) == (9, 3)
    assert (stats.fewer_failures, stats.more_failures) == (2, 1)
    assert stats.sign_test_p == pytest.approx(1.0)  # 2 : 1 -> 2 * (1 + 3) / 8 = 1
    assert (stats.scenes_fewer_failures, stats.scenes_more_failures) == (1, 1)  # A better, B worse, C a tie
    assert stats.scene_sign_test_p == 1.0
    assert stats.failure_rate_diff == pytest.approx((2 - 3) / 9)
    assert stats.driving_score_diff == pytest.approx((OTHER_DS - REF_DS).sum() / 9)  # (1.2 - 0.7 + 0.3) / 9


def test_uncounted_episodes_and_empty_scenes_are_left_out():
    counted = np.array([1, 1, 0, 0, 0, 0, 1, 1, 1], dtype=bool)  # scene B drove nothing both times
    stats = paired_statistics(SCENE, counted, REF_FAILED, OTHER_FAILED, resamples=20)
    assert (stats.paired_episodes, stats.paired_scenes) == (5, 2)
    assert (stats.fewer_failures, stats.more_failures) == (2, 0)
    assert (stats.scenes_fewer_failures, stats.scenes_more_failures) == (1, 0)
    assert stats.failure_rate_diff == pytest.approx(-2 / 5)
    assert math.isnan(stats.driving_score_diff)  # no per-episode DS given


def test_bootstrap_interval_against_a_brute_force_loop():
    rng = np.random.default_rng(3)
    scene = np.repeat(np.arange(12), 3)  # 12 scenes x 3 episodes
    ref, other = rng.random(36) < 0.3, rng.random(36) < 0.2
    ref_ds, other_ds = rng.random(36), rng.random(36)
    stats = paired_statistics(scene, np.ones(36, bool), ref, other, ref_ds, other_ds, resamples=400, seed=7)
    draws = bootstrap_indices(12, 400, seed=7)
    fr, ds = [], []
    for row in draws:  # one resample: the chosen scenes' episodes, pooled
        failed_delta = count = ds_delta = 0.0
        for s in row:
            for e in range(36):
                if scene[e] == s:
                    failed_delta += float(other[e]) - float(ref[e])
                    ds_delta += other_ds[e] - ref_ds[e]
                    count += 1
        fr.append(failed_delta / count)
        ds.append(ds_delta / count)

    def percentile(values: list[float], q: float) -> float:  # linear interpolation between order statistics
        ordered = sorted(values)
        position = q * (len(ordered) - 1)
        low = int(math.floor(position))
        return ordered[low] + (position - low) * (ordered[min(low + 1, len(ordered) - 1)] - ordered[low])

    assert stats.failure_rate_diff_low == pytest.approx(percentile(fr, 0.025))
    assert stats.failure_rate_diff_high == pytest.approx(percentile(fr, 0.975))
    assert stats.driving_score_diff_low == pytest.approx(percentile(ds, 0.025))
    assert stats.driving_score_diff_high == pytest.approx(percentile(ds, 0.975))
    assert stats.failure_rate_diff_low <= stats.failure_rate_diff <= stats.failure_rate_diff_high


def test_a_clear_scene_level_gain_has_an_interval_below_zero():
    scene = np.repeat(np.arange(20), 3)
    ref = np.tile([True, False, False], 20)  # one failure in every scene ...
    other = np.zeros(60, bool)  # ... all removed
    stats = paired_statistics(scene, np.ones(60, bool), ref, other, resamples=200)
    assert (stats.scenes_fewer_failures, stats.scenes_more_failures) == (20, 0)
    assert stats.scene_sign_test_p == pytest.approx(2 / 2**20)
    assert stats.failure_rate_diff_high == pytest.approx(-1 / 3)  # every resample has the same difference


def test_bad_outcomes_are_errors():
    with pytest.raises(ValueError, match="one value per episode"):
        paired_statistics(SCENE[:8], np.ones(9, bool), REF_FAILED, OTHER_FAILED)
    with pytest.raises(ValueError, match="no episode"):
        paired_statistics(SCENE, np.zeros(9, bool), REF_FAILED, OTHER_FAILED)
    bad = OTHER_DS.copy()
    bad[4] = np.nan
    with pytest.raises(ValueError, match="non-finite Driving Score"):
        paired_statistics(SCENE, np.ones(9, bool), REF_FAILED, OTHER_FAILED, REF_DS, bad)


def outcomes(failed: np.ndarray, ds: np.ndarray, scene=tuple(SCENE)) -> PlannerOutcomes:
    return PlannerOutcomes({"closed_loop/failures": float(failed.sum())}, torch.ones(len(failed), dtype=torch.bool),
                           torch.as_tensor(failed), scene, torch.as_tensor(ds))


def test_paired_flips_of_outcomes_and_their_json_round_trip():
    ref, other = outcomes(REF_FAILED, REF_DS), outcomes(OTHER_FAILED, OTHER_DS)
    row = paired_flips(PlannerOutcomes.from_record(ref.to_record()), PlannerOutcomes.from_record(other.to_record()))
    assert (row["closed_loop/fewer_failures"], row["closed_loop/more_failures"]) == (2, 1)
    assert (row["closed_loop/scenes_fewer_failures"], row["closed_loop/scenes_more_failures"]) == (1, 1)
    assert row["closed_loop/driving_score_diff"] == pytest.approx((OTHER_DS - REF_DS).sum() / 9)
    with pytest.raises(ValueError, match="same episodes"):
        paired_flips(ref, outcomes(OTHER_FAILED, OTHER_DS, scene=tuple(reversed(SCENE))))
