"""How well the AVFE filter (Algorithm 2, S_g of Eq. 22) tells faithful world-model sessions from unfaithful ones.

``filter_quality_rows`` tabulates the verdicts of ``roxdrive.faithfulness.judge_record`` (Algorithm 2 on a rollout
record, the function the ``roxdrive.callbacks.AVFEFilter`` callback calls) against the world model's own error draw (``RolloutRecord.is_faithful``,
``error_kind``): for the faithful sessions the share kept at eta, for every error kind and for all unfaithful
sessions the share rejected, for each the S_g percentiles (10 / 50 / 90) and, against the faithful ones, the AUROC
of S_g. Only AVFE-eligible sessions are counted (the filter keeps the others unjudged). The command line is
``python -m roxdrive.evaluation filter-quality`` (docs/avfe.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from roxdrive.faithfulness import Estimator, FilterResult, judge_record
from roxdrive.rollout import rollout
from roxdrive.world_model import FAITHFUL

#: the S_g percentiles of the table.
PERCENTILES = (10, 50, 90)


def _auroc(negative: Tensor, positive: Tensor) -> float:
    """P(a positive's score > a negative's), ties counted half (the AUROC of telling them apart by the score)."""
    if not len(negative) or not len(positive):
        return float("nan")
    from sklearn.metrics import roc_auc_score

    labels = torch.cat([torch.zeros(len(negative)), torch.ones(len(positive))])
    return float(roc_auc_score(labels.numpy(), torch.cat([negative, positive]).double().numpy()))


def filter_quality_rows(result: FilterResult, error_kind: Tensor, kinds: Sequence[str],
                        eta: float = 0.75) -> dict[str, dict[str, float]]:
    """The filter-quality table from verdicts ``result`` (any shape) and the sessions' drawn ``error_kind`` (same
    shape, long: an index into ``kinds``, ``FAITHFUL`` = -1 for a faithful session).

    Rows: ``faithful`` (``kept``: the share with S_g <= ``eta``), one per kind of ``kinds`` and ``all unfaithful``
    (``rejected``: the share with S_g > ``eta``, and ``auroc`` of S_g against the faithful sessions), each with
    ``sessions`` (eligible ones) and ``s_g_p10`` / ``_p50`` / ``_p90``; NaN where a row has no eligible session.
    """
    eligible = result.is_eligible.flatten() & torch.isfinite(result.score.flatten())
    score, kind = result.score.flatten()[eligible].double(), error_kind.flatten()[eligible]
    faithful = score[kind == FAITHFUL]
    groups = {"faithful": faithful, **{name: score[kind == k] for k, name in enumerate(kinds)},
              "all unfaithful": score[kind != FAITHFUL]}
    rows = {}
    for name, values in groups.items():
        row = {"sessions": float(len(values))}
        if name == "faithful":
            row["kept"] = float((values <= eta).double().mean()) if len(values) else float("nan")
        else:
            row["rejected"] = float((values > eta).double().mean()) if len(values) else float("nan")
        for q in PERCENTILES:
            row[f"s_g_p{q}"] = float(torch.quantile(values, q / 100)) if len(values) else float("nan")
        if name != "faithful":
            row["auroc"] = _auroc(faithful, values)
        rows[name] = row
    return rows


def filter_quality(planner: torch.nn.Module, estimator: Estimator, world_model, scenes: list, start_frames: Tensor,
                   steps: int, group_size: int = 4, eta: float = 0.75, temperature: float = 1.0, batch_size: int = 8,
                   seed: int = 0, history_frames: int = 3, history_stride: int = 4, min_speed: float = 0.6,
                   sampler_steps: int = 10, reference_steps: int | None = None) -> dict[str, dict[str, float]]:
    """``filter_quality_rows`` of ``planner``'s policy-driven rollouts: ``group_size`` sessions per episode sampled at
    ``temperature`` (as the GRPO stage samples them) in ``world_model`` (one that keeps the front video and reports
    its error draw, e.g. the embedded one with ``unfaithful_prob``), every rollout judged by ``estimator``.

    With ``reference_steps`` every record is judged a second time with that many Euler steps (its own noise stream of
    the same seed), and a row ``same verdict as <n> steps`` gives the eligible sessions and the share (``agreement``)
    whose verdict at ``sampler_steps`` is the reference's."""
    generator = torch.Generator().manual_seed(seed)
    noise = torch.Generator().manual_seed(seed)
    reference_noise = torch.Generator().manual_seed(seed)
    planner.eval()
    results, kinds, references = [], [], []
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    for lo in range(0, len(scenes), batch_size):
        record = rollout(planner, world_model, scenes[lo:lo + batch_size], start_frames[lo:lo + batch_size],
                         group_size, steps, select="sample", temperature=temperature, generator=generator,
                         history_frames=history_frames, history_stride=history_stride)
        results.append(judge_record(estimator, record, eta, min_speed, world_model.frame_rate, sampler_steps, noise))
        if reference_steps is not None:
            references.append(judge_record(estimator, record, eta, min_speed, world_model.frame_rate, reference_steps,
                                           reference_noise))
        kinds.append(record.error_kind)  # a failed session is not eligible: it is in no row
    result = FilterResult(*(torch.cat([getattr(r, f).flatten() for r in results]) for f in FilterResult._fields))
    rows = filter_quality_rows(result, torch.cat([k.flatten() for k in kinds]), world_model.error_kinds, eta)
    if reference_steps is not None:
        reference = torch.cat([r.is_faithful.flatten() for r in references])
        same = (result.is_faithful == reference)[result.is_eligible]
        rows[f"same verdict as {reference_steps} steps"] = {"sessions": float(len(same)),
                                                            "agreement": float(same.double().mean())}
    return rows
