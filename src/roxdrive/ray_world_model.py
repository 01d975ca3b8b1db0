"""World-model sessions served by a pool of Ray actors (docs/world_model.md, "Scaling out").

Paper Sec. 3 and App. B: the same frozen, chunk-wise world model and its G sessions per scene, stepped on remote
actors instead of in the training process.

* ``RayWorldModel`` satisfies the ``WorldModel`` protocol for any ``SessionWorldModel`` given by ``class_path`` /
  ``init_args``: ``reset`` places the scenes across the actors (a scene's whole session group on one actor, so
  forks of it stay there), ``step`` sends every actor its sessions and actions at once and gathers the frames and
  the context in session order.
* Faults: an actor that dies or does not answer within ``step_timeout_s`` fails only its sessions, with a reason,
  through the sessions' own failure accounting (``is_session_failed``, ``failure_reason``); Ray restarts it (up to
  ``max_restarts``) and the next ``reset`` uses it again.
* ``FixedLatencyWorldModel`` is a stand-in of known cost (it sleeps, then returns constant frames), for measuring
  the pool itself (``benchmarks/bench_ray_world_model.py``).

Ray is the optional extra ``ray`` (``pip install -e ".[ray]"``) and is imported only when a pool is built.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
import warnings
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import fields, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from roxdrive.scenes import Scene
from roxdrive.world_model import EmbeddedWorldModel, Sessions, SessionWorldModel, StepResult

log = logging.getLogger(__name__)

#: ``Sessions.state`` entry ``[S]`` long of a ``RayWorldModel``'s sessions: the pool actor serving the session's
#: scene (copied with the session by ``fork_sessions``, so forks are stepped where their scene lives).
ACTOR = "ray_actor"
#: Sessions fields that are not per-session tensors.
_NOT_TENSORS = ("scenes", "group_size", "failure_reason", "state")


def import_ray():
    """The ``ray`` module, or an ImportError that says how to install it."""
    try:
        import ray
    except ImportError as err:
        raise ImportError('RayWorldModel needs Ray, the optional extra "ray": pip install -e ".[ray]"') from err
    return ray


def start_local_ray(num_cpus: int | None = None, object_store_memory: int | None = None) -> None:
    """Start a Ray instance on this machine only: bound to 127.0.0.1, no dashboard, no usage statistics.

    Ray resolves 127.0.0.1 to the machine's reachable address unless clusters are switched off, which only
    its environment variable does, read when ``ray`` is first imported: it is set here if ray is not imported yet.
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    ray = import_ray()
    ray.init(_node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=num_cpus,
             object_store_memory=object_store_memory, configure_logging=False)


def build_world_model(class_path: str, init_args: dict[str, Any] | None = None) -> SessionWorldModel:
    """The ``SessionWorldModel`` of a ``class_path`` / ``init_args`` spec, built as the CLI builds one (nested
    arguments such as a ``camera`` mapping become their types)."""
    from jsonargparse import ArgumentParser

    parser = ArgumentParser(exit_on_error=False)
    parser.add_argument("--model", type=SessionWorldModel)
    config = parser.parse_object({"model": {"class_path": class_path, "init_args": dict(init_args or {})}})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # jsonargparse's deprecation notice of instantiate_classes
        return parser.instantiate_classes(config).model


# ----------------------------------------------------------------------------------------- transport
def _wire(tensor: Tensor) -> np.ndarray:
    """A contiguous CPU numpy view of ``tensor``: Ray moves it through the object store without pickling it."""
    return tensor.detach().cpu().contiguous().numpy()


def _tensor(array: np.ndarray, device: torch.device) -> Tensor:
    """``array`` (read-only where it lies in the object store) as a tensor on ``device``, without a copy on CPU;
    nothing writes into tensors of received sessions (a step appends to a copy)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "the given NumPy array is not writable"
        return torch.from_numpy(array).to(device)


def pack_sessions(sessions: Sessions, scene_keys: Sequence[int]) -> dict[str, Any]:
    """``sessions`` as numpy arrays and plain values, its scenes named by ``scene_keys`` (one per scene)."""
    packed: dict[str, Any] = {f.name: _wire(getattr(sessions, f.name)) for f in fields(Sessions)
                              if f.name not in _NOT_TENSORS}
    packed.update(scene_keys=list(scene_keys), group_size=sessions.group_size,
                  failure_reason=list(sessions.failure_reason),
                  state={name: _wire(value) for name, value in sessions.state.items()})
    return packed


def unpack_sessions(packed: dict[str, Any], scenes: list[Scene], device: torch.device | str = "cpu") -> Sessions:
    """The ``Sessions`` of ``pack_sessions``, with ``scenes`` for its scene keys."""
    device = torch.device(device)
    values = {f.name: _tensor(packed[f.name], device) for f in fields(Sessions) if f.name not in _NOT_TENSORS}
    return Sessions(scenes=scenes, group_size=packed["group_size"], failure_reason=list(packed["failure_reason"]),
                    state={name: _tensor(value, device) for name, value in packed["state"].items()}, **values)


def merge_sessions(parts: Sequence[tuple[Tensor, Sessions]], scenes: list[Scene], group_size: int,
                   scene_index: Tensor) -> Sessions:
    """The sessions over ``scenes`` (``scene_index [S]`` into them) whose rows ``rows [n]`` come from each
    ``(rows, part)``: every per-session tensor, list and state entry is scattered back to its rows (parts index
    their own scenes; the state entries all parts have are kept)."""
    S = len(scene_index)

    def gather(values: list[Tensor]) -> Tensor:
        out = values[0].new_empty(S, *values[0].shape[1:])
        for (rows, _), value in zip(parts, values, strict=True):
            out[rows.to(out.device)] = value
        return out

    tensors = {f.name: gather([getattr(part, f.name) for _, part in parts]) for f in fields(Sessions)
               if f.name not in (*_NOT_TENSORS, "scene_index")}
    reasons: list[str | None] = [None] * S
    for rows, part in parts:
        for row, reason in zip(rows.tolist(), part.failure_reason, strict=True):
            reasons[row] = reason
    names = [name for name in parts[0][1].state if all(name in part.state for _, part in parts)]
    return Sessions(scenes=scenes, group_size=group_size, scene_index=scene_index, failure_reason=reasons, state={name: gather([part.state[name] for _, part in parts])
                                                   for name in names}, **tensors)


def session_rows(sessions: Sessions, rows: Tensor) -> tuple[Sessions, Tensor]:
    """The sessions ``rows [n]`` as their own ``Sessions`` over only their scenes, and those scenes' indices
    ``[b]`` into ``sessions.scenes`` (the part's ``scene_index`` indexes them)."""
    scene_ids = torch.unique(sessions.scene_index[rows])  # sorted
    local = torch.searchsorted(scene_ids.to(sessions.scene_index.device), sessions.scene_index[rows])
    values = {f.name: getattr(sessions, f.name)[rows] for f in fields(Sessions)
              if f.name not in (*_NOT_TENSORS, "scene_index")}
    part = Sessions(scenes=[sessions.scenes[int(b)] for b in scene_ids], group_size=sessions.group_size,
                    scene_index=local, failure_reason=[sessions.failure_reason[int(r)] for r in rows],
                    state={name: value[rows] for name, value in sessions.state.items()}, **values)
    return part, scene_ids


def place_scenes(num_scenes: int, num_actors: int) -> list[np.ndarray]:
    """Contiguous, balanced runs of scene indices, one per actor (the first ``num_scenes % num_actors`` one
    longer; none for actors beyond ``num_scenes``): scene-major sessions stay in order actor after actor."""
    return [run for run in np.array_split(np.arange(num_scenes), num_actors) if len(run)]


# ------------------------------------------------------------------------------------------- actor
class SessionsLost(RuntimeError):
    """A step named scenes its actor does not hold: the actor was restarted since its sessions' reset."""


class WorldModelServer:
    """One Ray actor of a pool: a wrapped world model and the scenes of the sessions it serves.

    The sessions themselves travel with every call (the driver keeps them, so they keep their value semantics:
    any older ``Sessions`` can be stepped again, forks are plain copies); the actor keeps the model, with its
    caches (the embedded model's renderers) and its scenes, kept by key between calls (``scene_cache`` of them).
    """

    def __init__(self, class_path: str, init_args: dict[str, Any], rank: int, index: int, num_threads: int,
                 scene_cache: int):
        torch.set_num_threads(num_threads)
        self.model = build_world_model(class_path, init_args)
        self.rank, self.index, self.scene_cache = rank, index, scene_cache
        self.scenes: OrderedDict[int, Scene] = OrderedDict()
        self.device = torch.device(getattr(self.model, "device", "cpu"))

    def describe(self) -> dict[str, Any]:
        """The wrapped model's protocol attributes, and where this actor runs."""
        model = self.model
        return dict(frame_rate=model.frame_rate, chunk_frames=model.chunk_frames, cameras=list(model.cameras),
                    context_frames=model.context_frames, observed_history=model.observed_history,
                    camera=getattr(model, "camera", None), rank=self.rank, index=self.index, pid=os.getpid())

    def _scenes(self, keys: Sequence[int]) -> list[Scene]:
        missing = [key for key in keys if key not in self.scenes]
        if missing:
            raise SessionsLost(f"actor {self.index} of rank {self.rank} holds no scene {missing}: it was restarted "
                               "after its sessions' reset")
        for key in keys:
            self.scenes.move_to_end(key)
        return [self.scenes[key] for key in keys]

    def reset(self, scenes: dict[int, Scene], keys: list[int], start_frames: np.ndarray, group_size: int
              ) -> dict[str, Any]:
        """Open ``group_size`` sessions per scene of ``keys``; ``scenes`` are the ones this actor may not hold."""
        for key, scene in scenes.items():
            self.scenes.setdefault(key, scene)  # a scene already held keeps its object (and its cached renderer)
        chosen = self._scenes(keys)
        sessions = self.model.reset(chosen, _tensor(start_frames, torch.device("cpu")), group_size)
        while len(self.scenes) > max(self.scene_cache, len(keys)):
            self.scenes.popitem(last=False)
        return pack_sessions(sessions, keys)

    def step(self, packed: dict[str, Any], actions: np.ndarray) -> dict[str, Any]:
        """One ``step`` of the packed sessions along ``actions``, packed back."""
        sessions = unpack_sessions(packed, self._scenes(packed["scene_keys"]), self.device)
        result = self.model.step(sessions, _tensor(actions, self.device))
        return dict(frames=_wire(result.frames), executed=_wire(result.executed), is_valid=_wire(result.is_valid),
                    sessions=pack_sessions(result.sessions, packed["scene_keys"]))


# ----------------------------------------------------------------------------------------- the pool
class RayWorldModel(SessionWorldModel):
    """Any ``SessionWorldModel``, served by ``num_actors`` Ray actors (the ``WorldModel`` protocol; paper Sec. 3).

    ``reset`` places the B scenes in contiguous runs across the actors that are up (``place_scenes``), each
    scene's G sessions on one actor, so that ``fork_sessions`` copies stay with their scene
    (``Sessions.state[ACTOR]``). ``step`` sends every actor its sessions and actions at once and gathers frames,
    executed poses and context in session order. Frames and history move as numpy arrays through Ray's object
    store (no pickled copy). Each DDP rank builds its own pool: the actors are owned by the rank's process and
    end with it (docs/world_model.md, "Scaling out").

    Faults: an actor that dies, or does not answer within ``step_timeout_s`` (then it is killed), fails its live
    sessions with a reason (``is_session_failed``, ``failure_reason``, a ``logging`` warning with the count);
    the others go on. Ray restarts the actor, up to ``max_restarts`` times, and the next ``reset`` uses it again
    (after waiting up to ``restart_timeout_s`` for it; an actor past its restarts is left out, and no actor left
    is an error). An actor that dies during ``reset`` has its scenes opened again on another actor.

    Draws: a model whose ``reset`` draws random numbers from one stream (the embedded model's unfaithful
    sessions) would draw per actor, so that placement changed them. With ``driver_state`` the driver keeps one
    instance of the wrapped model, never asked for a frame, whose ``init_state`` draws every reset's state for all
    sessions at once, exactly as the in-process model does; the pool then gives the in-process rollouts.

    Args:
        class_path: the wrapped world model's class (a ``SessionWorldModel``), e.g.
            ``roxdrive.world_model.EmbeddedWorldModel``.
        init_args: its arguments, as in a config (nested ones such as ``camera`` as mappings).
        num_actors: actors in the pool.
        num_cpus: CPUs Ray reserves for each actor (also its torch threads, at least 1).
        num_gpus: GPUs Ray reserves for each actor (a GPU world model: 1, and ``device: cuda`` in ``init_args``).
        step_timeout_s: seconds a ``step`` is waited for (a slower actor is treated as dead).
        restart_timeout_s: seconds a ``reset`` waits for a restarting actor (it is left out of that reset after).
        max_restarts: restarts Ray gives each actor (-1: without limit).
        address: the Ray cluster to join (``"auto"``, ``"ray://host:10001"``, ...); None starts a local Ray bound
            to 127.0.0.1 when none is running in this process (``start_local_ray``).
        driver_state: draw ``init_state`` in the driver (see above); None: for embedded world models (cheap to
            build: no renderer until a frame is drawn), not for others, whose actors then draw their own.
        rank: the DDP rank owning the pool (in the actors' names); None reads ``RANK`` / ``LOCAL_RANK``, else 0.
        scene_cache: scenes each actor keeps between calls (a step names its scenes; reset sends them).
    """

    def __init__(self, class_path: str = "roxdrive.world_model.EmbeddedWorldModel",
                 init_args: dict[str, Any] | None = None, num_actors: int = 2, num_cpus: float = 1.0,
                 num_gpus: float = 0.0, step_timeout_s: float = 600.0,
                 restart_timeout_s: float = 120.0, max_restarts: int = 3,
                 address: str | None = None, driver_state: bool | None = None, rank: int | None = None,
                 scene_cache: int = 256):
        problems = []
        if num_actors < 1:
            problems.append(f"num_actors={num_actors}: must be >= 1")
        if num_cpus < 0 or num_gpus < 0:
            problems.append(f"num_cpus={num_cpus}, num_gpus={num_gpus}: must be >= 0")
        if not step_timeout_s > 0 or not restart_timeout_s > 0:
            problems.append(f"step_timeout_s={step_timeout_s}, restart_timeout_s={restart_timeout_s}: must be > 0")
        if max_restarts < -1:
            problems.append(f"max_restarts={max_restarts}: must be >= -1 (-1: without limit)")
        if scene_cache < 1:
            problems.append(f"scene_cache={scene_cache}: must be >= 1")
        if problems:
            raise ValueError("RayWorldModel: " + "; ".join(problems))
        ray = import_ray()
        if not ray.is_initialized():
            if address is None:
                start_local_ray()
            else:
                ray.init(address=address)
        self.class_path, self.init_args = class_path, dict(init_args or {})
        self.step_timeout_s, self.restart_timeout_s = float(step_timeout_s), float(restart_timeout_s)
        self.max_restarts = int(max_restarts)
        self.rank = int(rank if rank is not None else os.environ.get("RANK", os.environ.get("LOCAL_RANK", 0)))
        self.pool_id = uuid.uuid4().hex[:8]
        server = ray.remote(WorldModelServer)
        self.actors = [server.options(name=f"roxdrive-world-model-r{self.rank}-{i}-{self.pool_id}",
                                      num_cpus=num_cpus, num_gpus=num_gpus, max_restarts=self.max_restarts,
                                      max_task_retries=0)
                       .remote(class_path, self.init_args, self.rank, i, max(1, round(num_cpus)), scene_cache)
                       for i in range(num_actors)]
        self.retired: set[int] = set()  # actors past their restarts
        described = ray.get([actor.describe.remote() for actor in self.actors])
        first = described[0]
        super().__init__(first["frame_rate"], first["chunk_frames"], first["cameras"], first["context_frames"],
                         first["observed_history"])
        if first["camera"] is not None:
            self.camera = first["camera"]
        #: the process id of each actor when it was last seen (a restart changes it)
        self.actor_pids = [d["pid"] for d in described]
        if driver_state is None:
            driver_state = issubclass(_class(class_path), EmbeddedWorldModel)
        self.drawer = build_world_model(class_path, self.init_args) if driver_state else None
        self._scene_keys: OrderedDict[int, tuple[int, Scene]] = OrderedDict()  # id(scene) -> (key, scene)
        self._next_key = 0
        self._scene_cache = scene_cache

    @property
    def generator(self) -> torch.Generator:
        """The driver's generator of the reset draws (with ``driver_state``; the GRPO checkpoint saves it)."""
        if self.drawer is None or not hasattr(self.drawer, "generator"):
            raise AttributeError("this RayWorldModel draws no state in the driver")
        return self.drawer.generator

    def shutdown(self) -> None:
        """End the pool's actors (they also end with the last reference to the pool, or with its process)."""
        ray = import_ray()
        for actor in self.actors:
            ray.kill(actor, no_restart=True)
        self.actors = []

    # ------------------------------------------------------------------ helpers
    def _key(self, scene: Scene) -> int:
        """The pool's key of ``scene`` (the scene object is held while its key is, so ``id`` is not reused)."""
        entry = self._scene_keys.pop(id(scene), None)
        if entry is None or entry[1] is not scene:
            entry = (self._next_key, scene)
            self._next_key += 1
        self._scene_keys[id(scene)] = entry
        while len(self._scene_keys) > self._scene_cache:
            self._scene_keys.popitem(last=False)
        return entry[0]

    def _usable(self) -> list[int]:
        """The actors that answer (a restarting one is waited for up to ``restart_timeout_s``); retires the others."""
        ray = import_ray()
        deadline = time.monotonic() + self.restart_timeout_s
        pending = [i for i in range(len(self.actors)) if i not in self.retired]
        up = []
        while pending:
            refs = {i: self.actors[i].describe.remote() for i in pending}
            ray.wait(list(refs.values()), num_returns=len(refs), timeout=max(deadline - time.monotonic(), 0.0))
            pending = []
            for i, ref in refs.items():
                try:
                    self.actor_pids[i] = ray.get(ref, timeout=0)["pid"]
                    up.append(i)
                except ray.exceptions.ActorDiedError as err:
                    self.retired.add(i)
                    log.warning("Ray world-model actor %d (rank %d) is left out of the pool: %s", i, self.rank,
                                _first_line(err))
                except (ray.exceptions.ActorUnavailableError, ray.exceptions.GetTimeoutError):
                    if time.monotonic() < deadline:
                        pending.append(i)
                    else:
                        log.warning("Ray world-model actor %d (rank %d) did not come back within %.0f s; left out of "
                                    "this reset", i, self.rank, self.restart_timeout_s)
            if pending:
                time.sleep(0.05)
        if not up:
            raise RuntimeError(f"RayWorldModel: none of the {len(self.actors)} actors of rank {self.rank} is up "
                               f"(retired: {sorted(self.retired)}); raise max_restarts or check the actors' logs")
        return sorted(up)

    # ------------------------------------------------------------------ protocol
    def reset(self, scenes: list[Scene], start_frames: Tensor, group_size: int) -> Sessions:
        """Open ``group_size`` sessions per scene on the actors (each scene's group on one actor)."""
        ray = import_ray()
        start_frames = torch.as_tensor(start_frames, dtype=torch.long).reshape(-1)
        if len(scenes) == 0 or start_frames.shape != (len(scenes),):
            raise ValueError(f"start_frames must have shape [B={len(scenes)}] (one per scene, B >= 1), "
                             f"got {list(start_frames.shape)}")
        if group_size < 1:
            raise ValueError(f"group_size={group_size}: must be >= 1")
        keys = [self._key(scene) for scene in scenes]
        usable = self._usable()
        todo = place_scenes(len(scenes), len(usable))
        parts: list[tuple[Tensor, Sessions]] = []
        G = group_size
        for _attempt in range(2):
            refs = {}
            for actor, run in zip(usable, todo, strict=False):
                chosen = [keys[b] for b in run]
                refs[actor] = (run, self.actors[actor].reset.remote({keys[b]: scenes[b] for b in run}, chosen,
                                                                    start_frames[torch.as_tensor(run)].numpy(), G))
            failed = []
            for actor, (run, ref) in refs.items():
                try:
                    packed = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    raise err.as_instanceof_cause() from None
                except ray.exceptions.RayError as err:
                    log.warning("Ray world-model actor %d (rank %d) failed at reset (%s); its %d scenes are opened "
                                "on another actor", actor, self.rank, _first_line(err), len(run))
                    failed.append(run)
                    continue
                part = unpack_sessions(packed, [scenes[b] for b in run])
                part.state[ACTOR] = torch.full((len(part),), actor, dtype=torch.long)
                parts.append(((torch.as_tensor(run)[:, None] * G + torch.arange(G)).flatten(), part))
            if not failed:
                break
            usable = self._usable()
            todo = [np.concatenate(failed)]
        else:
            raise RuntimeError(f"RayWorldModel: scenes {[scenes[int(b)].scene_id for run in todo for b in run]} "
                               "could not be opened on any actor")
        sessions = merge_sessions(parts, list(scenes), G, torch.arange(len(scenes)).repeat_interleave(G))
        if self.drawer is not None:
            sessions.state.update(self.drawer.init_state(sessions))
        return sessions

    def step(self, sessions: Sessions, actions: Tensor) -> StepResult:
        """Advance every live session by one chunk on its actor; a lost actor fails its live sessions."""
        ray = import_ray()
        S, chunk = len(sessions), self.chunk_frames
        if actions.dim() != 3 or actions.shape[0] != S or actions.shape[-1] != 3 or actions.shape[1] < chunk:
            raise ValueError(f"actions must have shape [S={S}, n >= chunk_frames={chunk}, 3], "
                             f"got {tuple(actions.shape)}")
        if ACTOR not in sessions.state:
            raise ValueError("these sessions were not opened by a RayWorldModel (no state entry 'ray_actor')")
        actions = actions.detach().cpu().double()
        placed = sessions.state[ACTOR]
        calls: dict[int, tuple[Tensor, Sessions, Tensor, Any]] = {}
        for actor in torch.unique(placed).tolist():
            rows = torch.nonzero(placed == actor).flatten()
            part, scene_ids = session_rows(sessions, rows)
            ref = None  # no call for an actor with no live session: it would not advance them
            if actor not in self.retired and bool(part.is_live.any()):
                packed = pack_sessions(part, [self._key(sessions.scenes[int(b)]) for b in scene_ids])
                ref = self.actors[actor].step.remote(packed, _wire(actions[rows]))
            calls[actor] = (rows, part, scene_ids, ref)
        refs = [ref for *_, ref in calls.values() if ref is not None]
        ray.wait(refs, num_returns=len(refs), timeout=self.step_timeout_s)
        frames = torch.zeros(S, chunk, *sessions.history.shape[2:])
        executed = torch.full((S, chunk, 3), torch.nan, dtype=torch.float64)
        is_valid = torch.zeros(S, dtype=torch.bool)
        parts = []
        for actor, (rows, part, scene_ids, ref) in calls.items():
            problem = None
            if ref is None and bool(part.is_live.any()):
                problem = "its Ray actor is past its restarts"
            elif ref is not None:
                try:
                    out = ray.get(ref, timeout=0)
                except ray.exceptions.GetTimeoutError:
                    ray.kill(self.actors[actor], no_restart=False)
                    problem = f"its Ray actor did not answer within step_timeout_s={self.step_timeout_s:g} s (killed)"
                except ray.exceptions.RayTaskError as err:
                    if not isinstance(err.cause, SessionsLost):
                        raise err.as_instanceof_cause() from None
                    problem = f"its Ray actor was restarted after the reset ({err.cause})"
                except ray.exceptions.RayError as err:
                    problem = f"its Ray actor died during the step ({_first_line(err)})"
            if ref is not None and problem is None:
                frames[rows] = _tensor(out["frames"], frames.device)
                executed[rows] = _tensor(out["executed"], executed.device)
                is_valid[rows] = _tensor(out["is_valid"], is_valid.device)
                stepped = unpack_sessions(out["sessions"], part.scenes)
            else:
                stepped = self._lost(part, problem, actor)
            stepped.scene_index = scene_ids[stepped.scene_index]
            parts.append((rows, stepped))
        return StepResult(frames=frames, executed=executed, is_valid=is_valid,
                          sessions=merge_sessions(parts, sessions.scenes, sessions.group_size,
                                                  sessions.scene_index))

    def _lost(self, part: Sessions, problem: str | None, actor: int) -> Sessions:
        """``part`` after a step its actor did not serve: as ``SessionWorldModel.step`` leaves sessions that do
        not advance (the executed chunk NaN, the front video's chunk zeros); with a ``problem``, its live sessions
        failed for it (an actor with no live session is not called: ``problem`` None)."""
        live = part.is_live
        reasons = [problem if bool(is_live) else reason for is_live, reason in zip(live, part.failure_reason,
                                                                                    strict=True)]
        if problem is not None:
            log.warning("Ray world-model actor %d (rank %d): %s; %d live sessions of scenes %s failed", actor,
                        self.rank, problem, int(live.sum()), sorted({s.scene_id for s in part.scenes}))
        n, chunk = len(part), self.chunk_frames
        video = part.front_video
        if self.observed_history is None:
            video = torch.cat([video, video.new_zeros(n, chunk, *video.shape[2:])], dim=1)
        nan = torch.full((n, chunk, 3), torch.nan, dtype=part.executed.dtype)
        return replace(part, executed=torch.cat([part.executed, nan], dim=1), front_video=video,
                       is_session_failed=part.is_session_failed | live, failure_reason=reasons)


def _class(class_path: str) -> type:
    module, _, name = class_path.rpartition(".")
    return getattr(__import__(module, fromlist=[name]), name)


def _first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0] if text else ''}"


# ------------------------------------------------------------------------------------ stand-in model
class FixedLatencyWorldModel(SessionWorldModel):
    """A world model of known cost for measuring a pool: ``generate`` sleeps ``latency_s`` per scene among its
    sessions (a video model whose forward pass generates one scene's session group, so B scenes cost B passes
    in one process and B / N on N actors) and returns constant frames (``fill``); ``observe`` returns them too.
    Not a driving world model: the frames show nothing.

    Args:
        latency_s: seconds per scene and chunk (0: the pool's own cost alone).
        height, width: frame size (pixels); fill: the frames' value in [0, 1].
        chunk_frames, context_frames, observed_history: see ``SessionWorldModel``.
    """

    def __init__(self, latency_s: float = 0.1, height: int = 64, width: int = 128, fill: float = 0.5,
                 chunk_frames: int = 12, context_frames: int = 9, observed_history: tuple[int, int] | None = None):
        super().__init__(12.0, chunk_frames, ("front",), context_frames, observed_history)
        if latency_s < 0 or height < 1 or width < 1 or not 0.0 <= fill <= 1.0:
            raise ValueError(f"FixedLatencyWorldModel: latency_s={latency_s} must be >= 0, height={height} and "
                             f"width={width} >= 1, fill={fill} in [0, 1]")
        self.latency_s, self.height, self.width, self.fill = float(latency_s), int(height), int(width), float(fill)

    def observe(self, scene: Scene, frames: Tensor) -> Tensor:
        return torch.full((len(frames), 1, 3, self.height, self.width), self.fill)

    def generate(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor) -> Tensor:
        if self.latency_s:
            time.sleep(self.latency_s * len(torch.unique(sessions.scene_index[index])))
        return torch.full((len(index), self.chunk_frames, 1, 3, self.height, self.width), self.fill)
