"""Closed-loop rollouts, closed-loop evaluation and world-model action-following evaluation.

* ``rollout`` drives a planner against a world model for L decision steps (paper Algorithm 1, lines 5-12:
  predict candidates, select k, score the executed chunk with Eq. dense_reward, advance the world model) and
  records everything the GRPO stage and the evaluator need in a ``RolloutRecord``.
* ``ClosedLoopEvaluator`` + ``ClosedLoopMetrics`` give the closed-loop table of paper Sec. "Experiments"
  (evaluation metrics; Tables 3-4): object collisions, lane violations, progress, comfort, clearance (or
  centering) and the Driving Score DS = 1_safe (5 q_prog + 3 q_comf + q_obj + q_lane) / 10.
* ``action_following`` gives paper Table 2: a world model's generated front video is read back by the AVFE
  and compared with the commanded trajectory (SE(2) ADE / FDE, rotation mean / final error).
  CLI: ``python -m roxdrive.evaluation action-following --avfe runs/avfe/checkpoints/last.ckpt``.
* ``compare_planners`` gives the closed-loop table of several planners on the same episodes and world model,
  each paired with the first: the episodes it turns from failed to safe and back, and the exact sign test of
  those flips (``sign_test_pvalue``), so a before/after table says whether a change is beyond the noise.
  CLI: ``python -m roxdrive.evaluation closed-loop --planner runs/pretrain/checkpoints/last.ckpt constant_velocity``.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image, ImageDraw
from torch import Tensor, nn
from torchmetrics import Metric

from datamodules.batches import Observation
from roxdrive.errors import DEBUG_ENV, argparse_options, debug_requested, readable_errors
from roxdrive.faithfulness import faithfulness_score, is_faithful
from roxdrive.geometry import global_to_ego_xyyaw, wrap_angle
from roxdrive.render import CATEGORY_COLORS, CameraConfig, SceneRenderer
from roxdrive.scenes import Scene
from roxdrive.scoring import SceneScorer, ScorerConfig, box_corners, driving_score
from roxdrive.world_model import EmbeddedWorldModel, WorldModel, observation, observes_generated

#: (decision steps L, frames per step) of the paper's and the embedded closed-loop benchmarks.
PRESETS = {"nuscenes": (2, 24), "inhouse": (10, 8), "embedded": (4, 12)}
#: the planner name that selects the constant-velocity baseline instead of a checkpoint.
CONSTANT_VELOCITY = "constant_velocity"
TERM_FIELDS = ("reward", "q_obj", "q_lane", "q_prog", "q_comf", "q_ctr", "d_obj", "d_lane")
FLAG_FIELDS = ("is_collision", "is_lane_violation", "is_terminal")


# ------------------------------------------------------------------------------------------- rollout
@dataclass
class RolloutRecord:
    """Everything one rollout of B scenes x G sessions x L steps produced (chunk = frames per step).

    Step fields are ``[B, G, L, ...]``; entries of steps that were not driven (``is_valid`` False: after the
    session's terminal step, after the horizon was cut short, or from the step its world-model session failed)
    hold NaN (floats), False (flags) or -1 (indices).

    index              [B, G, L] long, the selected candidate k
    log_prob           [B, G, L] log softmax(logits / temperature)[k], the behaviour policy's log-probability
    logits             [B, G, L, K] the planner's logits
    executed           [B, G, L, chunk, 3] float64 global executed poses (the commanded ones)
    executed_ego       [B, G, L, chunk, 3] float64 the same in the ego frame of the step's start pose
    start_xyyaw        [B, G, L, 3] float64 global ego pose at the step start; start_frame [B, G, L] long
    reward, q_obj, q_lane, q_prog, q_comf, q_ctr, d_obj, d_lane   [B, G, L] float64 (``RewardTerms``)
    is_collision, is_lane_violation, is_terminal                  [B, G, L] bool
    terminal_index     [B, G, L] long, first terminal point of the chunk (-1 for none)
    is_valid           [B, G, L] bool, the step was driven and scored
    obs_frames         [B, G, L, T_h, C, 3, H, W] float32 the planner's observation at each step, with
    obs_speed, obs_acceleration [B, G, L] float32 and obs_command [B, G, L] long (see ``observations``)
    video              [B, G, 1 + L chunk, 3, H, W] float32 front frames: the start frame, then every generated
                       frame (zeros after a session stopped); video_valid [B, G, 1 + L chunk] bool
    is_session_failed  [B, G] bool, failure_reason list[list[str | None]] (B x G)
    consumed_generated [B, G] bool, a generated frame was fed to the policy
    is_faithful        [B, G] bool ground truth of the world model's own error draw (all True when the
                       model reports none)
    scene_id list[str] (B); group_size G; chunk_frames chunk
    """

    scene_id: list[str]
    group_size: int
    chunk_frames: int
    index: Tensor
    log_prob: Tensor
    logits: Tensor
    executed: Tensor
    executed_ego: Tensor
    start_xyyaw: Tensor
    start_frame: Tensor
    reward: Tensor
    q_obj: Tensor
    q_lane: Tensor
    q_prog: Tensor
    q_comf: Tensor
    q_ctr: Tensor
    d_obj: Tensor
    d_lane: Tensor
    is_collision: Tensor
    is_lane_violation: Tensor
    is_terminal: Tensor
    terminal_index: Tensor
    is_valid: Tensor
    obs_frames: Tensor
    obs_speed: Tensor
    obs_acceleration: Tensor
    obs_command: Tensor
    video: Tensor
    video_valid: Tensor
    is_session_failed: Tensor
    failure_reason: list[list[str | None]]
    consumed_generated: Tensor
    is_faithful: Tensor

    @property
    def steps(self) -> int:
        return self.index.shape[2]

    def observations(self) -> Observation:
        """All stored observations flattened to B * G * L rows (scene-major, then session, then step), for
        re-running the policy with gradients; mask the result with ``is_valid.reshape(-1)``."""
        B, G, L = self.index.shape
        return Observation(frames=self.obs_frames.flatten(0, 2), speed=self.obs_speed.flatten(),
                           acceleration=self.obs_acceleration.flatten(), command=self.obs_command.flatten(),
                           scene_id=[sid for sid in self.scene_id for _ in range(G * L)])

    def commanded_from_start(self) -> Tensor:
        """``[B, G, L chunk, 3]`` the executed trajectory in the ego frame of the rollout's start pose (the
        frame of ``AVFE.estimate_trajectory(video)``); NaN after a session stopped."""
        path = self.executed.flatten(2, 3)  # (B, G, L chunk, 3)
        return global_to_ego_xyyaw(path, self.start_xyyaw[:, :, 0])


def _device(module: nn.Module) -> torch.device:
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


def select_candidates(logits: Tensor, select: Literal["argmax", "sample"], temperature: float = 1.0,
                      generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Candidate index ``[S]`` and its log-probability ``[S]`` under softmax(logits / temperature).

    ``logits [S, K]``; ``argmax`` takes the highest logit, ``sample`` draws k ~ softmax(logits / temperature)
    (paper Algorithm 1 line 8) with ``generator`` (a CPU generator: logits are moved to the CPU).
    """
    if select not in ("argmax", "sample"):
        raise ValueError(f"select={select!r}: choose 'argmax' or 'sample'")
    if not temperature > 0:
        raise ValueError(f"temperature={temperature}: must be > 0")
    log_p = F.log_softmax(logits.detach().float().cpu() / temperature, dim=-1)  # (S, K)
    if select == "argmax":
        k = log_p.argmax(dim=-1)
    else:
        k = torch.multinomial(log_p.exp(), 1, generator=generator).squeeze(-1)
    return k, log_p.gather(1, k[:, None]).squeeze(1)


def rollout(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
            group_size: int, steps: int, scorer_config: ScorerConfig | None = None,
            select: Literal["argmax", "sample"] = "argmax", temperature: float = 1.0,
            generator: torch.Generator | None = None, history_frames: int = 3,
            history_stride: int = 4) -> RolloutRecord:
    """Closed-loop rollout of ``planner`` in ``world_model`` (paper Algorithm 1, lines 5-12), without gradients.

    Each step: observation of every live session -> planner -> select k (``select_candidates``) -> the world
    model executes the first ``chunk_frames`` points -> the executed chunk is scored against the logged scene
    (``SceneScorer``, Eq. dense_reward) -> a session stops at its first terminal event, at the horizon
    ``steps``, or when its world-model session fails. The planner's mode (train / eval) is the caller's.

    Args:
        planner: maps an ``Observation`` to a ``PlannerOutput`` (trajectories [S, K, n >= chunk, 3], logits).
        world_model: any ``WorldModel``.
        scenes, start_frames: B scenes and their rollout start frames ``[B]``.
        group_size: G sessions per scene from the same initial state.
        steps: L decision steps; the scenes must hold ``steps * chunk_frames`` frames after each start.
        scorer_config: the scorer preset (default ``ScorerConfig.nuscenes()``).
        select, temperature, generator: see ``select_candidates``.
        history_frames, history_stride: the planner's observation window (as in the DataModule).
    """
    cfg = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
    chunk, B, G, L = world_model.chunk_frames, len(scenes), group_size, steps
    start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
    if steps < 1:
        raise ValueError(f"steps={steps}: must be >= 1")
    short = [f"{s.scene_id} (start {int(t)}, {s.num_frames} frames)" for s, t in zip(scenes, start_frames, strict=True)
             if int(t) + steps * chunk > s.num_frames - 1]
    if short:
        raise ValueError(f"a rollout of {steps} x {chunk} frames runs past the end of scenes {', '.join(short)}; "
                         "start earlier (DataModule rollout_frames >= steps * chunk_frames) or take fewer steps")
    sessions = world_model.reset(scenes, start_frames, group_size)
    scorers = [SceneScorer(scene, cfg) for scene in scenes]
    S, device = len(sessions), _device(planner)
    rec: dict[str, list[Tensor]] = {name: [] for name in ("index", "log_prob", "logits", "executed", "executed_ego",
                                                         "start_xyyaw", "start_frame", "is_valid", "obs_frames",
                                                         "obs_speed", "obs_acceleration", "obs_command",
                                                         "terminal_index", *TERM_FIELDS, *FLAG_FIELDS)}
    for _ in range(L):
        live = sessions.is_live
        obs = observation(sessions, history_frames, history_stride)
        sessions.consumed_generated = sessions.consumed_generated | (live & observes_generated(
            sessions, history_frames, history_stride))
        with torch.no_grad():
            out = planner(replace(obs).to(device))
        if out.trajectories.shape[2] < chunk:
            raise ValueError(f"the planner's trajectories have {out.trajectories.shape[2]} points, fewer than the "
                             f"world model's chunk_frames={chunk}")
        k, log_p = select_candidates(out.logits, select, temperature, generator)
        action = out.trajectories.detach().cpu().double()[torch.arange(S), k]  # (S, n, 3) ego frame
        before = sessions
        result = world_model.step(sessions, action)
        sessions, valid = result.sessions, result.is_valid
        terms = {name: torch.full((S,), math.nan, dtype=torch.float64) for name in TERM_FIELDS}
        terms |= {name: torch.zeros(S, dtype=torch.bool) for name in FLAG_FIELDS}
        terminal_index = torch.full((S,), -1, dtype=torch.long)
        speed0 = before.scorer_speed()
        for b in torch.unique(before.scene_index[valid]).tolist():
            idx = torch.nonzero(valid & (before.scene_index == b)).flatten()
            scored = scorers[b].score(result.executed[idx].numpy(), before.frame[idx].numpy(),
                                      before.ego_xyyaw[idx].numpy(), speed0[idx].numpy())
            for name in (*TERM_FIELDS, *FLAG_FIELDS):
                terms[name][idx] = torch.as_tensor(getattr(scored, name)).to(terms[name].dtype)
            terminal_index[idx] = torch.as_tensor(scored.terminal_index, dtype=torch.long)
        sessions = replace(sessions, is_active=sessions.is_active & ~terms["is_terminal"])
        rec["index"].append(torch.where(valid, k, -1))
        rec["log_prob"].append(torch.where(valid, log_p, math.nan))
        rec["logits"].append(out.logits.detach().float().cpu())
        rec["executed"].append(result.executed)
        rec["executed_ego"].append(torch.where(valid[:, None, None], action[:, :chunk], math.nan))
        rec["start_xyyaw"].append(before.ego_xyyaw)
        rec["start_frame"].append(before.frame)
        rec["is_valid"].append(valid)
        rec["obs_frames"].append(obs.frames)
        rec["obs_speed"].append(obs.speed)
        rec["obs_acceleration"].append(obs.acceleration)
        rec["obs_command"].append(obs.command)
        rec["terminal_index"].append(terminal_index)
        for name in (*TERM_FIELDS, *FLAG_FIELDS):
            rec[name].append(terms[name])
    grid = {name: torch.stack(values, dim=1).reshape(B, G, L, *values[0].shape[1:]) for name, values in rec.items()}
    video = sessions.front_video.reshape(B, G, *sessions.front_video.shape[1:])  # (B, G, 1 + L chunk, 3, H, W)
    video_valid = torch.cat([torch.ones(B, G, 1, dtype=torch.bool), grid["is_valid"].repeat_interleave(chunk, -1)], -1)
    faithful = sessions.state.get("is_faithful", torch.ones(S, dtype=torch.bool))
    return RolloutRecord(
        scene_id=[s.scene_id for s in scenes], group_size=G, chunk_frames=chunk, **grid, video=video,
        video_valid=video_valid, is_session_failed=sessions.is_session_failed.reshape(B, G),
        failure_reason=[sessions.failure_reason[b * G:(b + 1) * G] for b in range(B)],
        consumed_generated=sessions.consumed_generated.reshape(B, G), is_faithful=faithful.reshape(B, G))


# ------------------------------------------------------------------------------------------- metrics
def episode_summary(record: RolloutRecord) -> dict[str, Tensor]:
    """Per-episode (scene x session) aggregates ``[B, G]`` of a rollout, as the closed-loop table counts them.

    An episode is one session; it counts (``is_counted``) when its world-model session did not fail and it
    drove at least one step. Over the steps it drove (up to and including a terminal step):
    progress, comfort, q_obj, q_lane = the mean of the step terms; clearance = mean of (q_obj + q_lane) / 2;
    centering = mean of q_ctr over the steps where it is defined (NaN if none);
    is_safe = no terminal step; obj_collision / lane_violation = its terminal step had an object / boundary
    contact (a step with both counts in both); driving_score = ``scoring.driving_score`` of those means and
    is_safe, i.e. DS = 1_safe (5 progress + 3 comfort + q_obj + q_lane) / 10 (paper Sec. "Experiments").
    """
    valid = record.is_valid
    driven = valid.sum(-1)  # (B, G)

    def mean(x: Tensor) -> Tensor:
        ok = valid & ~torch.isnan(x)
        count = ok.sum(-1)
        return torch.where(count > 0, torch.where(ok, x, 0.0).sum(-1) / count.clamp(min=1), math.nan)

    terminal = record.is_terminal & valid
    q_prog, q_comf, q_obj, q_lane = (mean(record.q_prog), mean(record.q_comf), mean(record.q_obj),
                                     mean(record.q_lane))
    is_safe = ~terminal.any(-1)
    ds = torch.as_tensor(driving_score(q_prog.numpy(), q_comf.numpy(), q_obj.numpy(), q_lane.numpy(),
                                       is_safe.numpy()))
    return dict(is_counted=~record.is_session_failed & (driven > 0), steps=driven, is_safe=is_safe,
                obj_collision=(terminal & record.is_collision).any(-1),
                lane_violation=(terminal & record.is_lane_violation).any(-1), progress=q_prog, comfort=q_comf,
                q_obj=q_obj, q_lane=q_lane, clearance=mean((record.q_obj + record.q_lane) / 2),
                centering=mean(record.q_ctr), driving_score=ds)


class ClosedLoopMetrics(Metric):
    """The closed-loop table (paper Sec. "Experiments", Tables 3-4), summed over episodes and DDP ranks.

    ``compute`` returns ``closed_loop/obj_collisions`` and ``closed_loop/lane_violations`` (episode counts),
    ``closed_loop/failures`` (episodes with either: one with both counts once),
    ``closed_loop/progress``, ``closed_loop/comfort``, ``closed_loop/clearance`` or ``closed_loop/centering``
    (``quality_term``), ``closed_loop/driving_score`` (means over counted episodes, see ``episode_summary``),
    ``closed_loop/episodes`` (counted), ``closed_loop/failed_sessions`` and ``closed_loop/steps`` (mean steps
    driven). With G = 1 an episode is a scene.
    """

    full_state_update = False
    SUMS = ("obj_collision", "lane_violation", "failure", "progress", "comfort", "quality", "driving_score", "steps")

    def __init__(self, quality_term: Literal["clearance", "centering"] = "clearance"):
        super().__init__()
        if quality_term not in ("clearance", "centering"):
            raise ValueError(f"quality_term={quality_term!r}: choose 'clearance' or 'centering'")
        self.quality_term = quality_term
        for name in (*self.SUMS, "episodes", "quality_count", "failed"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, record: RolloutRecord) -> None:
        ep = episode_summary(record)
        counted = ep["is_counted"]
        ep["quality"] = ep[self.quality_term]
        ep["failure"] = ~ep["is_safe"]
        for name in self.SUMS:
            value = ep[name].to(torch.float64)
            setattr(self, name, getattr(self, name) + torch.where(counted & ~torch.isnan(value), value, 0.0).sum())
        self.quality_count += (counted & ~torch.isnan(ep["quality"].double())).sum()
        self.episodes += counted.sum()
        self.failed += record.is_session_failed.sum()

    def compute(self) -> dict[str, Tensor]:
        n = self.episodes.clamp(min=1)
        return {"closed_loop/obj_collisions": self.obj_collision, "closed_loop/lane_violations": self.lane_violation,
                "closed_loop/failures": self.failure,
                "closed_loop/progress": self.progress / n, "closed_loop/comfort": self.comfort / n,
                f"closed_loop/{self.quality_term}": self.quality / self.quality_count.clamp(min=1),
                "closed_loop/driving_score": self.driving_score / n, "closed_loop/episodes": self.episodes,
                "closed_loop/failed_sessions": self.failed, "closed_loop/steps": self.steps / n}


class ClosedLoopEvaluator:
    """Runs any planner against any world model for L decision steps and accumulates the closed-loop table.

    Args:
        world_model: the world model (its ``chunk_frames`` is the frames per step).
        steps: decision steps L (presets in ``PRESETS``: nuScenes 2 x 24, in-house 10 x 8, embedded 4 x 12).
        scorer_config: the scorer preset; its ``quality_term`` names the quality column.
        group_size: sessions per scene (1 for evaluation; each session is an episode).
        select, temperature: greedy ``argmax`` (the default) or ``sample`` at ``temperature``.
        history_frames, history_stride: the planner's observation window.
        seed: seed of the sampling generator.
    """

    def __init__(self, world_model: WorldModel, steps: int = 4, scorer_config: ScorerConfig | None = None,
                 group_size: int = 1, select: Literal["argmax", "sample"] = "argmax", temperature: float = 1.0,
                 history_frames: int = 3, history_stride: int = 4, seed: int = 0):
        if steps < 1 or group_size < 1:
            raise ValueError(f"steps={steps} and group_size={group_size} must be >= 1")
        self.world_model = world_model
        self.steps, self.group_size = steps, group_size
        self.scorer_config = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
        self.select, self.temperature = select, temperature
        self.history_frames, self.history_stride = history_frames, history_stride
        self.generator = torch.Generator().manual_seed(seed)
        self.metrics = ClosedLoopMetrics(self.scorer_config.quality_term)

    def __call__(self, planner: nn.Module, scenes: list[Scene], start_frames: Tensor) -> RolloutRecord:
        """Roll out ``planner`` on the scenes, update ``metrics`` and return the record."""
        record = rollout(planner, self.world_model, scenes, start_frames, self.group_size, self.steps,
                         self.scorer_config, self.select, self.temperature, self.generator, self.history_frames,
                         self.history_stride)
        self.metrics.update(record)
        return record


def load_eval_planner(spec: str, horizon: int = 36) -> nn.Module:
    """The planner a closed-loop evaluation runs: ``constant_velocity`` (``ConstantVelocityPlanner`` with
    ``horizon`` points, the baseline) or the path of a ``pretrain`` or ``grpo`` stage checkpoint (rebuilt with
    ``roxdrive.stages.pretrain.load_planner``; any other stage's checkpoint is a ``CheckpointError`` naming
    the command that writes the right one)."""
    from roxdrive.planner import ConstantVelocityPlanner
    from roxdrive.stages.pretrain import load_planner

    if spec == CONSTANT_VELOCITY:
        return ConstantVelocityPlanner(horizon=horizon)
    return load_planner(spec)


def episode_starts(scenes: list[Scene], start_frames: Tensor, per_scene: int, stride: int,
                   span: int) -> tuple[list[Scene], Tensor]:
    """Closed-loop episodes (Sec. "Experiments"): ``per_scene`` per scene, ``stride`` frames apart from its start
    frame, those whose ``span`` frames fit in the scene; returns the episodes' scenes and start frames ``[E]``."""
    episodes = [(scene, start + k * stride) for scene, start in zip(scenes, torch.as_tensor(start_frames).tolist(),
                                                                    strict=True)
                for k in range(per_scene) if start + k * stride + span <= scene.num_frames - 1]
    return [scene for scene, _ in episodes], torch.tensor([start for _, start in episodes], dtype=torch.long)


def sign_test_pvalue(n_fewer: int, n_more: int) -> float:
    """Exact two-sided sign test (McNemar's exact test) of paired episode flips: the probability, if each flip
    were equally likely either way, of a split at least as lopsided as ``n_fewer`` : ``n_more``."""
    if n_fewer < 0 or n_more < 0:
        raise ValueError(f"flip counts must be >= 0, got {n_fewer} and {n_more}")
    n = n_fewer + n_more
    tail = sum(math.comb(n, i) for i in range(min(n_fewer, n_more) + 1)) / 2**n
    return min(1.0, 2.0 * tail)


def compare_planners(planners: dict[str, nn.Module], make_world_model, scenes: list[Scene], start_frames: Tensor,
                     steps: int, scorer_config: ScorerConfig | None = None, batch_size: int = 8,
                     history_frames: int = 3, history_stride: int = 4) -> dict[str, dict[str, float]]:
    """The closed-loop table (one row per planner) on the same episodes, each planner against a fresh world model
    from ``make_world_model()`` (same seed: the same sessions are unfaithful for every planner).

    Every planner after the first is paired with it over the episodes both drove: ``closed_loop/fewer_failures``
    (the first failed, this one is safe), ``closed_loop/more_failures`` (the reverse) and
    ``closed_loop/sign_test_p``, their ``sign_test_pvalue``.
    """
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    rows, outcomes = {}, []
    for name, planner in planners.items():
        evaluator = ClosedLoopEvaluator(make_world_model(), steps, scorer_config, history_frames=history_frames,
                                        history_stride=history_stride)
        planner.eval()
        counted, failed = [], []
        for lo in range(0, len(scenes), batch_size):
            episode = episode_summary(evaluator(planner, scenes[lo:lo + batch_size], start_frames[lo:lo + batch_size]))
            counted.append(episode["is_counted"].flatten())
            failed.append(~episode["is_safe"].flatten())
        rows[name] = {k: float(v) for k, v in evaluator.metrics.compute().items()}
        outcomes.append((name, torch.cat(counted), torch.cat(failed)))
    _, ref_counted, ref_failed = outcomes[0]
    for name, counted, failed in outcomes[1:]:
        both = ref_counted & counted
        fewer, more = int((both & ref_failed & ~failed).sum()), int((both & ~ref_failed & failed).sum())
        rows[name] |= {"closed_loop/fewer_failures": float(fewer), "closed_loop/more_failures": float(more),
                       "closed_loop/sign_test_p": sign_test_pvalue(fewer, more)}
    return rows


# -------------------------------------------------------------------------------------------- tables
#: table columns that count episodes or sessions (printed as integers; every other column with 3 decimals).
COUNT_COLUMNS = ("obj_collisions", "lane_violations", "failures", "fewer_failures", "more_failures", "episodes",
                 "failed_sessions", "videos", "unfaithful")


def table_columns(rows: dict[str, dict[str, float]]) -> list[str]:
    """Every key of ``rows``, in order of first appearance (rows may add columns, e.g. the filter's AUROC)."""
    if not rows:
        raise ValueError("rows: nothing to tabulate")
    return list(dict.fromkeys(k for row in rows.values() for k in row))


def format_table(rows: dict[str, dict[str, float]], title: str = "method",
                 counts: Sequence[str] = COUNT_COLUMNS) -> str:
    """A markdown table: one row per name, one column per key (``table_columns``, ``closed_loop/`` dropped).

    Columns named in ``counts`` are printed as integers, the others with three decimals (a rate of 1 stays
    ``1.000``, so counts and rates cannot be confused); a key a row lacks prints as ``nan``.
    """
    keys = table_columns(rows)
    short = [k.split("/")[-1] for k in keys]

    def cell(v: float, column: str) -> str:
        v = float(v)
        return f"{v:.0f}" if column in counts and math.isfinite(v) else f"{v:.3f}"

    lines = ["| " + " | ".join([title, *short]) + " |", "|" + "---|" * (len(short) + 1)]
    for name, row in rows.items():
        cells = [cell(row.get(k, math.nan), c) for k, c in zip(keys, short, strict=True)]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines)


def write_table(rows: dict[str, dict[str, float]], folder: str | Path, stem: str, title: str = "method") -> list[Path]:
    """Write ``rows`` as ``<stem>.csv`` and ``<stem>.md`` into ``folder``; returns the two paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = table_columns(rows)
    with open(folder / f"{stem}.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([title, *keys])
        writer.writerows([[name, *(float(row.get(k, math.nan)) for k in keys)] for name, row in rows.items()])
    (folder / f"{stem}.md").write_text(format_table(rows, title) + "\n")
    return [folder / f"{stem}.csv", folder / f"{stem}.md"]


# ---------------------------------------------------------------------------------------------- BEV
def draw_bev(scene: Scene, executed: Tensor, start_xyyaw: Tensor, frame: int, terminal_point: int | None = None,
             size: int = 256, extent_m: float = 70.0, ego_length: float = 4.084, ego_width: float = 1.85,
             ego_shift: float = 0.5, title: str = "") -> Image.Image:
    """A bird's-eye picture of one rollout, drawn with Pillow in the start pose's ego frame (forward = up).

    ``executed [t, 3]`` global executed poses (NaN rows ignored), ``start_xyyaw [3]`` global start pose,
    ``frame`` the scene frame whose agents are drawn (usually the last driven or the terminal one),
    ``terminal_point`` the index into ``executed`` of the terminal event (marked with a red box and cross).
    Drawn: drivable area, boundaries (white), dividers (grey), the expert path (yellow), agents (category
    colours), the ego path (green) and the ego box at its last pose (blue), the box as the scorer places it
    (``ego_length`` x ``ego_width``, centre ``ego_shift`` m ahead of the pose). ``extent_m`` metres span the width.
    """
    img = Image.new("RGB", (size, size), (40, 60, 35))
    draw = ImageDraw.Draw(img)
    scale = size / extent_m
    start = torch.as_tensor(start_xyyaw, dtype=torch.float64)

    def px(xy_global: np.ndarray) -> list[tuple[float, float]]:
        xy = np.asarray(xy_global, dtype=np.float64).reshape(-1, 2)
        pose = torch.cat([torch.from_numpy(xy), torch.zeros(len(xy), 1, dtype=torch.float64)], -1)
        local = global_to_ego_xyyaw(pose, start).numpy()  # ego x forward (up), y left
        return [(size / 2 - y * scale, size * 0.8 - x * scale) for x, y, _ in local]

    for ring in scene.map.get("drivable", None).lines() if "drivable" in scene.map else []:
        draw.polygon(px(ring), fill=(70, 70, 74))
    for layer, colour, width in (("divider", (150, 150, 150), 1), ("boundary", (235, 235, 235), 2)):
        for line in scene.map[layer].lines() if layer in scene.map else []:
            draw.line(px(line), fill=colour, width=width)
    expert = scene.ego_xyyaw()[:, :2]
    draw.line(px(expert), fill=(220, 200, 40), width=1)
    f = min(max(int(frame), 0), scene.num_frames - 1)
    for a in np.nonzero(scene.agent_valid[:, f])[0]:
        pose = scene.agent_pose[a, f][[0, 1, 3]]
        corners = box_corners(pose, scene.agent_size[a, 0], scene.agent_size[a, 1])
        colour = tuple(int(255 * c) for c in CATEGORY_COLORS.get(str(scene.agent_category[a]), (0.8, 0.8, 0.8)))
        draw.polygon(px(corners), outline=colour, fill=colour)
    path = executed[~torch.isnan(executed).any(-1)].double().numpy()
    if len(path):
        draw.line(px(np.concatenate([start[None, :2].numpy(), path[:, :2]])), fill=(60, 220, 90), width=2)
        draw.polygon(px(box_corners(path[-1], ego_length, ego_width, ego_shift)), outline=(80, 140, 255))
    if terminal_point is not None and 0 <= terminal_point < len(executed):
        hit = executed[terminal_point].double().numpy()
        draw.polygon(px(box_corners(hit, ego_length, ego_width, ego_shift)), outline=(255, 40, 40))
        (cx, cy), r = px(hit[None, :2])[0], 6
        draw.line([(cx - r, cy - r), (cx + r, cy + r)], fill=(255, 40, 40), width=2)
        draw.line([(cx - r, cy + r), (cx + r, cy - r)], fill=(255, 40, 40), width=2)
    if title:
        draw.text((4, 4), title, fill=(255, 255, 255))
    return img


def rollout_pictures(record: RolloutRecord, scenes: list[Scene], limit: int = 4,
                     scorer_config: ScorerConfig | None = None) -> list[tuple[str, Image.Image]]:
    """BEV pictures ``(caption, image)`` of the first session of up to ``limit`` scenes of a rollout; the ego box
    is the one ``scorer_config`` (default nuScenes) scores: its size or the scene's own, and its shift."""
    cfg = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
    out = []
    for b, scene in enumerate(scenes[:limit]):
        length, width = ((cfg.ego_length, cfg.ego_width) if cfg.ego_length is not None
                         else (float(scene.ego_size[0]), float(scene.ego_size[1])))
        valid = record.is_valid[b, 0]
        executed = record.executed[b, 0].flatten(0, 1)  # (L chunk, 3)
        terminal = torch.nonzero(record.is_terminal[b, 0] & valid).flatten()
        point, frame = None, int(record.start_frame[b, 0, 0])
        if len(terminal):
            step = int(terminal[0])
            point = step * record.chunk_frames + int(record.terminal_index[b, 0, step])
            frame += point + 1
        else:
            frame += int(valid.sum()) * record.chunk_frames
        outcome = "safe" if point is None else ("collision" if bool(record.is_collision[b, 0].any())
                                                else "lane violation")
        caption = f"{scene.scene_id}: {outcome}, reward {float(record.reward[b, 0].nansum()):.2f}"
        out.append((caption, draw_bev(scene, executed, record.start_xyyaw[b, 0, 0], frame, point,
                                      ego_length=length, ego_width=width, ego_shift=cfg.ego_shift, title=caption)))
    return out


# --------------------------------------------------------------------------------- action following
def trajectory_errors(estimated: Tensor, commanded: Tensor) -> dict[str, Tensor]:
    """Paper Table 2 errors of ``estimated`` vs ``commanded`` ``[..., T, 3]`` (same frame; m, rad) -> ``[...]``:
    SE(2) ADE / FDE (m, mean / final planar displacement), rotation mean / final (deg, |wrapped yaw error|)."""
    if estimated.shape != commanded.shape or estimated.shape[-1] != 3:
        raise ValueError(f"estimated {tuple(estimated.shape)} and commanded {tuple(commanded.shape)} must match "
                         "as [..., T, 3]")
    disp = torch.linalg.vector_norm(estimated[..., :2] - commanded[..., :2], dim=-1)  # (..., T)
    rot = torch.rad2deg(wrap_angle(estimated[..., 2] - commanded[..., 2]).abs())
    return {"ade": disp.mean(-1), "fde": disp[..., -1], "rot_mean": rot.mean(-1), "rot_final": rot[..., -1]}


def expert_actions(scene: Scene, frame: int, count: int) -> Tensor:
    """The log's next ``count`` poses after ``frame`` in the ego frame of ``frame`` ``[count, 3]`` float64."""
    xyyaw = torch.as_tensor(scene.ego_xyyaw())
    last = scene.num_frames - 1
    future = xyyaw[torch.clamp(torch.arange(frame + 1, frame + 1 + count), max=last)]
    return global_to_ego_xyyaw(future, xyyaw[min(frame, last)])


def world_model_video(world_model: WorldModel, scenes: list[Scene], start_frames: Tensor, frames: int,
                      group_size: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    """Drive ``group_size`` sessions of ``world_model`` per scene along the scene's expert log for ``frames``
    frames (S = B x G sessions, scene-major; each session draws its own action-following error).

    Returns the front video ``[S, 1 + frames, 3, H, W]``, the commanded trajectory ``[S, frames, 3]`` in the start
    ego frame, and the model's ground-truth faithfulness ``[S]`` (all True when it reports none).
    """
    chunk = world_model.chunk_frames
    if frames % chunk:
        raise ValueError(f"frames={frames} must be a multiple of the world model's chunk_frames={chunk}")
    sessions = world_model.reset(scenes, start_frames, group_size)
    for _ in range(frames // chunk):
        actions = torch.stack([expert_actions(scenes[int(b)], int(f), chunk)
                               for b, f in zip(sessions.scene_index, sessions.frame, strict=True)])
        result = world_model.step(sessions, actions)
        sessions = result.sessions
    if sessions.is_session_failed.any():
        raise RuntimeError(f"world-model sessions failed: {[r for r in sessions.failure_reason if r]}")
    commanded = global_to_ego_xyyaw(sessions.executed, sessions.start_xyyaw)
    faithful = sessions.state.get("is_faithful", torch.ones(len(sessions), dtype=torch.bool))
    return sessions.front_video, commanded, faithful


def logged_video(scenes: list[Scene], start_frames: Tensor, frames: int, camera: CameraConfig
                 ) -> tuple[Tensor, Tensor]:
    """The "GT video" row: front frames rendered at the logged poses ``[B, 1 + frames, 3, H, W]`` and the logged
    trajectory ``[B, frames, 3]`` in the start ego frame."""
    videos, trajs = [], []
    for scene, t in zip(scenes, torch.as_tensor(start_frames).tolist(), strict=True):
        idx = torch.arange(t, t + frames + 1).clamp(max=scene.num_frames - 1)
        xyyaw = torch.as_tensor(scene.ego_xyyaw())[idx]
        videos.append(SceneRenderer(scene, camera).front(xyyaw, idx))
        trajs.append(global_to_ego_xyyaw(xyyaw[1:], xyyaw[0]))
    return torch.stack(videos), torch.stack(trajs)


def action_following_row(estimated: Tensor, commanded: Tensor, faithful: Tensor | None = None,
                         eta: float = 0.75) -> dict[str, float]:
    """Table 2 row (means over videos) from AVFE estimates and commanded trajectories ``[B, T, 3]``.

    ``videos`` counts the videos. With both faithful and unfaithful videos (``faithful [B]``), adds the
    faithfulness-filter diagnostics of Eq. sr: ``unfaithful`` (their count), AUROC of the score S for telling
    unfaithful from faithful videos, the kept share of faithful videos and the rejected share of unfaithful ones
    at ``eta``.
    """
    row = {k: float(v.mean()) for k, v in trajectory_errors(estimated.double(), commanded.double()).items()}
    row["videos"] = float(len(estimated))
    if faithful is not None and 0 < int(faithful.sum()) < len(faithful):
        from sklearn.metrics import roc_auc_score

        score = faithfulness_score(estimated.double(), commanded.double())
        row["unfaithful"] = float((~faithful).sum())
        row["auroc"] = float(roc_auc_score((~faithful).numpy(), score.numpy()))
        kept = is_faithful(score, eta)
        row["kept_faithful"] = float(kept[faithful].float().mean())
        row["rejected_unfaithful"] = float((~kept[~faithful]).float().mean())
    return row


def action_following(avfe, scenes: list[Scene], start_frames: Tensor, camera: CameraConfig,
                     unfaithful_probs: Sequence[float] = (0.0, 0.5), frames: int = 48, chunk_frames: int = 12,
                     batch_size: int = 8, seed: int = 0, group_size: int = 4) -> dict[str, dict[str, float]]:
    """Paper Table 2 for the embedded world model: rows ``GT video`` and ``embedded p=<prob>`` per probability.

    Each scene's expert log trajectory is commanded for ``frames`` frames; the AVFE (``estimate_trajectory``)
    reads the front video back and ``action_following_row`` compares it with the command. The GT row has one
    video per scene, the world-model rows ``group_size`` sessions per scene (each with its own error draw).
    """
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    batches = [range(i, min(i + batch_size, len(scenes))) for i in range(0, len(scenes), batch_size)]

    def estimate(video: Tensor, gen: torch.Generator) -> Tensor:
        return avfe.estimate_trajectory(video.to(_device(avfe)), generator=gen).cpu()

    rows = {}
    est, cmd = [], []
    gen = torch.Generator().manual_seed(seed)  # every row starts from the same AVFE noise stream
    for idx in batches:
        video, traj = logged_video([scenes[i] for i in idx], start_frames[list(idx)], frames, camera)
        est.append(estimate(video, gen))
        cmd.append(traj)
    rows["GT video"] = action_following_row(torch.cat(est), torch.cat(cmd))
    for p in unfaithful_probs:
        model = EmbeddedWorldModel(camera, chunk_frames=chunk_frames, unfaithful_prob=p, seed=seed)
        est, cmd, faithful = [], [], []
        gen = torch.Generator().manual_seed(seed)
        for idx in batches:
            video, traj, ok = world_model_video(model, [scenes[i] for i in idx], start_frames[list(idx)], frames,
                                                group_size)
            est.append(estimate(video, gen))
            cmd.append(traj)
            faithful.append(ok)
        rows[f"embedded p={p:g}"] = action_following_row(torch.cat(est), torch.cat(cmd), torch.cat(faithful))
    return rows


def _split_items(args: argparse.Namespace, frames: int) -> tuple[object, list[Scene], Tensor]:
    """The DataModule of the CLI's data options and its ``closed_loop`` scenes and start frames of ``args.split``."""
    from datamodules import DrivingDataModule

    dm = DrivingDataModule(source=args.source, root=args.root, task="closed_loop", rollout_frames=frames,
                           image_height=args.image_height, image_width=args.image_width, hfov_deg=args.hfov_deg,
                           max_scenes=args.max_scenes, num_workers=0)
    dm.setup("validate" if args.split == "val" else "test")
    dataset = dm.datasets[args.split]
    items = [dataset[i] for i in range(len(dataset))]
    return dm, [it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items])


def _action_following_main(args: argparse.Namespace) -> None:
    from roxdrive.avfe import AVFE

    dm, scenes, starts = _split_items(args, args.frames)
    avfe = AVFE.from_checkpoint(args.avfe)
    rows = action_following(avfe, scenes, starts, dm.camera_config(), args.unfaithful_prob, args.frames,
                            args.chunk_frames, args.batch_size, args.seed, args.group_size)
    print(f"World-model action following ({len(scenes)} test scenes, {args.frames} frames, AVFE {args.avfe})")
    print(format_table(rows, "video"))
    if args.out:
        for path in write_table(rows, args.out, "action_following", "video"):
            print(f"wrote {path}")


def _closed_loop_main(args: argparse.Namespace) -> None:
    steps, chunk = PRESETS[args.preset]
    dm, scenes, starts = _split_items(args, steps * chunk)
    scenes, starts = episode_starts(scenes, starts, args.episodes_per_scene, args.episode_stride, steps * chunk)
    scorer = ScorerConfig.inhouse() if args.preset == "inhouse" else ScorerConfig.nuscenes()
    planners = {spec: load_eval_planner(spec, max(36, chunk)) for spec in args.planner}
    context = (dm.history_frames - 1) * dm.history_stride + 1

    def make_world_model() -> EmbeddedWorldModel:
        return EmbeddedWorldModel(dm.camera_config(), chunk_frames=chunk, unfaithful_prob=args.unfaithful_prob,
                                  frame_rate=dm.frame_rate, context_frames=context, seed=args.seed)

    rows = compare_planners(planners, make_world_model, scenes, starts, steps, scorer, args.batch_size,
                            dm.history_frames, dm.history_stride)
    print(f"Closed-loop evaluation ({len(scenes)} episodes of the {args.split} split, preset {args.preset}: {steps} "
          f"steps x {chunk} frames, argmax, embedded world model unfaithful_prob {args.unfaithful_prob:g}; "
          f"fewer/more_failures and sign_test_p pair each planner with {args.planner[0]})")
    print(format_table(rows, "planner"))
    if args.out:
        for path in write_table(rows, args.out, "closed_loop", "planner"):
            print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m roxdrive.evaluation {action-following, closed-loop} [options]`` (paper Tables 2 and 3-4)."""
    parser = argparse.ArgumentParser(prog="python -m roxdrive.evaluation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=f"show the traceback of an error (or {DEBUG_ENV}=1)")
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--source", default="synthetic", help="DataModule source (synthetic | scenes | nuscenes)")
    data.add_argument("--root", default="data/synthetic", help="dataset folder")
    data.add_argument("--image-height", type=int, default=64)
    data.add_argument("--image-width", type=int, default=128)
    data.add_argument("--hfov-deg", type=float, default=100.0)
    data.add_argument("--split", choices=("val", "test"), default="test", help="the scenes' split")
    data.add_argument("--max-scenes", type=int, default=None, help="use the first N scenes of the split")
    data.add_argument("--batch-size", type=int, default=8)
    data.add_argument("--seed", type=int, default=0, help="seed of the world model's error draws (and AVFE noise)")
    data.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    sub = parser.add_subparsers(dest="command", required=True)
    af = sub.add_parser("action-following", parents=[data],
                        help="AVFE read-back of world-model videos (paper Table 2)")
    af.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt", help="AVFE stage checkpoint")
    af.add_argument("--unfaithful-prob", type=float, nargs="+", default=[0.0, 0.5],
                    help="embedded world-model rows, one per unfaithfulness probability")
    af.add_argument("--frames", type=int, default=48, help="commanded frames per video (the AVFE window - 1)")
    af.add_argument("--chunk-frames", type=int, default=12, help="world-model frames per step")
    af.add_argument("--group-size", type=int, default=4, help="world-model sessions (videos) per scene")
    cl = sub.add_parser("closed-loop", parents=[data],
                        help="closed-loop table of several planners on the embedded world model (Tables 3-4)")
    cl.add_argument("--planner", nargs="+", default=["runs/pretrain/checkpoints/last.ckpt", CONSTANT_VELOCITY],
                    help=f"pretrain / grpo checkpoints or {CONSTANT_VELOCITY}, one table row each")
    cl.add_argument("--preset", choices=sorted(PRESETS), default="embedded", help="steps x frames per step")
    cl.add_argument("--unfaithful-prob", type=float, default=0.0, help="the embedded world model's error rate")
    cl.add_argument("--episodes-per-scene", type=int, default=1, help="episodes per scene (the GRPO validation: 16)")
    cl.add_argument("--episode-stride", type=int, default=12, help="frames between a scene's episode starts")
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    with readable_errors(debug, argparse_options(args)):
        (_action_following_main if args.command == "action-following" else _closed_loop_main)(args)


if __name__ == "__main__":
    main()
