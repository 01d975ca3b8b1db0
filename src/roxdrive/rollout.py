"""The rollout engine: a planner driven against a world model, for the group modes of the GRPO stage and for
the closed-loop evaluator (paper Algorithm 1, lines 5-12; Sec. 4.3).

* ``rollout``: G sessions per scene, each step's candidate chosen by ``select_candidates`` (``argmax`` for
  evaluation, ``sample`` from softmax(z / temperature) for the in-house GRPO group).
* ``tree_rollout``: the nuScenes group: at every decision step each live session enumerates ``branches``
  distinct candidates (``enumerate_candidates``: Gumbel top-k, i.e. drawn without replacement from
  softmax(z / temperature)) and each non-terminal branch is expanded again, giving ``branches ** steps``
  leaves (6 x 6 = 36). Branching forks world-model sessions (``fork_sessions``), so the world model's session
  state must live in ``Sessions`` (true of every ``SessionWorldModel``).
* ``first_decision_rollout``: G distinct first decisions (tree mode's first stage), then the greedy policy (ours).
* ``induced_state_rollout``: the greedy policy drives k steps, the session forks G ways there, G distinct
  decisions at that policy-induced state, then the greedy policy (ours).
* The group modes (``GroupMode``: ``SampledGroups``, ``TreeGroups``, ``FirstDecisionGroups``,
  ``InducedStateGroups``, by name in
  ``GROUP_MODES``) wrap them for the GRPO update: each returns a ``Group``, the ``RolloutRecord``, the duplicate
  leaves ``is_absent``, the id of the state each step was decided in and the steps the losses train.

Each step: observation of every live session -> planner -> choose k -> the world model executes the first
``chunk_frames`` points -> the executed chunk is scored against the logged scene (``SceneScorer``, Eq. 8)
-> a session stops at its first terminal event, at the horizon, or when its world-model session fails. Nothing
here takes gradients; the planner's mode (train / eval) is the caller's.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from functools import partial
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from roxdrive.batches import Observation
from roxdrive.geometry import global_to_ego_xyyaw
from roxdrive.scenes import Scene
from roxdrive.scoring import REWARD_TERMS, SceneScorer, ScorerConfig
from roxdrive.timing import Timer, section
from roxdrive.world_model import FAITHFUL, Sessions, WorldModel, observation, observes_generated

#: choose(logits [S, K]) -> (index [S], log-probability [S]) of the candidate each session executes
Chooser = Callable[[Tensor], tuple[Tensor, Tensor]]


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
    terms              {name: [B, G, L]} one per ``scoring.REWARD_TERMS`` entry (float64, bool for the flags),
                       read as attributes: ``record.reward``, ``record.q_prog``, ``record.is_terminal`` ...
    terminal_index     [B, G, L] long, first terminal point of the chunk (-1 for none)
    is_valid           [B, G, L] bool, the step was driven and scored
    obs_frames         [B, G, L, T_h, C, 3, H, W] float32 the planner's observation at each step, with
    obs_speed, obs_acceleration [B, G, L] float32 and obs_command [B, G, L] long (see ``observations``)
    video              [B, G, 1 + L chunk, 3, H, W] float32 front frames: the start frame, then every generated
                       frame (zeros after a session stopped); video_valid [B, G, 1 + L chunk] bool
    is_session_failed  [B, G] bool, failure_reason list[list[str | None]] (B x G)
    consumed_generated [B, G] bool, a generated frame was fed to the policy
    is_faithful        [B, G] bool ground truth of the world model's own error draw (all True when the
                       model reports none); error_kind [B, G] long, the drawn error's index into the world model's
                       ``error_kinds`` (``world_model.FAITHFUL`` = -1 for a faithful session or none reported)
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
    terms: dict[str, Tensor]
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
    error_kind: Tensor

    def __getattr__(self, name: str) -> Tensor:
        terms = self.__dict__.get("terms")
        if terms is not None and name in terms:
            return terms[name]
        raise AttributeError(f"RolloutRecord has no field or reward term {name!r}")

    @property
    def steps(self) -> int:
        return self.index.shape[2]

    def step_tensors(self) -> dict[str, Tensor]:
        """Every per-step tensor ``[B, G, L, ...]`` by name, the reward terms included (what a record of more
        steps or leaves is assembled from)."""
        shape = self.index.shape
        steps = {f.name: getattr(self, f.name) for f in fields(self) if isinstance(getattr(self, f.name), Tensor)
                 and getattr(self, f.name).dim() >= 3 and getattr(self, f.name).shape[:3] == shape}
        return steps | self.terms

    @property
    def is_failed(self) -> Tensor:
        """``[B, G]`` bool, the session ended in a terminal event (collision or lane violation) on a driven step."""
        return (self.is_terminal & self.is_valid).any(-1)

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


def step_fields(steps: dict[str, Tensor]) -> dict[str, Any]:
    """``RolloutRecord`` keyword arguments from a flat dict of step tensors: the reward terms go to ``terms``."""
    return {k: v for k, v in steps.items() if k not in REWARD_TERMS} | {
        "terms": {name: steps[name] for name in REWARD_TERMS}}


def device_of(module: nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (CPU for a module without any)."""
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


def observation_rows(obs: Observation, rows: Tensor) -> Observation:
    """The observations of ``rows [N]`` (long indices) of ``obs``."""
    index = rows.to(obs.frames.device)
    return Observation(frames=obs.frames[index], speed=obs.speed[index], acceleration=obs.acceleration[index],
                       command=obs.command[index], scene_id=[obs.scene_id[i] for i in rows.tolist()])


# ------------------------------------------------------------------------------------ candidate choice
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


def enumerate_candidates(logits: Tensor, branches: int, temperature: float,
                         generator: torch.Generator | None = None) -> tuple[Tensor, Tensor]:
    """Tree mode: rows come in blocks of ``branches`` copies of one state; row j of a block gets the j-th of
    ``branches`` distinct candidates drawn without replacement from softmax(logits / temperature) of that state
    (Gumbel top-k). Returns the index ``[S]`` and its log-probability ``[S]`` under softmax(logits / temperature)
    (what the GRPO loss recomputes with gradients)."""
    scaled = logits.detach().float().cpu() / temperature  # (S, K)
    parents = scaled[::branches]  # (P, K) the first row of each block
    gumbel = -torch.log(-torch.log(torch.rand(parents.shape, generator=generator).clamp_min(1e-20)))
    k = (parents + gumbel).topk(branches, dim=-1).indices.flatten()  # (S,) row p*b+j -> j-th draw
    return k, F.log_softmax(scaled, dim=-1).gather(1, k[:, None]).squeeze(1)


class EnumeratingPlanner(nn.Module):
    """Tree mode: rows come in blocks of ``branches`` copies of one state; the planner runs once per block and
    its output is repeated over the block's rows (``enumerate_candidates`` then gives each row its branch)."""

    def __init__(self, planner: nn.Module, branches: int):
        super().__init__()
        self.planner, self.branches = planner, branches

    def forward(self, obs: Observation) -> Any:
        parents = torch.arange(0, len(obs.speed), self.branches)  # (P,) the first row of each block
        out = self.planner(observation_rows(obs, parents))
        return replace(out, trajectories=out.trajectories.repeat_interleave(self.branches, dim=0),  # (S, K, n, 3)
                       logits=out.logits.repeat_interleave(self.branches, dim=0))  # (S, K)


# ------------------------------------------------------------------------------------------ sessions
def fork_sessions(sessions: Sessions, repeats: int) -> Sessions:
    """Each session copied ``repeats`` times, copies adjacent (session s -> rows s * repeats ... ), so a scene's
    ``group_size`` becomes ``group_size * repeats``; every per-session tensor, list and state entry is copied."""
    S = len(sessions)

    def rep(value: Any) -> Any:
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == S:
            return value.repeat_interleave(repeats, dim=0)
        if isinstance(value, list) and len(value) == S and value is not sessions.scenes:
            return [v for v in value for _ in range(repeats)]
        return value

    changes = {f.name: rep(getattr(sessions, f.name)) for f in fields(sessions)
               if f.name not in ("scenes", "group_size", "state")}
    return replace(sessions, **changes, group_size=sessions.group_size * repeats,
                   state={k: rep(v) for k, v in sessions.state.items()})


def _check_horizon(scenes: list[Scene], start_frames: Tensor, steps: int, chunk: int) -> None:
    if steps < 1:
        raise ValueError(f"steps={steps}: must be >= 1")
    short = [f"{s.scene_id} (start {int(t)}, {s.num_frames} frames)" for s, t in zip(scenes, start_frames, strict=True)
             if int(t) + steps * chunk > s.num_frames - 1]
    if short:
        raise ValueError(f"a rollout of {steps} x {chunk} frames runs past the end of scenes {', '.join(short)}; "
                         "start earlier (DataModule rollout_frames >= steps * chunk_frames) or take fewer steps")


# ------------------------------------------------------------------------------------------- engine
def scene_scorers(scenes: list[Scene], scorer_config: ScorerConfig, timer: Timer | None = None) -> list[SceneScorer]:
    """The ``SceneScorer`` of each scene (its agent boxes and grids; timed as ``scoring``), built once per rollout
    and per distinct scene (windows of one scene share it: scoring reads only the scene) and shared by every
    ``drive`` call of it."""
    with section(timer, "scoring"):
        built: dict[int, SceneScorer] = {}
        for scene in scenes:
            if id(scene) not in built:
                built[id(scene)] = SceneScorer(scene, scorer_config)
        return [built[id(scene)] for scene in scenes]


def drive(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], sessions: Sessions, steps: int,
          scorers: list[SceneScorer], choose: Chooser, history_frames: int, history_stride: int,
          timer: Timer | None = None) -> tuple[RolloutRecord, Sessions]:
    """Drive open ``sessions`` (B scenes x G) for ``steps`` decision steps, scoring with ``scorers``
    (``scene_scorers``); the record and the final sessions (terminal sessions deactivated). ``timer`` sections:
    ``rollout_policy`` (planner and choice), ``world_model``, ``scoring`` (``SceneScorer.score``)."""
    chunk, B, G, L = world_model.chunk_frames, len(scenes), sessions.group_size, steps
    S, device = len(sessions), device_of(planner)
    rec: dict[str, list[Tensor]] = {name: [] for name in ("index", "log_prob", "logits", "executed", "executed_ego",
                                                         "start_xyyaw", "start_frame", "is_valid", "obs_frames",
                                                         "obs_speed", "obs_acceleration", "obs_command",
                                                         "terminal_index", *REWARD_TERMS)}
    for _ in range(L):
        live = sessions.is_live
        obs = observation(sessions, history_frames, history_stride)
        sessions.consumed_generated = sessions.consumed_generated | (live & observes_generated(
            sessions, history_frames, history_stride))
        with torch.no_grad(), section(timer, "rollout_policy"):
            out = planner(replace(obs).to(device))
            if out.trajectories.shape[2] < chunk:
                raise ValueError(f"the planner's trajectories have {out.trajectories.shape[2]} points, fewer than "
                                 f"the world model's chunk_frames={chunk}")
            k, log_p = choose(out.logits)
        action = out.trajectories.detach().cpu().double()[torch.arange(S), k]  # (S, n, 3) ego frame
        before = sessions
        with section(timer, "world_model"):
            result = world_model.step(sessions, action)
        sessions, valid = result.sessions, result.is_valid
        terms = {name: torch.zeros(S, dtype=torch.bool) if term.is_flag else
                 torch.full((S,), math.nan, dtype=torch.float64) for name, term in REWARD_TERMS.items()}
        terminal_index = torch.full((S,), -1, dtype=torch.long)
        speed0 = before.scorer_speed()
        for b in torch.unique(before.scene_index[valid]).tolist():
            idx = torch.nonzero(valid & (before.scene_index == b)).flatten()
            with section(timer, "scoring"):
                scored = scorers[b].score(result.executed[idx].numpy(), before.frame[idx].numpy(),
                                          before.ego_xyyaw[idx].numpy(), speed0[idx].numpy())
            for name in REWARD_TERMS:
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
        for name in REWARD_TERMS:
            rec[name].append(terms[name])
    grid = {name: torch.stack(values, dim=1).reshape(B, G, L, *values[0].shape[1:]) for name, values in rec.items()}
    video = sessions.front_video.reshape(B, G, *sessions.front_video.shape[1:])  # (B, G, 1 + L chunk, 3, H, W)
    video_valid = torch.cat([torch.ones(B, G, 1, dtype=torch.bool), grid["is_valid"].repeat_interleave(chunk, -1)], -1)
    faithful = sessions.state.get("is_faithful", torch.ones(S, dtype=torch.bool))
    kind = sessions.state.get("error_kind", torch.full((S,), FAITHFUL, dtype=torch.long))
    record = RolloutRecord(
        scene_id=[s.scene_id for s in scenes], group_size=G, chunk_frames=chunk, **step_fields(grid), video=video,
        video_valid=video_valid, is_session_failed=sessions.is_session_failed.reshape(B, G),
        failure_reason=[sessions.failure_reason[b * G:(b + 1) * G] for b in range(B)],
        consumed_generated=sessions.consumed_generated.reshape(B, G), is_faithful=faithful.reshape(B, G),
        error_kind=kind.reshape(B, G))
    return record, sessions


def rollout(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
            group_size: int, steps: int, scorer_config: ScorerConfig | None = None,
            select: Literal["argmax", "sample"] = "argmax", temperature: float = 1.0,
            generator: torch.Generator | None = None, history_frames: int = 3,
            history_stride: int = 4, timer: Timer | None = None) -> RolloutRecord:
    """Closed-loop rollout of ``planner`` in ``world_model`` (paper Algorithm 1, lines 5-12), without gradients.

    Args:
        planner: maps an ``Observation`` to a ``PlannerOutput`` (trajectories [S, K, n >= chunk, 3], logits).
        world_model: any ``WorldModel``.
        scenes, start_frames: B scenes and their rollout start frames ``[B]``.
        group_size: G sessions per scene from the same initial state.
        steps: L decision steps; the scenes must hold ``steps * chunk_frames`` frames after each start.
        scorer_config: the scorer preset (default ``ScorerConfig.nuscenes()``).
        select, temperature, generator: see ``select_candidates``.
        history_frames, history_stride: the planner's observation window (as in the DataModule).
        timer: optional; times ``world_model`` (reset and steps), ``rollout_policy`` and ``scoring``.
    """
    cfg = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
    start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
    _check_horizon(scenes, start_frames, steps, world_model.chunk_frames)
    with section(timer, "world_model"):
        sessions = world_model.reset(scenes, start_frames, group_size)
    choose = partial(select_candidates, select=select, temperature=temperature, generator=generator)
    record, _ = drive(planner, world_model, scenes, sessions, steps, scene_scorers(scenes, cfg, timer), choose,
                      history_frames, history_stride, timer)
    return record


def tree_rollout(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
                 branches: int, steps: int, scorer_config: ScorerConfig, temperature: float,
                 generator: torch.Generator | None, history_frames: int, history_stride: int,
                 timer: Timer | None = None) -> tuple[RolloutRecord, Tensor, Tensor]:
    """Tree-mode rollout: ``steps`` stages of one decision step, each expanding every session ``branches``
    ways (see the module docstring), built from ``drive`` stage by stage.

    Returns ``(record, is_absent [B, b^L], state_of [B, b^L, L])``: the record over the b^L leaves (leaf g's
    stage-l step is its stage-l ancestor's), the duplicate leaves of branches that ended early, and an id of
    the state each step was decided in (siblings share it; the policy is re-run once per state).
    """
    B, b, Lh = len(scenes), branches, steps
    start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
    _check_horizon(scenes, start_frames, steps, world_model.chunk_frames)
    stages: list[RolloutRecord] = []
    enum = EnumeratingPlanner(planner, b)
    choose = partial(enumerate_candidates, branches=b, temperature=temperature, generator=generator)
    with section(timer, "world_model"):
        sessions = world_model.reset(scenes, start_frames, b)
    scorers = scene_scorers(scenes, scorer_config, timer)
    for stage in range(Lh):
        if stage:
            sessions = fork_sessions(sessions, b)  # every branch of the last stage, ``b`` ways again
        record, sessions = drive(enum, world_model, scenes, sessions, 1, scorers, choose, history_frames,
                                 history_stride, timer)
        stages.append(record)
    G = b**Lh
    leaf = torch.arange(G)
    per_stage = [rec.step_tensors() for rec in stages]
    grids = {name: torch.cat([steps[name][:, leaf // b ** (Lh - 1 - stage)] for stage, steps in enumerate(per_stage)],
                             dim=2) for name in per_stage[0]}  # (B, G, L, ...)
    final = stages[-1]
    chunk = final.chunk_frames
    video_valid = torch.cat([torch.ones(B, G, 1, dtype=torch.bool), grids["is_valid"].repeat_interleave(chunk, -1)], -1)
    record = RolloutRecord(scene_id=final.scene_id, group_size=G, chunk_frames=chunk, **step_fields(grids),
                           video=final.video, video_valid=video_valid, is_session_failed=final.is_session_failed,
                           failure_reason=final.failure_reason, consumed_generated=final.consumed_generated,
                           is_faithful=final.is_faithful, error_kind=final.error_kind)
    child = torch.stack([(leaf // b ** (Lh - 1 - stage)) % b for stage in range(Lh)], -1)  # (G, L) branch per stage
    is_absent = (~record.is_valid & (child != 0)).any(-1)  # (B, G) a copy of a branch that had already ended
    node = torch.stack([leaf // b ** (Lh - stage) for stage in range(Lh)], -1)  # (G, L) the deciding state's node
    state_of = (torch.arange(B)[:, None, None] * Lh + torch.arange(Lh)) * G + node  # (B, G, L)
    return record, is_absent, state_of


def first_decision_rollout(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
                           branches: int, steps: int, scorer_config: ScorerConfig, temperature: float,
                           generator: torch.Generator | None, history_frames: int, history_stride: int,
                           timer: Timer | None = None,
                           then: Literal["argmax", "sample"] = "argmax") -> tuple[RolloutRecord, Tensor, Tensor]:
    """First-decision groups (ours; docs/grpo.md): the G = ``branches`` sessions of a scene take ``branches``
    distinct first decisions (Gumbel top-k of softmax(z / T), tree mode's first stage), then all of them follow the
    greedy policy for the other L - 1 steps, so their returns differ only through the first decision (``then``:
    ``sample`` samples the later steps at ``temperature`` with ``generator`` instead). With ``branches`` = K every
    candidate is a first decision once: the one-step vocabulary search of ``roxdrive.headroom``.

    Returns ``(record, is_absent [B, G], state_of [B, G, L])`` as ``tree_rollout`` does: no member is absent, and
    the G siblings share their first state.
    """
    B, G, Lh = len(scenes), branches, steps
    start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
    _check_horizon(scenes, start_frames, steps, world_model.chunk_frames)
    with section(timer, "world_model"):
        sessions = world_model.reset(scenes, start_frames, G)
    record = _decide_then_follow(planner, world_model, scenes, sessions, Lh, scene_scorers(scenes, scorer_config, timer),
                                 temperature, generator, history_frames, history_stride, timer, then)
    return record, torch.zeros(B, G, dtype=torch.bool), first_shared_states(B, G, Lh)


def first_shared_states(B: int, G: int, L: int) -> Tensor:
    """``state_of [B, G, L]`` of groups whose G siblings decide their first step in one state and every later
    step in a state of their own."""
    state_of = torch.arange(B * G * L).view(B, G, L)
    state_of[:, :, 0] = state_of[:, :1, 0]
    return state_of


def _decide_then_follow(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], sessions: Sessions,
                        steps: int, scorers: list[SceneScorer], temperature: float,
                        generator: torch.Generator | None, history_frames: int, history_stride: int,
                        timer: Timer | None, then: Literal["argmax", "sample"] = "argmax") -> RolloutRecord:
    """From open ``sessions`` (B scenes x G siblings in one state): G distinct decisions (Gumbel top-k), then
    ``steps - 1`` steps of ``then``; the record of those ``steps`` steps (its video is the sessions' whole one)."""
    B, G = len(scenes), sessions.group_size
    enumerate_first = partial(enumerate_candidates, branches=G, temperature=temperature, generator=generator)
    first, sessions = drive(EnumeratingPlanner(planner, G), world_model, scenes, sessions, 1, scorers,
                            enumerate_first, history_frames, history_stride, timer)
    if steps == 1:
        return first
    later = partial(select_candidates, select=then, temperature=temperature, generator=generator)
    rest, _ = drive(planner, world_model, scenes, sessions, steps - 1, scorers, later, history_frames,
                    history_stride, timer)
    later_steps = rest.step_tensors()
    steps_of = {name: torch.cat([value, later_steps[name]], dim=2) for name, value in first.step_tensors().items()}
    video_valid = torch.cat([torch.ones(B, G, 1, dtype=torch.bool),
                             steps_of["is_valid"].repeat_interleave(rest.chunk_frames, -1)], -1)
    return replace(rest, **step_fields(steps_of), video_valid=video_valid)


def select_scenes(sessions: Sessions, rows: list[int]) -> Sessions:
    """The sessions of scenes ``rows`` (indices into ``sessions.scenes``, in that order), every per-session tensor,
    list and state entry with them; ``scene_index`` is renumbered into the selected scenes."""
    S, G = len(sessions), sessions.group_size
    index = torch.tensor([b * G + g for b in rows for g in range(G)], dtype=torch.long)

    def pick(value: Any) -> Any:
        if isinstance(value, Tensor) and value.dim() > 0 and value.shape[0] == S:
            return value[index.to(value.device)]
        if isinstance(value, list) and len(value) == S and value is not sessions.scenes:
            return [value[i] for i in index.tolist()]
        return value

    changes = {f.name: pick(getattr(sessions, f.name)) for f in fields(sessions)
               if f.name not in ("scenes", "group_size", "state", "scene_index")}
    scene_index = torch.arange(len(rows), device=sessions.scene_index.device).repeat_interleave(G)
    return replace(sessions, **changes, scenes=[sessions.scenes[b] for b in rows], scene_index=scene_index,
                   state={k: pick(v) for k, v in sessions.state.items()})


def cat_records(records: list[RolloutRecord], order: Tensor) -> RolloutRecord:
    """One record of the scenes of ``records`` (same G, L, chunk and video length), concatenated and then
    reordered: scene ``i`` of the result is scene ``order[i]`` of the concatenation."""
    first = records[0]
    order_list = order.tolist()

    def join(name: str) -> Any:
        values = [getattr(r, name) for r in records]
        if isinstance(values[0], Tensor):
            return torch.cat(values, 0)[order]
        joined = [v for value in values for v in value]
        return [joined[i] for i in order_list]

    changes = {f.name: join(f.name) for f in fields(first) if f.name not in ("group_size", "chunk_frames", "terms")}
    terms = {name: torch.cat([r.terms[name] for r in records], 0)[order] for name in first.terms}
    return replace(first, **changes, terms=terms)


def induced_state_rollout(planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
                          branches: int, steps: int, scorer_config: ScorerConfig, temperature: float,
                          generator: torch.Generator | None, history_frames: int, history_stride: int,
                          branch_steps: Sequence[int] = (0, 1, 2), failure_lead: int = 0,
                          timer: Timer | None = None) -> tuple[RolloutRecord, Tensor, Tensor, Tensor]:
    """Groups at policy-induced states (ours; Sec. 4.1's premise, VinePPO's Monte-Carlo values from intermediate
    states): the greedy policy drives each window ``steps`` steps once; the window branches at step ``k``, where
    ``k`` = (its first greedy failure step - ``failure_lead``, at least 0) when greedy fails, else a draw from
    ``branch_steps`` (``generator``), at most what the scene holds after ``k + steps`` steps. At that state (its
    observation holds generated frames for ``k`` >= 1) the session is forked ``branches`` = G ways, the G
    siblings take G distinct decisions (Gumbel top-k of softmax(z / T)) and then follow the greedy policy for
    ``steps - 1`` steps. The greedy prefix is shared by the siblings, world-model error draw included.

    Returns ``(record, is_absent [B, G], state_of [B, G, L], branch_step [B])``: the record of the ``steps`` steps
    from the branch point (its video starts at the branch frame, ``start_xyyaw[:, :, 0]`` is the branch pose), no
    member absent, the siblings sharing the branch state; ``branch_step`` is each window's ``k``.
    """
    B, G, Lh, chunk = len(scenes), branches, steps, world_model.chunk_frames
    start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
    _check_horizon(scenes, start_frames, steps, chunk)
    if not branch_steps or min(branch_steps) < 0 or max(branch_steps) >= steps or failure_lead < 0:
        raise ValueError(f"branch_steps={list(branch_steps)} must be non-empty values in [0, steps={steps}) and "
                         f"failure_lead={failure_lead} >= 0")
    scorers = scene_scorers(scenes, scorer_config, timer)
    with section(timer, "world_model"):
        sessions = world_model.reset(scenes, start_frames, 1)
    greedy = partial(select_candidates, select="argmax")
    snapshots = [sessions]  # snapshots[t]: the sessions after t greedy steps
    failed_at = torch.full((B,), -1, dtype=torch.long)  # (B,) the first greedy step that failed, -1 for none
    for t in range(Lh):  # the last step only tells whether greedy fails at step L - 1
        step, sessions = drive(planner, world_model, scenes, sessions, 1, scorers, greedy, history_frames,
                               history_stride, timer)
        failed_at[(failed_at < 0) & step.is_failed[:, 0]] = t
        if t < Lh - 1:
            snapshots.append(sessions)
    choices = torch.as_tensor(list(branch_steps), dtype=torch.long)
    drawn = choices[torch.randint(len(choices), (B,), generator=generator)]
    branch = torch.where(failed_at >= 0, (failed_at - failure_lead).clamp(min=0), drawn)
    room = torch.tensor([(s.num_frames - 1 - int(t)) // chunk - Lh for s, t in zip(scenes, start_frames, strict=True)])
    branch = torch.minimum(branch, room)
    records, rows_of = [], []
    for k in torch.unique(branch).tolist():
        rows = torch.nonzero(branch == k).flatten().tolist()
        fork = fork_sessions(select_scenes(snapshots[k], rows), G)
        sub = _decide_then_follow(planner, world_model, [scenes[b] for b in rows], fork, Lh,
                                  [scorers[b] for b in rows], temperature, generator, history_frames,
                                  history_stride, timer)
        records.append(replace(sub, video=sub.video[:, :, k * chunk:]))
        rows_of += rows
    record = cat_records(records, torch.argsort(torch.tensor(rows_of)))
    return record, torch.zeros(B, G, dtype=torch.bool), first_shared_states(B, G, Lh), branch


@dataclass
class Group:
    """What a group mode hands the GRPO update (shapes: B scenes, G group members, L decision steps)."""

    record: RolloutRecord  #: the group's rollouts
    is_absent: Tensor  #: [B, G] bool, a duplicate leaf of a tree branch that ended early (not a group member)
    state_of: Tensor  #: [B, G, L] long, the id of the state each step was decided in (siblings share it)
    is_step_trained: Tensor  #: [B, G, L] bool, the steps whose decisions the losses train (drawn from pi_theta)
    branch_step: Tensor | None = None  #: [B] long, the greedy steps before the group branched (``induced``)


class GroupMode:
    """How the G members of a scene's group are rolled out (Sec. 4.3; Algorithm 1 lines 5-13). A mode is built
    from its ``size`` (what that number means is the mode's own; see each subclass) and rolls out with
    ``__call__``; ``problems`` names what it cannot do with a planner of ``num_anchors`` candidates."""

    name: str = ""

    def __init__(self, size: int):
        self.size = int(size)

    @classmethod
    def from_knobs(cls, size: int, branch_steps: Sequence[int] = (0, 1, 2), failure_lead: int = 0) -> GroupMode:
        """The mode from the group knobs (``grpo_update.GroupConfig``); a mode reads the ones it documents."""
        return cls(size)

    def problems(self, num_anchors: int) -> list[str]:
        return []

    def __call__(self, planner: nn.Module, world_model: WorldModel, scenes: list[Scene], start_frames: Tensor,
                 steps: int, scorer_config: ScorerConfig, temperature: float, generator: torch.Generator,
                 history_frames: int, history_stride: int, timer: Timer | None = None) -> Group:
        raise NotImplementedError


class SampledGroups(GroupMode):
    """``sample`` (in-house): ``size`` = G independent sessions per scene, each step sampled from
    softmax(z / temperature) (``rollout``); no member is absent, every step has its own state and is trained."""

    name = "sample"

    def __call__(self, planner, world_model, scenes, start_frames, steps, scorer_config, temperature, generator,
                 history_frames, history_stride, timer=None) -> Group:
        record = rollout(planner, world_model, scenes, start_frames, self.size, steps, scorer_config, "sample",
                         temperature, generator, history_frames, history_stride, timer)
        B, G, Lh = record.index.shape
        return Group(record, torch.zeros(B, G, dtype=torch.bool), torch.arange(B * G * Lh).view(B, G, Lh),
                     record.is_valid)


class _Enumerating(GroupMode):
    """A mode that enumerates ``size`` distinct candidates of one state (needs K >= size)."""

    def problems(self, num_anchors: int) -> list[str]:
        if num_anchors < self.size:
            return [f"{self.name} mode enumerates group_size={self.size} distinct candidates of K={num_anchors}"]
        return []


class TreeGroups(_Enumerating):
    """``tree`` (nuScenes): ``size`` = the branching factor b; every decision step expands each live session into
    b distinct candidates, a logical group of b^L leaves (``tree_rollout``; 6 x 6 = 36). The leaves of a branch
    that ended early are absent except the first; every valid step is trained."""

    name = "tree"

    def __call__(self, planner, world_model, scenes, start_frames, steps, scorer_config, temperature, generator,
                 history_frames, history_stride, timer=None) -> Group:
        record, is_absent, state_of = tree_rollout(planner, world_model, scenes, start_frames, self.size, steps,
                                                   scorer_config, temperature, generator, history_frames,
                                                   history_stride, timer)
        return Group(record, is_absent, state_of, record.is_valid)


class FirstDecisionGroups(_Enumerating):
    """``first`` (ours; docs/grpo.md): ``size`` = G distinct first decisions per scene, then the greedy policy
    (``first_decision_rollout``). Only the first decision is trained: the later ones are greedy, not drawn from
    pi_theta, and the group's returns compare the first decision alone."""

    name = "first"

    def __call__(self, planner, world_model, scenes, start_frames, steps, scorer_config, temperature, generator,
                 history_frames, history_stride, timer=None) -> Group:
        record, is_absent, state_of = first_decision_rollout(planner, world_model, scenes, start_frames, self.size,
                                                             steps, scorer_config, temperature, generator,
                                                             history_frames, history_stride, timer)
        return Group(record, is_absent, state_of, record.is_valid & (torch.arange(record.steps) == 0))


class InducedStateGroups(_Enumerating):
    """``induced`` (ours; docs/grpo.md): ``size`` = G distinct decisions at a policy-induced state: the greedy
    policy drives each window ``k`` steps (``k`` the step of its greedy failure less ``failure_lead``, or a draw
    from ``branch_steps``), the session is forked G ways there and the siblings' decisions are followed greedily
    (``induced_state_rollout``). Only that decision is trained, in a state the policy's own actions produced,
    whose observation holds generated frames; the record covers the L steps from the branch point."""

    name = "induced"

    def __init__(self, size: int, branch_steps: Sequence[int] = (0, 1, 2), failure_lead: int = 0):
        super().__init__(size)
        self.branch_steps, self.failure_lead = tuple(int(k) for k in branch_steps), int(failure_lead)

    @classmethod
    def from_knobs(cls, size: int, branch_steps: Sequence[int] = (0, 1, 2), failure_lead: int = 0) -> GroupMode:
        return cls(size, branch_steps, failure_lead)

    def __call__(self, planner, world_model, scenes, start_frames, steps, scorer_config, temperature, generator,
                 history_frames, history_stride, timer=None) -> Group:
        record, is_absent, state_of, branch = induced_state_rollout(
            planner, world_model, scenes, start_frames, self.size, steps, scorer_config, temperature, generator,
            history_frames, history_stride, self.branch_steps, self.failure_lead, timer)
        return Group(record, is_absent, state_of, record.is_valid & (torch.arange(record.steps) == 0), branch)


#: the group modes by name (``GRPOModule``'s ``group.mode``)
GROUP_MODES: dict[str, type[GroupMode]] = {mode.name: mode for mode in (SampledGroups, TreeGroups,
                                                                          FirstDecisionGroups, InducedStateGroups)}
GroupModeName = Literal["sample", "tree", "first", "induced"]


def group_mode(name: str, size: int, branch_steps: Sequence[int] = (0, 1, 2), failure_lead: int = 0) -> GroupMode:
    """The group mode called ``name`` from its knobs (``GROUP_MODES``; each mode reads the knobs it documents)."""
    if name not in GROUP_MODES:
        raise ValueError(f"group mode {name!r}: choose one of {', '.join(GROUP_MODES)}")
    return GROUP_MODES[name].from_knobs(size, branch_steps, failure_lead)
