"""Paired statistics of two planners on the same held-out episodes (the benchmark protocol, docs/grpo.md).

Episodes of one scene share its road, its agents and its hard spot, so they are not independent: the scene is the
unit of evidence. ``paired_statistics`` reports, for outcomes ``[E]`` of a reference and another planner on the same
episodes, the episode flips and their exact sign test, the scene flips (a scene is better when it has fewer
failures) and their exact sign test, and a paired bootstrap over scenes: 95 % intervals of the failure-rate and
Driving-Score differences (other - reference).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

#: bootstrap resamples and confidence level of the paired tables.
BOOTSTRAP_RESAMPLES = 2000
CONFIDENCE = 0.95


def sign_test_pvalue(n_fewer: int, n_more: int) -> float:
    """Exact two-sided sign test (McNemar's exact test) of paired flips: the probability, if each flip were equally
    likely either way, of a split at least as lopsided as ``n_fewer`` : ``n_more``."""
    if n_fewer < 0 or n_more < 0:
        raise ValueError(f"flip counts must be >= 0, got {n_fewer} and {n_more}")
    n = n_fewer + n_more
    tail = sum(math.comb(n, i) for i in range(min(n_fewer, n_more) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def bootstrap_indices(num_scenes: int, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0) -> np.ndarray:
    """``[R, S]`` scene indices: ``resamples`` draws of ``num_scenes`` scenes with replacement (seeded)."""
    if num_scenes < 1 or resamples < 1:
        raise ValueError(f"a bootstrap needs >= 1 scene and >= 1 resample, got {num_scenes} and {resamples}")
    return np.random.default_rng(seed).integers(num_scenes, size=(resamples, num_scenes))


def bootstrap_interval(per_scene_sum: np.ndarray, per_scene_count: np.ndarray, indices: np.ndarray,
                       confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Percentile interval of ``sum(per_scene_sum[r]) / sum(per_scene_count[r])`` over the resamples ``r`` (rows
    of ``indices``, ``bootstrap_indices``): a ratio-of-sums mean over the resampled scenes' episodes."""
    ratio = per_scene_sum[indices].sum(1) / per_scene_count[indices].sum(1)
    tail = (1.0 - confidence) / 2 * 100
    low, high = np.percentile(ratio, [tail, 100 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class PairedStatistics:
    """The paired comparison of ``other`` with ``reference`` (counts over the episodes and scenes both drove)."""

    paired_episodes: int  #: episodes both planners drove
    paired_scenes: int  #: scenes with such an episode
    fewer_failures: int  #: episodes the reference failed and ``other`` drove safely
    more_failures: int  #: the reverse
    sign_test_p: float  #: exact sign test of the episode flips
    scenes_fewer_failures: int  #: scenes where ``other`` has fewer failures
    scenes_more_failures: int
    scene_sign_test_p: float
    failure_rate_diff: float  #: (other - reference) failures per episode
    failure_rate_diff_low: float
    failure_rate_diff_high: float
    driving_score_diff: float  #: (other - reference) mean DS; NaN without per-episode DS
    driving_score_diff_low: float
    driving_score_diff_high: float

    def as_metrics(self, prefix: str = "closed_loop/") -> dict[str, float]:
        """The fields as ``{prefix + name: float}`` table columns."""
        return {prefix + k: float(v) for k, v in asdict(self).items()}


def paired_statistics(scene: np.ndarray, is_counted: np.ndarray, reference_failed: np.ndarray,
                      other_failed: np.ndarray, reference_ds: np.ndarray | None = None,
                      other_ds: np.ndarray | None = None, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = 0, confidence: float = CONFIDENCE) -> PairedStatistics:
    """Episode and scene-level paired statistics of two planners' outcomes ``[E]`` on the same episodes.

    ``scene [E]`` labels each episode's scene (any hashable values), ``is_counted [E]`` marks the episodes both
    planners drove; ``*_failed [E]`` bool; ``*_ds [E]`` the per-episode Driving Scores (optional: without them the
    DS fields are NaN). The bootstrap resamples the scenes that have a counted episode, ``resamples`` times with
    replacement (``bootstrap_indices(S, resamples, seed)``), and gives the ``confidence`` percentile intervals of
    the failure-rate and DS differences (``bootstrap_interval``).
    """
    scene, is_counted = np.asarray(scene), np.asarray(is_counted, dtype=bool)
    reference_failed, other_failed = np.asarray(reference_failed, dtype=bool), np.asarray(other_failed, dtype=bool)
    if not (scene.shape == is_counted.shape == reference_failed.shape == other_failed.shape):
        raise ValueError(f"paired outcomes need one value per episode: scene {scene.shape}, counted "
                         f"{is_counted.shape}, failed {reference_failed.shape} / {other_failed.shape}")
    if not is_counted.any():
        raise ValueError("paired outcomes: no episode was driven by both planners")
    labels, scene_of = np.unique(scene[is_counted], return_inverse=True)
    ref, oth = reference_failed[is_counted], other_failed[is_counted]
    fewer, more = int((ref & ~oth).sum()), int((~ref & oth).sum())
    count = np.bincount(scene_of, minlength=len(labels)).astype(float)  # (S,) episodes per scene
    failure_delta = np.bincount(scene_of, oth.astype(float) - ref.astype(float), minlength=len(labels))  # (S,)
    indices = bootstrap_indices(len(labels), resamples, seed)
    fr_low, fr_high = bootstrap_interval(failure_delta, count, indices, confidence)
    ds, ds_low, ds_high = math.nan, math.nan, math.nan
    if reference_ds is not None and other_ds is not None:
        ds_delta = (np.asarray(other_ds, dtype=float) - np.asarray(reference_ds, dtype=float))[is_counted]
        if not np.isfinite(ds_delta).all():
            raise ValueError("paired outcomes: a counted episode has a non-finite Driving Score")
        ds_scene = np.bincount(scene_of, ds_delta, minlength=len(labels))
        ds = float(ds_scene.sum() / count.sum())
        ds_low, ds_high = bootstrap_interval(ds_scene, count, indices, confidence)
    return PairedStatistics(
        paired_episodes=int(is_counted.sum()), paired_scenes=len(labels), fewer_failures=fewer, more_failures=more,
        sign_test_p=sign_test_pvalue(fewer, more),
        scenes_fewer_failures=int((failure_delta < 0).sum()), scenes_more_failures=int((failure_delta > 0).sum()),
        scene_sign_test_p=sign_test_pvalue(int((failure_delta < 0).sum()), int((failure_delta > 0).sum())),
        failure_rate_diff=float(failure_delta.sum() / count.sum()), failure_rate_diff_low=fr_low,
        failure_rate_diff_high=fr_high, driving_score_diff=ds, driving_score_diff_low=ds_low,
        driving_score_diff_high=ds_high)
