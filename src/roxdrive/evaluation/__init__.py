"""Closed-loop evaluation: the metrics of paper Sec. 5 (Tables 3-4) over rollouts of ``roxdrive.rollout``.

* ``ClosedLoopEvaluator`` + ``ClosedLoopMetrics`` give the closed-loop table: object collisions, lane
  violations, progress, comfort, clearance (or centering) and the Driving Score
  DS = 1_safe (5 q_prog + 3 q_comf + q_obj + q_lane) / 10.
* ``compare_planners`` gives the table of several planners on the same episodes and world model, each paired
  with the first: the episodes and the scenes it turns from failed to safe and back, the exact sign tests of those
  flips and scene-bootstrap intervals of the failure-rate and DS differences (``roxdrive.metrics.paired``), so a
  before/after table says whether a change is beyond the noise. Its two halves,
  ``closed_loop_outcomes`` (one planner's row and per-episode failures) and ``paired_flips`` (two planners'
  outcomes paired), let a sweep evaluate each policy once and pair them later (``benchmarks/ablations.py``).

* ``config_episodes``: the closed-loop episodes a ``train.py test`` config evaluates; ``HeldOutSet`` those of
  one held-out set with a store of each planner's outcomes on them.

Tables and pictures are ``roxdrive.tables``, the action-following study (Table 2) ``roxdrive.action_following``, and
the command line ``python -m roxdrive.evaluation {action-following, closed-loop, headroom}`` is this package's
``__main__``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
import torch
from torch import Tensor, nn
from torchmetrics import Metric

from roxdrive.batches import build_datamodule
from roxdrive.checkpoints import load_planner, weights_hash
from roxdrive.metrics.paired import BOOTSTRAP_RESAMPLES, paired_statistics
from roxdrive.planner import ConstantVelocityPlanner
from roxdrive.rollout import RolloutRecord, rollout
from roxdrive.scenes import Scene
from roxdrive.scoring import ScorerConfig, contacted_agents, driving_score, is_at_fault_collision
from roxdrive.world_model import WorldModel, embedded_world_model

#: (decision steps L, frames per step) of the paper's and the embedded closed-loop benchmarks.
PRESETS = {"nuscenes": (2, 24), "inhouse": (10, 8), "embedded": (4, 12)}
#: the planner name that selects the constant-velocity baseline instead of a checkpoint.
CONSTANT_VELOCITY = "constant_velocity"


# ------------------------------------------------------------------------------------------- metrics
def episode_summary(record: RolloutRecord) -> dict[str, Tensor]:
    """Per-episode (scene x session) aggregates ``[B, G]`` of a rollout, as the closed-loop table counts them.

    An episode is one session; it counts (``is_counted``) when its world-model session did not fail and it
    drove at least one step. Over the steps it drove (up to and including a terminal step):
    progress, comfort, q_obj, q_lane = the mean of the step terms; clearance = mean of (q_obj + q_lane) / 2;
    centering = mean of q_ctr over the steps where it is defined (NaN if none);
    is_safe = no terminal step; obj_collision / lane_violation = its terminal step had an object / boundary
    contact (a step with both counts in both); driving_score = ``scoring.driving_score`` of those means and
    is_safe, i.e. DS = 1_safe (5 progress + 3 comfort + q_obj + q_lane) / 10 (paper Sec. 5).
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


def at_fault_collisions(record: RolloutRecord, scenes: list[Scene], config: ScorerConfig | None = None) -> Tensor:
    """``[B, G]`` bool: the episode's terminal step had an agent contact the ego is at fault for (NAVSIM's PDM rule,
    ``scoring.is_at_fault_collision``): some agent touching the ego box at the first terminal point is hit while
    the ego moves (its speed over that point's last frame interval > 0.05 m/s) and is not behind the ego.
    Episodes without a terminal agent contact are False.
    """
    cfg = config if config is not None else ScorerConfig.nuscenes()
    B, G, _ = record.is_valid.shape
    out = torch.zeros(B, G, dtype=torch.bool)
    terminal = record.is_terminal & record.is_valid  # (B, G, L)
    for b, g in torch.nonzero((terminal & record.is_collision).any(-1)).tolist():
        scene = scenes[b]
        length, width = ((float(scene.ego_size[0]), float(scene.ego_size[1])) if cfg.ego_length is None
                         else (cfg.ego_length, cfg.ego_width))
        step = int(terminal[b, g].float().argmax())
        point = int(record.terminal_index[b, g, step])
        chunk = record.executed[b, g, step].numpy()  # (chunk, 3) global
        previous = chunk[point - 1] if point > 0 else record.start_xyyaw[b, g, step].numpy()
        speed = np.linalg.norm(chunk[point, :2] - previous[:2]) * float(scene.frame_rate)
        frame = min(int(record.start_frame[b, g, step]) + 1 + point, scene.num_frames - 1)
        agents = contacted_agents(scene, chunk[point], frame, length, width, cfg.ego_shift)
        out[b, g] = bool(is_at_fault_collision(np.broadcast_to(chunk[point], (len(agents), 3)),
                                               np.full(len(agents), speed), scene.agent_pose[agents, frame, :2]).any())
    return out


class ClosedLoopMetrics(Metric):
    """The closed-loop table (paper Sec. 5, Tables 3-4), summed over episodes and DDP ranks.

    ``compute`` returns ``closed_loop/obj_collisions`` and ``closed_loop/lane_violations`` (episode counts),
    ``closed_loop/failures`` (episodes with either: one with both counts once),
    ``closed_loop/progress``, ``closed_loop/comfort``, ``closed_loop/clearance`` or ``closed_loop/centering``
    (``quality_term``), ``closed_loop/driving_score`` (means over counted episodes, see ``episode_summary``),
    ``closed_loop/episodes`` (counted), ``closed_loop/failed_sessions`` and ``closed_loop/steps`` (mean steps
    driven), and with ``update``'s ``is_at_fault_collision``: ``closed_loop/at_fault_collisions`` and
    ``closed_loop/at_fault_failures`` (a boundary contact or an at-fault collision; ``at_fault_collisions``).
    With G = 1 an episode is a scene.
    """

    full_state_update = False
    SUMS = ("obj_collision", "lane_violation", "failure", "progress", "comfort", "quality", "driving_score", "steps",
            "at_fault_collision", "at_fault_failure")

    def __init__(self, quality_term: Literal["clearance", "centering"] = "clearance"):
        super().__init__()
        if quality_term not in ("clearance", "centering"):
            raise ValueError(f"quality_term={quality_term!r}: choose 'clearance' or 'centering'")
        self.quality_term = quality_term
        for name in (*self.SUMS, "episodes", "quality_count", "failed"):
            self.add_state(name, default=torch.tensor(0.0, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, record: RolloutRecord, is_at_fault_collision: Tensor | None = None) -> None:
        """Add a record's episodes; ``is_at_fault_collision [B, G]`` (``at_fault_collisions``) fills the at-fault
        columns (0 without it)."""
        ep = episode_summary(record)
        counted = ep["is_counted"]
        ep["quality"] = ep[self.quality_term]
        ep["failure"] = ~ep["is_safe"]
        at_fault = is_at_fault_collision if is_at_fault_collision is not None else torch.zeros_like(counted)
        ep["at_fault_collision"] = at_fault & ep["obj_collision"]
        ep["at_fault_failure"] = ep["at_fault_collision"] | ep["lane_violation"]
        for name in self.SUMS:
            value = ep[name].to(torch.float64)
            setattr(self, name, getattr(self, name) + torch.where(counted & ~torch.isnan(value), value, 0.0).sum())
        self.quality_count += (counted & ~torch.isnan(ep["quality"].double())).sum()
        self.episodes += counted.sum()
        self.failed += record.is_session_failed.sum()

    def compute(self) -> dict[str, Tensor]:
        n = self.episodes.clamp(min=1)
        return {"closed_loop/obj_collisions": self.obj_collision, "closed_loop/lane_violations": self.lane_violation,
                "closed_loop/failures": self.failure, "closed_loop/at_fault_collisions": self.at_fault_collision,
                "closed_loop/at_fault_failures": self.at_fault_failure,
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

    def measure(self, planner: nn.Module, scenes: list[Scene], start_frames: Tensor) -> tuple[RolloutRecord, Tensor]:
        """Roll out ``planner`` on the scenes: the record and its ``at_fault_collisions [B, G]``, for any
        ``ClosedLoopMetrics.update`` (``metrics`` is not touched)."""
        record = rollout(planner, self.world_model, scenes, start_frames, self.group_size, self.steps,
                         self.scorer_config, self.select, self.temperature, self.generator, self.history_frames,
                         self.history_stride)
        return record, at_fault_collisions(record, scenes, self.scorer_config)

    def __call__(self, planner: nn.Module, scenes: list[Scene], start_frames: Tensor) -> RolloutRecord:
        """Roll out ``planner`` on the scenes, update ``metrics`` and return the record."""
        record, is_at_fault = self.measure(planner, scenes, start_frames)
        self.metrics.update(record, is_at_fault)
        return record


def load_eval_planner(spec: str, horizon: int = 36) -> nn.Module:
    """The planner a closed-loop evaluation runs: ``constant_velocity`` (``ConstantVelocityPlanner`` with
    ``horizon`` points, the baseline) or the path of a ``pretrain`` or ``grpo`` stage checkpoint (rebuilt with
    ``roxdrive.checkpoints.load_planner``; any other stage's checkpoint is a ``CheckpointError`` naming
    the command that writes the right one)."""

    if spec == CONSTANT_VELOCITY:
        return ConstantVelocityPlanner(horizon=horizon)
    return load_planner(spec)


def episode_starts(scenes: list[Scene], start_frames: Tensor, per_scene: int, stride: int,
                   span: int) -> tuple[list[Scene], Tensor]:
    """Closed-loop episodes (Sec. 5): ``per_scene`` per scene, ``stride`` frames apart from its start
    frame, those whose ``span`` frames fit in the scene; returns the episodes' scenes and start frames ``[E]``."""
    episodes = [(scene, start + k * stride) for scene, start in zip(scenes, torch.as_tensor(start_frames).tolist(),
                                                                    strict=True)
                for k in range(per_scene) if start + k * stride + span <= scene.num_frames - 1]
    return [scene for scene, _ in episodes], torch.tensor([start for _, start in episodes], dtype=torch.long)


class PlannerOutcomes(NamedTuple):
    """One planner's closed-loop table row and its per-episode outcomes ``[E]`` (``closed_loop_outcomes``)."""

    metrics: dict[str, float]
    is_counted: Tensor  #: bool: the episode ran and was scored
    is_failed: Tensor  #: bool: the episode ended unsafe (a collision or a lane violation)
    scene: tuple[str, ...]  #: the episode's scene id: the unit of the scene-level statistics
    driving_score: Tensor | None = None  #: float: the episode's DS (``episode_summary``); None in old records

    def to_record(self) -> dict:
        """JSON-ready outcomes: the metrics row, the per-episode flags as strings of 0 / 1, the scene ids and DS."""
        record = {"metrics": self.metrics, "is_counted": "".join("1" if v else "0" for v in self.is_counted.tolist()),
                  "is_failed": "".join("1" if v else "0" for v in self.is_failed.tolist()), "scene": list(self.scene)}
        if self.driving_score is not None:
            record["driving_score"] = [None if math.isnan(v) else round(v, 6) for v in self.driving_score.tolist()]
        return record

    @classmethod
    def from_record(cls, record: dict) -> PlannerOutcomes:
        """The inverse of ``to_record`` (DS to 6 decimals; a record without per-episode DS gives None)."""

        def bits(text: str) -> Tensor:
            return torch.tensor([c == "1" for c in text], dtype=torch.bool)

        ds = record.get("driving_score")
        return cls(record["metrics"], bits(record["is_counted"]), bits(record["is_failed"]), tuple(record["scene"]),
                   None if ds is None else torch.tensor([math.nan if v is None else v for v in ds]))


def closed_loop_outcomes(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
                         steps: int, scorer_config: ScorerConfig | None = None, batch_size: int = 8,
                         history_frames: int = 3, history_stride: int = 4) -> PlannerOutcomes:
    """Drive ``planner`` greedily on the episodes (Sec. 5): its metrics row and which episodes failed."""
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    evaluator = ClosedLoopEvaluator(world_model, steps, scorer_config, history_frames=history_frames,
                                    history_stride=history_stride)
    planner.eval()
    counted, failed, ds = [], [], []
    for lo in range(0, len(scenes), batch_size):
        episode = episode_summary(evaluator(planner, scenes[lo:lo + batch_size], start_frames[lo:lo + batch_size]))
        counted.append(episode["is_counted"].flatten())
        failed.append(~episode["is_safe"].flatten())
        ds.append(episode["driving_score"].flatten())
    return PlannerOutcomes({k: float(v) for k, v in evaluator.metrics.compute().items()}, torch.cat(counted),
                           torch.cat(failed), tuple(scene.scene_id for scene in scenes), torch.cat(ds))


def paired_flips(reference: PlannerOutcomes, other: PlannerOutcomes, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = 0) -> dict[str, float]:
    """``other`` paired with ``reference`` over the episodes both drove (``metrics.paired.paired_statistics``):
    ``closed_loop/fewer_failures`` (the reference failed, ``other`` is safe), ``closed_loop/more_failures`` (the
    reverse) and ``closed_loop/sign_test_p``; the same per scene (``closed_loop/scenes_fewer_failures``, ...,
    ``closed_loop/scene_sign_test_p``); the scene-bootstrap intervals of the failure-rate and DS differences."""
    if reference.is_counted.shape != other.is_counted.shape or reference.scene != other.scene:
        raise ValueError(f"paired outcomes need the same episodes: {reference.is_counted.numel()} and "
                         f"{other.is_counted.numel()} episodes (or other scenes)")
    with_ds = reference.driving_score is not None and other.driving_score is not None
    stats = paired_statistics(np.asarray(reference.scene), (reference.is_counted & other.is_counted).numpy(),
                              reference.is_failed.numpy(), other.is_failed.numpy(),
                              reference.driving_score.numpy() if with_ds else None,
                              other.driving_score.numpy() if with_ds else None, resamples, seed)
    return stats.as_metrics()


def compare_planners(planners: dict[str, nn.Module], make_world_model, scenes: list[Scene], start_frames: Tensor,
                     steps: int, scorer_config: ScorerConfig | None = None, batch_size: int = 8,
                     history_frames: int = 3, history_stride: int = 4) -> dict[str, dict[str, float]]:
    """The closed-loop table (one row per planner) on the same episodes, each planner against a fresh world model
    from ``make_world_model()`` (same seed: the same sessions are unfaithful for every planner).

    Every planner after the first is paired with it over the episodes both drove (``paired_flips``).
    """
    outcomes = {name: closed_loop_outcomes(planner, make_world_model(), scenes, start_frames, steps, scorer_config,
                                           batch_size, history_frames, history_stride)
                for name, planner in planners.items()}
    reference = next(iter(outcomes.values()))
    return {name: out.metrics | (paired_flips(reference, out) if i else {})
            for i, (name, out) in enumerate(outcomes.items())}


def config_episodes(path: str | Path) -> tuple[object, list[Scene], Tensor, int, int]:
    """The closed-loop episodes that a ``train.py test`` config evaluates (``configs/eval.yaml``: the held-out
    benchmark, docs/grpo.md): its ``data`` block's test scenes cut by its model's ``episodes_per_scene`` and
    ``episode_stride`` for its ``preset``. Returns the DataModule, the episodes' scenes and start frames, L and
    the frames per step."""
    import yaml

    if not Path(path).is_file():
        raise ValueError(f"{path}: no such test config (the held-out sets are configs/eval.yaml and "
                         "configs/eval_test.yaml)")
    config = yaml.safe_load(open(path))
    model, data = config["model"]["init_args"], config["data"]
    steps, chunk = PRESETS[model.get("preset", "embedded")]
    dm = build_datamodule(data["class_path"], **data.get("init_args", {}))
    dm.setup("test")
    dataset = dm.datasets["test"]
    items = [dataset[i] for i in range(len(dataset))]
    scenes, starts = episode_starts([it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items]),
                                    model.get("episodes_per_scene", 1), model.get("episode_stride", 12), steps * chunk)
    return dm, scenes, starts, steps, chunk


class HeldOutSet:
    """The episodes of one eval config (``config_episodes``: the development or the test set of the benchmark
    protocol) and a store of each planner's greedy outcomes on them against the faithful embedded world model,
    ``<results>/<config stem>/<weights hash>.json``: a planner whose weights were evaluated on the same episodes is
    read back."""

    def __init__(self, eval_config: Path, results: Path):
        self.name = eval_config.stem
        self.dm, self.scenes, self.starts, self.steps, self.chunk = config_episodes(eval_config)
        self.folder = results / self.name
        self.folder.mkdir(parents=True, exist_ok=True)

    def outcomes(self, checkpoint: str | Path) -> tuple[str, PlannerOutcomes]:
        """The weights hash of the planner ``checkpoint`` names (a checkpoint or ``constant_velocity``) and its
        outcomes (stored, or driven now and stored)."""
        planner = load_eval_planner(str(checkpoint), max(36, self.chunk))
        key = weights_hash(planner)
        stored = self.folder / f"{key}.json"
        if stored.exists():
            out = PlannerOutcomes.from_record(json.loads(stored.read_text()))
            if out.scene == tuple(scene.scene_id for scene in self.scenes):  # the same episodes: read back
                return key, out
        out = closed_loop_outcomes(planner, embedded_world_model(self.dm, self.chunk), self.scenes, self.starts,
                                   self.steps, ScorerConfig.nuscenes(), history_frames=self.dm.history_frames,
                                   history_stride=self.dm.history_stride)
        stored.write_text(json.dumps(out.to_record() | {"checkpoint": str(checkpoint)}))
        return key, out

    def describe(self) -> str:
        """The episodes, scenes, folder and generator seed, in words."""
        return (f"{len(self.scenes)} greedy episodes on {len(set(s.scene_id for s in self.scenes))} scenes "
                f"({self.dm.root}, generator seed {self.dm.synthetic_seed}, {self.steps} x {self.chunk} frames, "
                "faithful embedded world model)")
