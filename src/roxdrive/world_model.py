"""World models: the protocol, world-model sessions, and the embedded log-replay world model.

Paper Sec. 3 (a frozen, action-conditioned, chunk-wise causal video world model: chunk k is
generated from the history H^(k) = [observed frames, generated chunks < k] and the action a^(k)) and App. B
(G independent sessions per scene from the same initial
state; each session advances with its own actions).

* ``WorldModel`` is the protocol every world model satisfies: ``frame_rate``, ``chunk_frames``, ``cameras``,
  ``reset(scenes, start_frames, group_size) -> Sessions`` and ``step(sessions, actions) -> StepResult``.
* ``SessionWorldModel`` is the base class that implements the protocol's bookkeeping once (session grouping,
  ego context, history, failure isolation); a concrete model only implements ``observe`` (the observed log
  frames at reset) and ``generate`` (the frames of one chunk). See docs/world_model.md for an adapter of an
  external video model.
* ``EmbeddedWorldModel`` is the default: agents replay the log (non-reactive, as in NAVSIM), the ego executes
  the commanded trajectory, and the frames are rendered with ``roxdrive.render`` — with a seeded, per-session
  action-following error so that unfaithful rollouts exist (only the pictures lie; the scene context that is
  scored follows the commanded trajectory).

Frames: every pose in ``Sessions`` is global (x, y in m, yaw in rad); actions are ego-frame trajectories of the
session's current pose, point i at time (i + 1) / frame_rate.
"""

from __future__ import annotations

import logging
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from roxdrive.batches import Observation
from roxdrive.geometry import (
    compose_tokens,
    ego_speed_accel,
    ego_to_global_xyyaw,
    global_to_ego_xyyaw,
    matrix_to_rot6d,
    se2_tokens_from_xyyaw,
    wrap_angle,
    yaw_to_matrix,
)
from roxdrive.render import CameraConfig, SceneRenderer, front_views
from roxdrive.scenes import Scene

log = logging.getLogger(__name__)

ERROR_KINDS = ("heading_drift", "speed_scale", "lateral_drift", "lag", "freeze")
#: ``Sessions.state["error_kind"]`` of a faithful session.
FAITHFUL = -1


# ------------------------------------------------------------------------------------------ sessions
@dataclass
class Sessions:
    """S = B * G world-model sessions; the G sessions of a scene are contiguous (scene-major: s = b * G + g).

    Shapes (T_ctx = the model's ``context_frames``, t = frames executed so far, C cameras):

    scenes              list[Scene] (B), the logged scenes (agents, map, expert future) the sessions run in
    group_size          G
    scene_index         [S] long, into ``scenes``
    start_frame         [S] long, the scene frame the rollout started from
    start_xyyaw         [S, 3] float64 global ego pose at the start
    frame               [S] long, the current scene frame (start_frame + t; may pass the scene's last frame)
    ego_xyyaw           [S, 3] float64 global ego pose now (the commanded one: what is scored)
    recent_xyyaw        [S, 3, 3] float64 global ego poses at frames now-2, now-1, now (speed, acceleration)
    speed               [S] float32 longitudinal speed (m/s), acceleration [S] float32 (m/s^2), both as the
                        DataModule computes them from a log (backward differences)
    history             [S, T_ctx, C, 3, H, W] float32 in [0, 1]: the last T_ctx frames (observed log frames,
                        then generated chunks), oldest first, last = now
    history_is_generated [S, T_ctx] bool, which history frames were generated
    front_video         [S, 1 + t, 3, H, W] float32: the front frame at the start, then every generated front
                        frame (what the AVFE reads); zeros where a session did not advance
    executed            [S, t, 3] float64 global executed (commanded) trajectory; NaN where a session did not
                        advance
    steps_taken         [S] long, chunks executed
    is_active           [S] bool, the session still drives (False after a terminal event, set by the rollout)
    is_session_failed   [S] bool, the world model failed for this session; it stays failed for the rollout
    failure_reason      list[str | None] (S)
    consumed_generated  [S] bool, a generated frame was fed to the policy (set by the rollout)
    state               model-private per-session tensors, first dim S (e.g. the embedded model's error draw)
    """

    scenes: list[Scene]
    group_size: int
    scene_index: Tensor
    start_frame: Tensor
    start_xyyaw: Tensor
    frame: Tensor
    ego_xyyaw: Tensor
    recent_xyyaw: Tensor
    speed: Tensor
    acceleration: Tensor
    history: Tensor
    history_is_generated: Tensor
    front_video: Tensor
    executed: Tensor
    steps_taken: Tensor
    is_active: Tensor
    is_session_failed: Tensor
    failure_reason: list[str | None]
    consumed_generated: Tensor
    state: dict[str, Tensor] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.scene_index)

    @property
    def is_live(self) -> Tensor:
        """``[S]`` bool: active and not failed (the sessions a step advances)."""
        return self.is_active & ~self.is_session_failed

    @property
    def scene_id(self) -> list[str]:
        return [self.scenes[int(b)].scene_id for b in self.scene_index]

    def command(self) -> Tensor:
        """``[S]`` long driving command of the log at each session's current frame (clamped to the last)."""
        device = self.frame.device
        logs = [torch.as_tensor(np.asarray(scene.command), dtype=torch.long) for scene in self.scenes]
        table = torch.nn.utils.rnn.pad_sequence(logs, batch_first=True).to(device)  # (B, T_max)
        last = torch.tensor([len(log) - 1 for log in logs], device=device)[self.scene_index]
        return table[self.scene_index, torch.minimum(self.frame, last)]

    def scorer_speed(self) -> Tensor:
        """``[S]`` float64 speed magnitude (m/s) of the last frame step, the comfort term's v_0."""
        step = self.recent_xyyaw[:, 2, :2] - self.recent_xyyaw[:, 1, :2]
        return torch.linalg.vector_norm(step, dim=-1) * self.scenes[0].frame_rate


@dataclass
class StepResult:
    """What one ``WorldModel.step`` returns.

    frames    [S, chunk, C, 3, H, W] float32 of the next chunk (zeros where ``is_valid`` is False; with
              ``observed_history`` the frames outside the model's ``draw_mask`` are not drawn and unspecified)
    executed  [S, chunk, 3] float64 global ego poses executed in this chunk (NaN where ``is_valid`` is False)
    is_valid  [S] bool, the session was live and its chunk was generated
    sessions  the updated sessions (ego pose, speed, frame, history, front video, failures)
    """

    frames: Tensor
    executed: Tensor
    is_valid: Tensor
    sessions: Sessions


@runtime_checkable
class WorldModel(Protocol):
    """A frozen, batched, chunk-wise causal world model (paper Sec. 3).

    ``frame_rate`` (Hz) of the frames and actions it exchanges with the framework (the data rate, 12 Hz),
    ``chunk_frames`` frames generated (and ego poses executed) per ``step``, ``cameras`` the camera names of the
    frames (C). ``reset`` opens G sessions per scene from the same initial state; ``step`` takes ego-frame
    actions ``[S, n >= chunk_frames, 3]`` and returns the next chunk for every session.
    """

    frame_rate: float
    chunk_frames: int
    cameras: list[str]

    def reset(self, scenes: list[Scene], start_frames: Tensor, group_size: int) -> Sessions: ...

    def step(self, sessions: Sessions, actions: Tensor) -> StepResult: ...


def history_indices(num_history: int, history_frames: int, history_stride: int) -> Tensor:
    """Indices ``[history_frames]`` into a history of ``num_history`` frames (last = now): now - stride*(h-1..0)."""
    need = (history_frames - 1) * history_stride + 1
    if history_frames < 1 or history_stride < 1:
        raise ValueError(f"history_frames and history_stride must be >= 1, got {history_frames}, {history_stride}")
    if num_history < need:
        raise ValueError(f"history_frames={history_frames} at history_stride={history_stride} needs {need} context "
                         f"frames, but the world model keeps {num_history}; raise its context_frames")
    return num_history - 1 - history_stride * torch.arange(history_frames - 1, -1, -1)


def observation(sessions: Sessions, history_frames: int = 3, history_stride: int = 4) -> Observation:
    """The planner input of every session from its history (the ``Observation`` contract of the DataModule).

    frames [S, history_frames, C, 3, H, W] taken every ``history_stride`` frames back from now, speed [S],
    acceleration [S], command [S] (the log's command at the current frame), scene_id (S).
    """
    idx = history_indices(sessions.history.shape[1], history_frames, history_stride)
    drawn = sessions.state.get(HISTORY_DRAWN)
    if drawn is not None and not bool(drawn[:, idx].all()):
        raise ValueError(f"an observation of history_frames={history_frames}, history_stride={history_stride} reads "
                         "history frames the world model did not draw: build it with observed_history="
                         f"({history_frames}, {history_stride}) (the planner's), or None to draw every frame")
    return Observation(frames=sessions.history[:, idx], speed=sessions.speed.clone(),
                       acceleration=sessions.acceleration.clone(), command=sessions.command(),
                       scene_id=sessions.scene_id)


def observes_generated(sessions: Sessions, history_frames: int = 3, history_stride: int = 4) -> Tensor:
    """``[S]`` bool: the observation of ``observation(sessions, ...)`` contains a generated frame."""
    idx = history_indices(sessions.history.shape[1], history_frames, history_stride)
    return sessions.history_is_generated[:, idx].any(dim=1)


# ------------------------------------------------------------------------------------ pose helpers
def se2_steps_to_tokens(steps: Tensor) -> Tensor:
    """Planar relative motions ``[..., L, 3]`` (dx, dy m in the previous pose's frame; dtheta rad) to 9-number
    action tokens ``[..., L, 9]`` (z = 0, rotation about +z), the inverse of ``project_tokens_se2``."""
    zeros = torch.zeros_like(steps[..., :1])
    return torch.cat([steps[..., :2], zeros, matrix_to_rot6d(yaw_to_matrix(steps[..., 2]))], dim=-1)


def compose_se2_steps(start: Tensor, steps: Tensor) -> Tensor:
    """Compose planar relative motions onto a start pose: ``start [..., 3]``, ``steps [..., L, 3]`` ->
    poses ``[..., L, 3]`` in the frame of ``start`` (paper Eq. 14, then mapped from the start's
    ego frame with ``ego_to_global_xyyaw``)."""
    positions, headings = compose_tokens(se2_steps_to_tokens(steps), se2=True)
    return ego_to_global_xyyaw(torch.cat([positions, headings.unsqueeze(-1)], dim=-1), start)


def distort_trajectory(commanded: Tensor, kind: str, magnitude: float | Tensor, frame_rate: float) -> Tensor:
    """The poses a world model with an action-following error shows for commanded trajectories.

    ``commanded [..., N + 1, 3]`` planar poses (any common frame, m / rad) at ``frame_rate`` Hz, the rollout's
    start pose first; ``magnitude`` a float or a tensor ``[...]`` (one per trajectory). Returns the shown poses
    ``[..., N, 3]`` of frames 1..N (same frame), built by composing per-frame relative motions (dx, dy,
    dtheta) in the moving pose's frame, never by interpolating deltas:

    * ``heading_drift``: dtheta += magnitude (rad/s) / frame_rate (the heading error accumulates);
    * ``speed_scale``: (dx, dy) *= magnitude (the shown path is the commanded one scaled by ``magnitude``
      about the start: displacement from the start is ``magnitude`` times the commanded one);
    * ``lateral_drift``: dy += magnitude (m/s) / frame_rate (a sideways drift in the shown pose's frame);
    * ``lag``: frame t shows the commanded pose of frame max(t - magnitude, 0);
    * ``freeze``: frame t shows the commanded pose of frame min(t, magnitude) (the video stops moving).
    """
    if commanded.dim() < 2 or commanded.shape[-1] != 3 or commanded.shape[-2] < 2:
        raise ValueError(f"commanded must have shape [..., N + 1 >= 2, 3], got {tuple(commanded.shape)}")
    batch = commanded.shape[:-2]
    m = torch.as_tensor(magnitude, dtype=commanded.dtype, device=commanded.device).expand(batch)[..., None]
    if kind in ("lag", "freeze"):
        t = torch.arange(1, commanded.shape[-2], device=commanded.device)
        src = (t - m.long()).clamp(min=0) if kind == "lag" else torch.minimum(t, m.long())  # (..., N)
        return torch.gather(commanded, -2, src[..., None].expand(*src.shape, 3))
    steps = se2_tokens_from_xyyaw(commanded)  # (..., N, 3)
    zero, one = torch.zeros_like(m), torch.ones_like(m)
    if kind == "heading_drift":
        steps = steps + torch.stack([zero, zero, m / frame_rate], -1)
    elif kind == "speed_scale":
        steps = steps * torch.stack([m, m, one], -1)
    elif kind == "lateral_drift":
        steps = steps + torch.stack([zero, m / frame_rate, zero], -1)
    else:
        raise ValueError(f"kind={kind!r}: choose one of {ERROR_KINDS}")
    return compose_se2_steps(commanded[..., 0, :], steps)


def resample_poses(poses: Tensor, times: Tensor, new_times: Tensor) -> Tensor:
    """Absolute planar poses ``[..., N, 3]`` at ``times [N]`` (s, increasing) resampled to ``new_times [M]``.

    Positions are interpolated linearly and yaw along the shortest arc between bracketing ABSOLUTE poses (never
    the relative deltas, whose interpolation drifts once composed); ``new_times`` outside ``times`` clamp to the
    end poses. Used by adapters of world models with another native rate (docs/world_model.md).
    """
    if poses.dim() < 2 or poses.shape[-1] != 3 or times.shape != poses.shape[-2:-1]:
        raise ValueError(f"poses [..., N, 3] and times [N] must match, got {tuple(poses.shape)}, {tuple(times.shape)}")
    if len(times) > 1 and not bool((times[1:] > times[:-1]).all()):
        raise ValueError("times must be strictly increasing")
    times, new_times = times.to(poses.dtype), new_times.to(poses.dtype)
    hi = torch.searchsorted(times, new_times).clamp(1, max(len(times) - 1, 1))
    lo = hi - 1
    if len(times) == 1:
        return poses[..., torch.zeros_like(hi), :]
    w = ((new_times - times[lo]) / (times[hi] - times[lo])).clamp(0, 1)  # (M,)
    a, b = poses[..., lo, :], poses[..., hi, :]
    xy = a[..., :2] + w[:, None] * (b[..., :2] - a[..., :2])
    yaw = wrap_angle(a[..., 2] + w * wrap_angle(b[..., 2] - a[..., 2]))
    return torch.cat([xy, yaw.unsqueeze(-1)], dim=-1)


def log_speed_accel(recent: Tensor, rate: float) -> tuple[Tensor, Tensor]:
    """Longitudinal speed (m/s) and acceleration (m/s^2) ``[...]`` at the last of three poses ``recent [..., 3, 3]``
    (frames now-2, now-1, now; global x, y, yaw) by backward differences, as the DataModule computes them from a
    log (``roxdrive.geometry.ego_speed_accel``): v_k = ((x_k - x_{k-1}) cos yaw_k + (y_k - y_{k-1}) sin yaw_k)
    * rate, a = (v_now - v_{now-1}) * rate."""
    d = recent[..., 1:, :2] - recent[..., :-1, :2]  # (..., 2, 2) steps into now-1 and now
    yaw = recent[..., 1:, 2]
    v = (d[..., 0] * torch.cos(yaw) + d[..., 1] * torch.sin(yaw)) * rate  # (..., 2) v_{now-1}, v_now
    return v[..., 1], (v[..., 1] - v[..., 0]) * rate


#: ``Sessions.front_video`` is a view of a buffer with room for this many more chunks at reset (then doubled when
#: full), so a step appends its frames in place instead of copying the whole video (L steps cost L, not L^2 / 2).
VIDEO_ROOM_STEPS = 4
#: ``Sessions.state`` entry ``[S, 2]`` long (shared by the sessions of one rollout): the address of the buffer a
#: step last appended to and how many of its frames are in use. A step appends in place only to that buffer and
#: only at its end; a second step from the same sessions (or from older ones) copies into a new buffer instead,
#: so no existing ``Sessions`` ever sees its video change.
VIDEO_CLAIMED = "front_video_claimed"
#: ``Sessions.state`` entry ``[S, T_ctx]`` bool of a world model built with ``observed_history``: which history
#: frames were drawn (``observation`` refuses to read the others, which hold no drawn picture).
HISTORY_DRAWN = "history_drawn"


def _read_later(back_of: Tensor, chunk_frames: int, history_frames: int, history_stride: int) -> Tensor:
    """``[n]`` bool: a frame ``back_of [n]`` frames before a decision step is read by an observation of
    ``history_frames`` frames every ``history_stride`` at that step or at one a whole number of chunks later."""
    if chunk_frames < 1 or history_frames < 1 or history_stride < 1:
        raise ValueError(f"chunk_frames, history_frames and history_stride must be >= 1, got {chunk_frames}, "
                         f"{history_frames}, {history_stride}")
    back = torch.arange(history_frames) * history_stride  # (h,) frames before a decision step it reads
    return ((back[None] >= back_of[:, None]) & ((back[None] - back_of[:, None]) % chunk_frames == 0)).any(dim=1)


def observed_chunk_frames(chunk_frames: int, history_frames: int, history_stride: int) -> Tensor:
    """``[chunk_frames]`` bool: the frames of a chunk that an observation of ``history_frames`` frames every
    ``history_stride`` (``observation``) reads at a later decision step (the decision steps fall on chunk ends):
    frame p is read iff ``chunk_frames - 1 - p + m * chunk_frames = j * history_stride`` for some m >= 0 and
    0 <= j < history_frames."""
    return _read_later(chunk_frames - 1 - torch.arange(chunk_frames), chunk_frames, history_frames, history_stride)


def observed_context_frames(context_frames: int, chunk_frames: int, history_frames: int, history_stride: int
                            ) -> Tensor:
    """``[context_frames]`` bool: the logged history frames at ``reset`` (last = the start) that such observations
    read, at the start or after whole chunks: position q is read iff ``context_frames - 1 - q + m * chunk_frames =
    j * history_stride`` for some m >= 0 and 0 <= j < history_frames."""
    return _read_later(context_frames - 1 - torch.arange(context_frames), chunk_frames, history_frames,
                       history_stride)


def _video_buffer(video: Tensor, capacity: int) -> Tensor:
    """``video [S, t, ...]`` copied into a new buffer with room for ``capacity >= t`` frames; returns the view."""
    buffer = torch.empty(video.shape[0], capacity, *video.shape[2:], dtype=video.dtype, device=video.device)
    buffer[:, : video.shape[1]] = video
    return buffer[:, : video.shape[1]]


def _claim(video: Tensor) -> Tensor:
    """``[S, 2]`` long: the address of ``video``'s buffer and its length, for ``VIDEO_CLAIMED``."""
    claim = torch.tensor([video.untyped_storage().data_ptr(), video.shape[1]], device=video.device)
    return claim.expand(video.shape[0], 2).clone()


def _append_video(video: Tensor, state: dict[str, Tensor], frames: Tensor) -> Tensor:
    """``video [S, t, ...]`` followed by ``frames [S, c, ...]``: written into the room of ``video``'s buffer when it
    has room and ``state[VIDEO_CLAIMED]`` says ``video`` is its longest view, else copied into a new buffer with
    room for twice the frames; ``state[VIDEO_CLAIMED]`` is updated to the result."""
    t, c = video.shape[1], frames.shape[1]
    frame_numel = video[0, 0].numel() if video.shape[0] else 0
    claimed = state.get(VIDEO_CLAIMED)
    in_place = (video.shape[0] > 0 and claimed is not None and video.stride(1) == frame_numel
                and video.stride(0) >= (t + c) * frame_numel
                and claimed[0].tolist() == [video.untyped_storage().data_ptr(), t])
    if not in_place:
        video = _video_buffer(video, 2 * (t + c))
    grown = video.as_strided((video.shape[0], t + c, *video.shape[2:]), video.stride(), video.storage_offset())
    grown[:, t:] = frames
    state[VIDEO_CLAIMED] = _claim(grown)
    return grown


# ---------------------------------------------------------------------------------- base world model
class SessionWorldModel:
    """The ``WorldModel`` protocol's bookkeeping, shared by every world model; subclasses implement
    ``observe`` and ``generate``.

    ``step`` executes the first ``chunk_frames`` points of each live session's action (ego frame -> global, the
    commanded poses), asks ``generate`` once for the frames of every live session of every scene, and updates the
    context (every tensor on the sessions' device, the one ``observe`` returned at reset). Failure isolation: if
    that call raises, each session is retried alone; a session whose own call raises, or whose frames have a wrong shape or are not finite, is marked
    ``is_session_failed`` for the rest of its rollout (a ``logging`` warning names the scene and the reason),
    does not advance, and the other sessions go on.

    Args:
        frame_rate: Hz of the exchanged frames and actions (the data rate).
        chunk_frames: frames per step (and ego poses executed per step).
        cameras: camera names of the frames.
        context_frames: history frames kept per session (at least what the planner's history window needs:
            (history_frames - 1) * history_stride + 1).
        observed_history: None (default) draws every frame and keeps the front video (the AVFE reads it). A
            planner's ``(history_frames, history_stride)`` draws only the frames its observations read
            (``observed_chunk_frames``: 3 of 12 for 12-frame chunks and (3, 4); ``observed_context_frames`` of
            the logged history at reset), for rollouts whose frames nobody else reads (no AVFE filter):
            ``generate`` is told which (``draw_mask``), the other frames are not drawn (unspecified in
            ``StepResult.frames``), ``observation`` refuses to read them (``Sessions.state[HISTORY_DRAWN]``) and
            ``front_video`` stays empty ``[S, 0, 3, H, W]``.
    """

    #: ``generate`` reads ``Sessions.history`` (a video model conditions on it); a model that does not says so, and
    #: ``roxdrive.ray_world_model.RayWorldModel`` then sends its actors the sessions without their history.
    reads_history = True

    def __init__(self, frame_rate: float = 12.0, chunk_frames: int = 12, cameras: Sequence[str] = ("front",),
                 context_frames: int = 9, observed_history: tuple[int, int] | None = None):
        problems = []
        if not frame_rate > 0:
            problems.append(f"frame_rate={frame_rate}: must be > 0")
        if chunk_frames < 1:
            problems.append(f"chunk_frames={chunk_frames}: must be >= 1")
        if not cameras:
            problems.append("cameras: name at least one camera")
        if context_frames < 1:
            problems.append(f"context_frames={context_frames}: must be >= 1")
        if observed_history is not None:
            h, stride = observed_history
            if h < 1 or stride < 1 or (h - 1) * stride + 1 > context_frames:
                problems.append(f"observed_history={tuple(observed_history)}: need history_frames, history_stride "
                                f">= 1 and (history_frames - 1) * history_stride + 1 <= context_frames={context_frames}")
        if problems:
            raise ValueError(f"{type(self).__name__}: " + "; ".join(problems))
        self.observed_history = None if observed_history is None else (int(observed_history[0]),
                                                                       int(observed_history[1]))
        #: ``[chunk_frames]`` bool, the frames of a chunk ``generate`` must draw, and ``[context_frames]`` bool,
        #: the logged frames ``reset`` observes (all of them without ``observed_history``).
        self.draw_mask = (torch.ones(chunk_frames, dtype=torch.bool) if observed_history is None
                          else observed_chunk_frames(chunk_frames, *self.observed_history))
        self.context_mask = (torch.ones(context_frames, dtype=torch.bool) if observed_history is None
                             else observed_context_frames(context_frames, chunk_frames, *self.observed_history))
        self._drawn_frames = self.draw_mask.nonzero().flatten().tolist()
        self.frame_rate = float(frame_rate)
        self.chunk_frames = int(chunk_frames)
        self.cameras = list(cameras)
        self.context_frames = int(context_frames)
        self.front_camera = self.cameras.index("front") if "front" in self.cameras else 0

    # ------------------------------------------------------------------ hooks
    def observe(self, scene: Scene, frames: Tensor) -> Tensor:
        """Observed log frames ``[len(frames), C, 3, H, W]`` of ``scene`` at scene frames ``frames [T]``."""
        raise NotImplementedError

    def init_state(self, sessions: Sessions) -> dict[str, Tensor]:
        """Model-private per-session state at reset (default: none)."""
        return {}

    def generate(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor) -> Tensor:
        """Frames ``[len(index), chunk, C, 3, H, W]`` of the next chunk for sessions ``index`` (of any scenes).

        ``commanded [len(index), chunk, 3]`` global ego poses to execute; ``frames [len(index), chunk]`` long,
        their scene frames (clamped to the scene's last frame). Only the chunk frames in ``self.draw_mask`` are
        read (all without ``observed_history``): a model may leave the others unset (``torch.empty``).
        """
        raise NotImplementedError

    # ------------------------------------------------------------------ protocol
    def observed_log_frames(self, start_frame: int) -> Tensor:
        """``[T]`` long, the scene frames ``reset`` observes for a rollout from ``start_frame``: the last
        ``context_frames`` (clamped at 0), only those in ``context_mask``."""
        ctx = torch.as_tensor(np.clip(np.arange(start_frame - self.context_frames + 1, start_frame + 1), 0, None))
        return ctx if self.observed_history is None else ctx[self.context_mask]

    def reset(self, scenes: list[Scene], start_frames: Tensor, group_size: int) -> Sessions:
        """Open ``group_size`` sessions per scene from the scene's logged state at ``start_frames [B]``."""
        start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
        if len(scenes) == 0 or start_frames.shape != (len(scenes),):
            raise ValueError(f"start_frames must have shape [B={len(scenes)}] (one per scene, B >= 1), "
                             f"got {list(start_frames.shape)}")
        if group_size < 1:
            raise ValueError(f"group_size={group_size}: must be >= 1")
        for scene, t in zip(scenes, start_frames.tolist(), strict=True):
            if abs(scene.frame_rate - self.frame_rate) > 1e-6:
                raise ValueError(f"scene {scene.scene_id}: frame_rate {scene.frame_rate} Hz, but the world model "
                                 f"runs at {self.frame_rate} Hz")
            if not 0 <= t < scene.num_frames:
                raise ValueError(f"start_frames: {t} outside scene {scene.scene_id}'s {scene.num_frames} frames")
        B, G = len(scenes), group_size
        history, recent, speed, accel = [], [], [], []
        for scene, t in zip(scenes, start_frames.tolist(), strict=True):
            xyyaw = scene.ego_xyyaw()
            if self.observed_history is None:
                history.append(self.observe(scene, self.observed_log_frames(t)))
            else:  # only the frames observations read; the others stay zero (HISTORY_DRAWN)
                seen = self.observe(scene, self.observed_log_frames(t))
                history.append(seen.new_zeros(self.context_frames, *seen.shape[1:]))
                history[-1][self.context_mask.to(seen.device)] = seen
            recent.append(torch.as_tensor(xyyaw[np.clip([t - 2, t - 1, t], 0, None)]))
            v, a = ego_speed_accel(xyyaw, t, scene.frame_rate)
            speed.append(v)
            accel.append(a)
        history = torch.stack(history).float()  # (B, T_ctx, C, 3, H, W), on the device observe chose
        device = history.device
        rep = lambda x: x.to(device).repeat_interleave(G, dim=0)  # noqa: E731  (B, ...) -> (S, ...) scene-major
        history, recent = rep(history), rep(torch.stack(recent).double())  # (S, T_ctx, C, 3, H, W), (S, 3, 3)
        S = B * G
        sessions = Sessions(
            scenes=list(scenes), group_size=G, scene_index=rep(torch.arange(B)), start_frame=rep(start_frames),
            start_xyyaw=recent[:, 2].clone(), frame=rep(start_frames), ego_xyyaw=recent[:, 2].clone(),
            recent_xyyaw=recent, speed=rep(torch.tensor(speed, dtype=torch.float32)),
            acceleration=rep(torch.tensor(accel, dtype=torch.float32)), history=history,
            history_is_generated=torch.zeros(S, self.context_frames, dtype=torch.bool, device=device),
            front_video=(_video_buffer(history[:, -1:, self.front_camera], 1 + VIDEO_ROOM_STEPS * self.chunk_frames)
                         if self.observed_history is None else history[:, :0, self.front_camera]),
            executed=torch.zeros(S, 0, 3, dtype=torch.float64, device=device),
            steps_taken=torch.zeros(S, dtype=torch.long, device=device),
            is_active=torch.ones(S, dtype=torch.bool, device=device),
            is_session_failed=torch.zeros(S, dtype=torch.bool, device=device), failure_reason=[None] * S,
            consumed_generated=torch.zeros(S, dtype=torch.bool, device=device))
        sessions.state = {name: value.to(device) for name, value in self.init_state(sessions).items()}
        if self.observed_history is None:
            sessions.state[VIDEO_CLAIMED] = _claim(sessions.front_video)
        else:
            sessions.state[HISTORY_DRAWN] = self.context_mask.to(device).expand(S, -1).clone()
        return sessions

    def _check_frames(self, out: Tensor, n: int, like: Tensor) -> str | None:
        want = (n, self.chunk_frames, len(self.cameras), *like.shape[-3:])
        if not isinstance(out, Tensor) or tuple(out.shape) != want:
            return f"generated frames have shape {tuple(getattr(out, 'shape', ()))}, expected {want}"
        drawn = [out] if self.observed_history is None else [out[:, p] for p in self._drawn_frames]  # views
        if (not all(torch.isfinite(x.sum()) for x in drawn)  # one reduction per view when all is well
                and not all(torch.isfinite(x).all() for x in drawn)):
            return "generated frames contain NaN or inf"
        return None

    def _generate_isolated(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor
                           ) -> tuple[Tensor, list[tuple[int, str]]]:
        """Frames of ``index``'s sessions and the (session, reason) failures, isolating each failing session."""
        like = sessions.history
        try:
            out = self.generate(sessions, index, commanded, frames)
            problem = self._check_frames(out, len(index), like)
        except Exception as err:  # a model's failure must not stop the batch
            problem = f"{type(err).__name__}: {err}"
        if problem is None:
            return out.float(), []
        result = torch.zeros(len(index), self.chunk_frames, *like.shape[2:], device=like.device)
        failures = []
        for j, s in enumerate(index.tolist()):
            try:
                one = self.generate(sessions, index[j : j + 1], commanded[j : j + 1], frames[j : j + 1])
                problem = self._check_frames(one, 1, like)
            except Exception as err:  # isolate: only this session fails
                problem = f"{type(err).__name__}: {err}"
            if problem is None:
                result[j] = one[0].float()
            else:
                failures.append((s, problem))
        return result, failures

    def step(self, sessions: Sessions, actions: Tensor) -> StepResult:
        """Advance every live session by one chunk along the first ``chunk_frames`` points of its action.

        ``actions [S, n, 3]`` ego-frame trajectories (x, y m; yaw rad) of each session's current pose, point i at
        time (i + 1) / frame_rate, ``n >= chunk_frames``. Sessions that are inactive or failed do not move.
        """
        S, chunk = len(sessions), self.chunk_frames
        if actions.dim() != 3 or actions.shape[0] != S or actions.shape[-1] != 3 or actions.shape[1] < chunk:
            raise ValueError(f"actions must have shape [S={S}, n >= chunk_frames={chunk}, 3], "
                             f"got {tuple(actions.shape)}")
        device = sessions.history.device
        actions = actions.detach().to(device, torch.float64)
        failed = sessions.is_session_failed.clone()
        reasons = list(sessions.failure_reason)

        def fail(s: int, reason: str) -> None:
            failed[s] = True
            reasons[s] = reason
            log.warning("world-model session %d (scene %s) failed: %s", s, sessions.scene_id[s], reason)

        for s in torch.nonzero(sessions.is_live & ~torch.isfinite(actions[:, :chunk]).all(dim=(1, 2))).flatten():
            fail(int(s), "the action contains NaN or inf")
        live = sessions.is_active & ~failed
        commanded = ego_to_global_xyyaw(actions[:, :chunk], sessions.ego_xyyaw)  # (S, chunk, 3) global
        frames = sessions.frame[:, None] + 1 + torch.arange(chunk, device=device)  # (S, chunk) scene frames
        last = torch.tensor([scene.num_frames - 1 for scene in sessions.scenes], device=device)[sessions.scene_index]
        frames_clamped = torch.minimum(frames, last[:, None])
        index = torch.nonzero(live).flatten()
        if len(index) == S:
            out, failures = self._generate_isolated(sessions, index, commanded, frames_clamped)
        else:
            out, failures = torch.zeros(S, chunk, *sessions.history.shape[2:], device=device), []
            if len(index):
                out[index], failures = self._generate_isolated(sessions, index, commanded[index],
                                                               frames_clamped[index])
        for s, reason in failures:
            fail(s, reason)
        ok = sessions.is_active & ~failed  # (S,) advanced this step
        return StepResult(frames=out,  # zeros where not ``ok``: those rows were never generated
                          executed=torch.where(ok[:, None, None], commanded, torch.nan), is_valid=ok,
                          sessions=self._advance(sessions, commanded, out, ok, failed, reasons))

    def _advance(self, sessions: Sessions, commanded: Tensor, out: Tensor, ok: Tensor, failed: Tensor,
                 reasons: list[str | None]) -> Sessions:
        """The sessions after a step: sessions in ``ok`` move to the end of their commanded chunk."""
        keep = ok[:, None, None]
        path = torch.cat([sessions.recent_xyyaw, commanded], dim=1)  # (S, 3 + chunk, 3)
        recent = torch.where(keep, path[:, -3:], sessions.recent_xyyaw)
        v, a = log_speed_accel(recent, self.frame_rate)
        speed = torch.where(ok, v.float(), sessions.speed)
        accel = torch.where(ok, a.float(), sessions.acceleration)
        mask = ok[:, None, None, None, None, None]
        T = self.context_frames
        history = out[:, -T:] if out.shape[1] >= T else torch.cat([sessions.history[:, out.shape[1]:], out], dim=1)
        if not bool(ok.all()):
            history = torch.where(mask, history, sessions.history)
        is_generated = torch.cat([sessions.history_is_generated, torch.ones_like(out[:, :, 0, 0, 0, 0], dtype=torch.bool)],
                                 dim=1)[:, -self.context_frames:]
        state = sessions.state
        if self.observed_history is None:
            video = _append_video(sessions.front_video, state, out[:, :, self.front_camera])
        else:  # no video; the history's drawn frames move on with it (a new dict: older sessions keep theirs)
            video, drawn = sessions.front_video, state[HISTORY_DRAWN]
            grown = torch.cat([drawn, self.draw_mask.to(drawn.device).expand(len(drawn), -1)], dim=1)
            state = {**state, HISTORY_DRAWN: torch.where(ok[:, None], grown[:, -self.context_frames:], drawn)}
        return replace(
            sessions, frame=sessions.frame + self.chunk_frames * ok, ego_xyyaw=recent[:, 2].clone(),
            recent_xyyaw=recent, speed=speed, acceleration=accel, history=history,
            history_is_generated=torch.where(ok[:, None], is_generated, sessions.history_is_generated),
            front_video=video,
            executed=torch.cat([sessions.executed, torch.where(keep, commanded, torch.nan)], dim=1),
            steps_taken=sessions.steps_taken + ok, is_session_failed=failed, failure_reason=reasons, state=state)


# ---------------------------------------------------------------------------------- embedded model
class EmbeddedWorldModel(SessionWorldModel):
    """Log-replay world model rendered with ``roxdrive.render`` (the embedded default; no weights needed).

    Agents follow the log (non-reactive, as in NAVSIM); the ego executes the first ``chunk_frames`` points of the
    commanded trajectory; frames are ``SceneRenderer(scene, camera).front`` of the ego poses at the chunk's scene
    frames. Action-following error (so that AVFE filtering has something to catch): at ``reset`` every session
    is drawn unfaithful with probability ``unfaithful_prob`` from a generator seeded with ``seed`` (successive
    resets continue the same stream); an unfaithful session draws a kind uniformly from ``error_kinds`` and a
    magnitude uniformly from that kind's range (drift signs uniformly +-), and its RENDERED poses follow
    ``distort_trajectory`` of the commanded trajectory since the rollout start, while the scene context
    (``Sessions.ego_xyyaw``, ``executed``, what is scored) follows the commanded poses. Faithful sessions render
    the commanded global poses themselves, so their frames are pixel-identical to
    ``SceneRenderer.front(commanded, frames)``. The draw is in ``Sessions.state``: ``error_kind`` [S] long
    (index into ``error_kinds``, ``FAITHFUL`` = -1), ``error_magnitude`` [S] float64, ``is_faithful`` [S] bool.

    Args:
        camera: the front camera (must match the planner's and the AVFE's training observations).
        chunk_frames: frames per step (12 = 1 s at 12 Hz; the embedded preset is 4 steps x 12 frames).
        unfaithful_prob: probability that a session is unfaithful (0 = a perfect world model).
        error_kinds: the kinds an unfaithful session draws from (a subset of ``ERROR_KINDS``).
        heading_drift_deg_per_s: (low, high) heading drift rate (deg/s), sign random.
        speed_scale_range: (low, high) factor on the shown speed.
        lateral_drift_m_per_s: (low, high) sideways drift speed (m/s), sign random.
        lag_frames: (low, high) frames the pictures lag behind the commanded motion (inclusive).
        freeze_after_frames: (low, high) frame after the start at which the pictures freeze (inclusive).
        frame_rate: Hz (the data rate); context_frames: history frames kept (see ``SessionWorldModel``).
        observed_history: None draws every frame; the planner's ``(history_frames, history_stride)`` draws only
            the frames its observations read and keeps no front video (see ``SessionWorldModel``; the observed
            frames are the same either way).
        seed: seed of the error draws.
        renderer_cache: scenes whose renderers are kept.
        device: where the renderers, the sessions and every tensor of ``reset`` / ``step`` live (default "cpu";
            "cuda" renders on the GPU). Actions are moved there; nothing is copied back.
    """

    reads_history = False  # it renders the scene at the shown poses

    def __init__(self, camera: CameraConfig | None = None, chunk_frames: int = 12, unfaithful_prob: float = 0.0,
                 error_kinds: Sequence[str] = ERROR_KINDS, heading_drift_deg_per_s: tuple[float, float] = (8.0, 15.0),
                 speed_scale_range: tuple[float, float] = (0.4, 0.7),
                 lateral_drift_m_per_s: tuple[float, float] = (0.6, 1.2), lag_frames: tuple[int, int] = (6, 12),
                 freeze_after_frames: tuple[int, int] = (0, 6), frame_rate: float = 12.0, context_frames: int = 9,
                 seed: int = 0, renderer_cache: int = 32, device: str | torch.device = "cpu",
                 observed_history: tuple[int, int] | None = None):
        super().__init__(frame_rate, chunk_frames, ("front",), context_frames, observed_history)
        problems = []
        if not 0.0 <= unfaithful_prob <= 1.0:
            problems.append(f"unfaithful_prob={unfaithful_prob}: must lie in [0, 1]")
        unknown = sorted(set(error_kinds) - set(ERROR_KINDS))
        if unknown or not error_kinds:
            problems.append(f"error_kinds={list(error_kinds)}: choose a non-empty subset of {ERROR_KINDS}")
        ranges = dict(heading_drift=heading_drift_deg_per_s, speed_scale=speed_scale_range,
                      lateral_drift=lateral_drift_m_per_s, lag=lag_frames, freeze=freeze_after_frames)
        for name, (low, high) in ranges.items():
            if not 0 <= low <= high < math.inf:
                problems.append(f"{name} range ({low}, {high}): need 0 <= low <= high < inf")
        if problems:
            raise ValueError("EmbeddedWorldModel: " + "; ".join(problems))
        self.camera = camera if camera is not None else CameraConfig()
        self.unfaithful_prob = float(unfaithful_prob)
        self.error_kinds = tuple(error_kinds)
        self.ranges = ranges
        self.generator = torch.Generator().manual_seed(seed)
        self.renderer_cache = renderer_cache
        self.device = torch.device(device)
        self._renderers: OrderedDict[int, SceneRenderer] = OrderedDict()

    def renderer(self, scene: Scene) -> SceneRenderer:
        """The (cached) renderer of ``scene``."""
        key = id(scene)
        renderer = self._renderers.pop(key, None)
        if renderer is None or renderer.scene is not scene:
            renderer = SceneRenderer(scene, self.camera).to(self.device)
        self._renderers[key] = renderer
        self._evict()
        return renderer

    def _evict(self) -> None:
        """Drop the least recently used renderers beyond ``renderer_cache``."""
        while len(self._renderers) > self.renderer_cache:
            self._renderers.popitem(last=False)

    def adopt_renderers(self, scenes: list[Scene], renderers: list[SceneRenderer]) -> None:
        """Cache ``renderers [B]`` of ``scenes [B]`` built elsewhere (the training stream's loader worker,
        ``DrivingDataModule(stream_renderers=True)``), so that no scene's first sight builds one here; each must be
        the renderer of its scene for this model's camera, the one ``renderer`` would build."""
        if len(scenes) != len(renderers):
            raise ValueError(f"{len(renderers)} renderers for {len(scenes)} scenes")
        for scene, renderer in zip(scenes, renderers, strict=True):
            if renderer.scene is not scene:
                raise ValueError(f"the renderer given for scene {scene.scene_id} draws scene {renderer.scene.scene_id}")
            if renderer.camera != self.camera:
                raise ValueError(f"the renderer of scene {scene.scene_id} draws camera {renderer.camera}, this world "
                                 f"model {self.camera}: give the data the world model's camera")
            self._renderers.pop(id(scene), None)
            self._renderers[id(scene)] = renderer.to(self.device)
        distinct = len({id(scene) for scene in scenes})
        if distinct > self.renderer_cache:
            log.warning("%d scenes' renderers adopted, but renderer_cache keeps %d: the first ones are dropped and "
                        "built again; raise the world model's renderer_cache", distinct, self.renderer_cache)
        self._evict()

    def observe(self, scene: Scene, frames: Tensor) -> Tensor:
        xyyaw = torch.as_tensor(scene.ego_xyyaw()[frames.numpy()])
        return self.renderer(scene).front(xyyaw.to(self.device), frames.to(self.device))[:, None]  # (T, 1, 3, H, W)

    def init_state(self, sessions: Sessions) -> dict[str, Tensor]:
        S, g = len(sessions), self.generator
        is_unfaithful = torch.rand(S, generator=g, dtype=torch.float64) < self.unfaithful_prob
        kind = torch.randint(len(self.error_kinds), (S,), generator=g)
        u = torch.rand(S, generator=g, dtype=torch.float64)
        sign = torch.where(torch.rand(S, generator=g) < 0.5, -1.0, 1.0).double()
        magnitude = torch.zeros(S, dtype=torch.float64)
        for s in range(S):
            name = self.error_kinds[int(kind[s])]
            low, high = self.ranges[name]
            if name in ("lag", "freeze"):
                magnitude[s] = float(math.floor(low + u[s] * (high - low + 1 - 1e-9)))
            else:
                magnitude[s] = low + u[s] * (high - low)
                if name == "heading_drift":
                    magnitude[s] = math.radians(magnitude[s]) * sign[s]
                elif name == "lateral_drift":
                    magnitude[s] *= sign[s]
        return dict(error_kind=torch.where(is_unfaithful, kind, FAITHFUL),
                    error_magnitude=torch.where(is_unfaithful, magnitude, 0.0), is_faithful=~is_unfaithful)

    def shown_poses(self, sessions: Sessions, s: int, commanded: Tensor) -> Tensor:
        """Global poses ``[chunk, 3]`` session ``s``'s frames show for its commanded chunk ``[chunk, 3]``."""
        index = torch.tensor([s], device=commanded.device)
        return self.shown_poses_of(sessions, index, commanded[None])[0]

    def shown_poses_of(self, sessions: Sessions, index: Tensor, commanded: Tensor) -> Tensor:
        """Global poses ``[n, chunk, 3]`` the frames of sessions ``index [n]`` show for their commanded chunks
        ``[n, chunk, 3]``: the commanded poses for faithful sessions, else ``distort_trajectory`` of the commanded
        path since the rollout start (in the start's ego frame), one batched call per error kind."""
        kind = sessions.state["error_kind"][index]
        shown = commanded.clone()
        for k in torch.unique(kind[kind != FAITHFUL]).tolist():
            rows = (kind == k).nonzero().squeeze(1)
            s = index[rows]
            start = sessions.start_xyyaw[s]  # (m, 3)
            path = torch.cat([start[:, None], sessions.executed[s], commanded[rows]], dim=1)  # (m, 1 + t + chunk, 3)
            local = global_to_ego_xyyaw(path, start)  # distort in the start's ego frame
            distorted = distort_trajectory(local, self.error_kinds[k], sessions.state["error_magnitude"][s],
                                           self.frame_rate)[:, -commanded.shape[1]:]
            shown[rows] = ego_to_global_xyyaw(distorted, start)
        return shown

    def generate(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor) -> Tensor:
        shown = self.shown_poses_of(sessions, index, commanded)  # (n, chunk, 3)
        renderers = [self.renderer(scene) for scene in sessions.scenes]
        scene_index = sessions.scene_index[index, None].expand(frames.shape)  # (n, chunk)
        draw = self.draw_mask.to(frames.device)
        images = front_views(renderers, scene_index[:, draw].reshape(-1), shown[:, draw].reshape(-1, 3),
                             frames[:, draw].reshape(-1))  # (n * drawn, 3, H, W)
        if bool(draw.all()):
            return images.reshape(len(index), self.chunk_frames, 1, *images.shape[1:])  # (n, chunk, 1, 3, H, W)
        out = images.new_empty(len(index), self.chunk_frames, 1, *images.shape[1:])  # undrawn frames: never read
        out[:, draw, 0] = images.reshape(len(index), int(draw.sum()), *images.shape[1:])
        return out


def embedded_world_model(dm, chunk: int, unfaithful_prob: float = 0.0, seed: int = 0,
                         every_frame: bool = False) -> EmbeddedWorldModel:
    """The embedded world model of a closed-loop evaluation on ``dm``'s camera, rate and history window, drawing only
    the frames the planner observes (``observed_history``: closed-loop metrics read no video), or with
    ``every_frame`` every frame and the front video (what the AVFE filter reads)."""
    return EmbeddedWorldModel(dm.camera_config(), chunk_frames=chunk, unfaithful_prob=unfaithful_prob,
                              frame_rate=dm.frame_rate, context_frames=(dm.history_frames - 1) * dm.history_stride + 1,
                              seed=seed, observed_history=None if every_frame else (dm.history_frames, dm.history_stride))
