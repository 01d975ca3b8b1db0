"""World-model sessions served by a pool of Ray actors (docs/world_model.md, "Scaling out").

Paper Sec. 3 and App. B: the same frozen, chunk-wise world model and its G sessions per scene, stepped on remote
actors instead of in the training process.

* ``RayWorldModel`` satisfies the ``WorldModel`` protocol for any ``SessionWorldModel`` given by ``class_path`` /
  ``init_args``: the sessions' bookkeeping stays in the trainer's process (the same code as in-process), the
  model's hooks run on the actors. ``reset`` places the scenes across the actors (a scene's whole session group
  on one actor, so forks of it stay there); ``step`` sends every actor the live sessions of its scenes and their
  commanded chunks at once, and gathers the frames in session order.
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
from roxdrive.world_model import HISTORY_DRAWN, VIDEO_CLAIMED, EmbeddedWorldModel, Sessions, SessionWorldModel

log = logging.getLogger(__name__)

#: ``Sessions.state`` entry ``[S]`` long of a ``RayWorldModel``'s sessions: the pool actor serving the session's
#: scene (copied with the session by ``fork_sessions``, so forks are stepped where their scene lives).
ACTOR = "ray_actor"
#: ``Sessions.state`` entries of the bookkeeping (not the model's): a step does not send them back.
BOOKKEEPING = (ACTOR, VIDEO_CLAIMED, HISTORY_DRAWN)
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


def _tensor(array: np.ndarray, device: torch.device | str = "cpu") -> Tensor:
    """``array`` (read-only where it lies in the object store) as a tensor on ``device``, without a copy on CPU;
    nothing writes into the received tensors."""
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
    values = {f.name: _tensor(packed[f.name], device) for f in fields(Sessions) if f.name not in _NOT_TENSORS}
    return Sessions(scenes=scenes, group_size=packed["group_size"], failure_reason=list(packed["failure_reason"]),
                    state={name: _tensor(value, device) for name, value in packed["state"].items()}, **values)


def session_rows(sessions: Sessions, rows: Tensor, video: bool = True, history: bool = True
                 ) -> tuple[Sessions, Tensor]:
    """The sessions ``rows [n]`` as their own ``Sessions`` over only their scenes, and those scenes' indices
    ``[b]`` into ``sessions.scenes`` (the part's ``scene_index`` indexes them). ``video=False`` leaves the front
    video out (``[n, 0, 3, H, W]``), ``history=False`` the history (``[n, 0, C, 3, H, W]``). Consecutive rows
    (a run of scenes) are views, not copies."""
    run = len(rows) > 0 and bool((rows == rows[0] + torch.arange(len(rows), device=rows.device)).all())
    pick = slice(int(rows[0]), int(rows[0]) + len(rows)) if run else rows
    scene_ids = torch.unique(sessions.scene_index[pick])  # sorted
    local = torch.searchsorted(scene_ids, sessions.scene_index[pick])
    values = {f.name: getattr(sessions, f.name)[pick] for f in fields(Sessions)
              if f.name not in (*_NOT_TENSORS, "scene_index", "front_video", "history")}
    part = Sessions(scenes=[sessions.scenes[int(b)] for b in scene_ids], group_size=sessions.group_size,
                    scene_index=local, failure_reason=[sessions.failure_reason[int(r)] for r in rows],
                    state={name: value[pick] for name, value in sessions.state.items()},
                    front_video=sessions.front_video[pick] if video else sessions.front_video[pick, :0],
                    history=sessions.history[pick] if history else sessions.history[pick, :0], **values)
    return part, scene_ids


def place_scenes(num_scenes: int, num_actors: int) -> list[np.ndarray]:
    """Contiguous, balanced runs of scene indices, one per actor (the first ``num_scenes % num_actors`` one
    longer; none for actors beyond ``num_scenes``)."""
    return [run for run in np.array_split(np.arange(num_scenes), num_actors) if len(run)]


# ------------------------------------------------------------------------------------------- actor
class SessionsLost(RuntimeError):
    """A call named scenes its actor does not hold: the actor was restarted since its sessions' reset."""


class WorldModelServer:
    """One Ray actor of a pool: a wrapped world model and the scenes of the sessions it serves.

    It runs the wrapped model's hooks (``observe``, ``init_state``, and ``generate`` under the model's own failure
    isolation) on the sessions each call carries; the scenes are sent once, at reset, and named by key after that
    (``scene_cache`` of them are kept, least recently used first out), so the model's caches (the embedded model's
    renderers) serve every step.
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
                    camera=getattr(model, "camera", None), reads_history=model.reads_history, rank=self.rank,
                    index=self.index, pid=os.getpid())

    def _scenes(self, keys: Sequence[int]) -> list[Scene]:
        missing = sorted({key for key in keys if key not in self.scenes})
        if missing:
            raise SessionsLost(f"actor {self.index} of rank {self.rank} holds no scene {missing}: it was restarted "
                               "after its sessions' reset")
        for key in keys:
            self.scenes.move_to_end(key)
        return [self.scenes[key] for key in keys]

    def observe(self, scenes: dict[int, Scene], keys: list[int], frames: list[np.ndarray]) -> list[np.ndarray]:
        """The observed log frames of each scene of ``keys`` at its ``frames``; ``scenes``, the ones it was not sent
        before, are kept (a scene already held keeps its object, and so its cached renderer)."""
        for key, scene in scenes.items():
            self.scenes.setdefault(key, scene)
        chosen = self._scenes(keys)
        while len(self.scenes) > max(self.scene_cache, len(set(keys))):
            self.scenes.popitem(last=False)
        return [_wire(self.model.observe(scene, _tensor(t))) for scene, t in zip(chosen, frames, strict=True)]

    def init_state(self, packed: dict[str, Any]) -> dict[str, np.ndarray]:
        """The wrapped model's ``init_state`` of the packed sessions."""
        sessions = unpack_sessions(packed, self._scenes(packed["scene_keys"]), self.device)
        return {name: _wire(value) for name, value in self.model.init_state(sessions).items()}

    def generate(self, packed: dict[str, Any], commanded: np.ndarray, frames: np.ndarray) -> dict[str, Any]:
        """The next chunk of every packed session, under the wrapped model's failure isolation: the drawn frames
        (``draw_mask``) ``[n, drawn, C, 3, H, W]``, the ``(row, reason)`` failures and the model's state entries
        after the call (a model may write its sessions' state in ``generate``)."""
        sessions = unpack_sessions(packed, self._scenes(packed["scene_keys"]), self.device)
        sessions.state = {name: value.clone() for name, value in sessions.state.items()}  # writable
        out, failures = self.model._generate_isolated(sessions, torch.arange(len(sessions), device=self.device),
                                                      _tensor(commanded, self.device), _tensor(frames, self.device))
        drawn = out if bool(self.model.draw_mask.all()) else out[:, self.model.draw_mask.to(out.device)]
        return dict(frames=_wire(drawn), failures=failures,
                    state={name: _wire(value) for name, value in sessions.state.items() if name not in BOOKKEEPING})


# ----------------------------------------------------------------------------------------- the pool
class RayWorldModel(SessionWorldModel):
    """Any ``SessionWorldModel``, served by ``num_actors`` Ray actors (the ``WorldModel`` protocol; paper Sec. 3).

    The sessions' bookkeeping (``SessionWorldModel.reset`` / ``step``: context, history, front video, failure
    accounting) runs here, in the trainer's process, on the same code as in-process; the model's hooks run on the
    actors. ``reset`` places the B scenes in contiguous runs across the actors that are up (``place_scenes``), each
    scene's G sessions on one actor, which observes its logged frames (``Sessions.state[ACTOR]``; ``fork_sessions``
    copies it, so a scene's forks are generated where it lives). ``step`` sends every actor the live sessions of
    its scenes (without the front video, and without the history if the model does not read it:
    ``reads_history``) and their commanded chunks at once, and gathers the drawn frames in session order. Frames and history move as numpy arrays through Ray's object store (no pickled copy). Each DDP
    rank builds its own pool: its actors are owned by the rank's process and end with it (docs/world_model.md,
    "Scaling out").

    Faults: an actor that dies, or does not answer a step within ``step_timeout_s`` (it is then killed), fails its
    live sessions with a reason through the sessions' failure accounting (``is_session_failed``,
    ``failure_reason``, the per-session warning, and one per actor with the count); the others go on. Ray restarts
    the actor, up to ``max_restarts`` times, and the next ``reset`` uses it again (waiting up to
    ``restart_timeout_s`` for it); an actor past its restarts is left out, and no actor left is an error. An actor
    that dies during ``reset`` has its scenes observed on another actor.

    Draws: a model whose ``init_state`` draws from one stream across resets (the embedded model's unfaithful
    sessions) would draw per actor, so that placement changed the draws. With ``driver_state`` one instance of
    the wrapped model in this process, never asked for a frame, draws every reset's state for all sessions at
    once, as the in-process model does; the pool then gives the in-process rollouts.

    Args:
        class_path: the wrapped world model's class (a ``SessionWorldModel``), e.g.
            ``roxdrive.world_model.EmbeddedWorldModel``.
        init_args: its arguments, as in a config (nested ones such as ``camera`` as mappings).
        num_actors: actors in the pool.
        num_cpus: CPUs Ray reserves for each actor (also its torch threads, at least 1).
        num_gpus: GPUs Ray reserves for each actor (a GPU world model: 1, and ``device: cuda`` in ``init_args``).
        step_timeout_s: seconds a step's actors are waited for (a slower actor is treated as dead).
        restart_timeout_s: seconds a ``reset`` waits for a restarting actor (then it is left out of that reset).
        max_restarts: restarts Ray gives each actor (-1: without limit).
        address: the Ray cluster to join (``"auto"``, ``"ray://host:10001"``, ...); None starts a local Ray bound
            to 127.0.0.1 when none is running in this process (``start_local_ray``).
        driver_state: draw ``init_state`` in this process (see above); None: for embedded world models (cheap to
            build: no renderer until a frame is drawn), not for others, whose actors then draw their own.
        rank: the DDP rank owning the pool (in the actors' names); None reads ``RANK`` / ``LOCAL_RANK``, else 0.
        scene_cache: scenes each actor keeps between calls.
    """

    def __init__(self, class_path: str = "roxdrive.world_model.EmbeddedWorldModel",
                 init_args: dict[str, Any] | None = None, num_actors: int = 2, num_cpus: float = 1.0,
                 num_gpus: float = 0.0, step_timeout_s: float = 600.0, restart_timeout_s: float = 120.0,
                 max_restarts: int = 3, address: str | None = None, driver_state: bool | None = None,
                 rank: int | None = None, scene_cache: int = 256):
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
        self._lost_actor = True  # an actor may be restarting: the next reset asks every actor first
        described = ray.get([actor.describe.remote() for actor in self.actors])
        first = described[0]
        super().__init__(first["frame_rate"], first["chunk_frames"], first["cameras"], first["context_frames"],
                         first["observed_history"])
        if first["camera"] is not None:
            self.camera = first["camera"]
        self.reads_history = first["reads_history"]
        #: the process id of each actor when it was last seen (a restart changes it)
        self.actor_pids = [d["pid"] for d in described]
        if driver_state is None:
            driver_state = issubclass(_class(class_path), EmbeddedWorldModel)
        self.drawer = build_world_model(class_path, self.init_args) if driver_state else None
        self._scene_keys: OrderedDict[int, tuple[int, Scene]] = OrderedDict()  # id(scene) -> (key, scene)
        self._held: list[set[int]] = [set() for _ in self.actors]  # the scene keys each actor was sent
        self._next_key = 0
        self._scene_cache = scene_cache
        self._batch: tuple[list[Scene], Tensor] | None = None  # the reset in progress: its scenes and starts
        self._observed: list[tuple[Scene, Tensor]] = []  # its observed frames, scene by scene
        self._placement = torch.zeros(0, dtype=torch.long)  # [B] its actor of each scene

    @property
    def generator(self) -> torch.Generator:
        """The generator of the reset draws in this process (``driver_state``; the GRPO checkpoint saves it)."""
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
        """The actors that answer (a restarting one is waited for up to ``restart_timeout_s``); retires those
        past their restarts."""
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

    def _rows_by_actor(self, sessions: Sessions, index: Tensor) -> dict[int, Tensor]:
        """Positions into ``index [n]`` of each actor's sessions."""
        if ACTOR not in sessions.state:
            raise ValueError("these sessions were not opened by a RayWorldModel (no state entry 'ray_actor')")
        placed = sessions.state[ACTOR][index]
        return {int(a): torch.nonzero(placed == a).flatten() for a in torch.unique(placed)}

    def _observe_all(self, scenes: list[Scene], start_frames: Tensor) -> list[tuple[Scene, Tensor]]:
        """The observed log frames of every scene of a reset, each run of scenes on its actor, all at once; sets
        ``_placement``. After an actor was lost, every actor is asked first (``_usable``: a restarting one is
        waited for). A scene goes to an actor only once (``_held``); an actor that fails has its scenes observed on
        another, one restarted since it was sent them gets them again."""
        ray = import_ray()
        keys = [self._key(scene) for scene in scenes]
        frames = [self.observed_log_frames(int(t)).numpy() for t in start_frames]
        usable = self._usable() if self._lost_actor else [i for i in range(len(self.actors)) if i not in self.retired]
        self._lost_actor = False
        todo = list(zip(usable, place_scenes(len(scenes), len(usable)), strict=False))
        observed: dict[int, Tensor] = {}
        placement = torch.zeros(len(scenes), dtype=torch.long)
        for _attempt in range(3):
            refs = []
            for actor, run in todo:
                new = {keys[b]: scenes[b] for b in run if keys[b] not in self._held[actor]}
                refs.append((actor, run, self.actors[actor].observe.remote(new, [keys[b] for b in run],
                                                                           [frames[b] for b in run])))
            again, failed = [], []
            for actor, run, ref in refs:
                try:
                    arrays = ray.get(ref)
                except ray.exceptions.RayTaskError as err:
                    if not isinstance(err.cause, SessionsLost):
                        raise err.as_instanceof_cause() from None
                    self._held[actor].clear()  # restarted since: send it the scenes again
                    again.append((actor, run))
                    continue
                except ray.exceptions.RayError as err:
                    log.warning("Ray world-model actor %d (rank %d) failed at reset (%s); its %d scenes go to another "
                                "actor", actor, self.rank, _first_line(err), len(run))
                    self._held[actor].clear()
                    self._lost_actor = True
                    failed.append(run)
                    continue
                if len(self._held[actor]) > 2 * self._scene_cache:  # keys of scenes it has let go of
                    self._held[actor].clear()
                self._held[actor].update(keys[b] for b in run)
                for b, array in zip(run.tolist(), arrays, strict=True):
                    observed[b] = _tensor(array)
                    placement[b] = actor
            if not again and not failed:
                break
            todo = again + (list(zip(self._usable(), [np.concatenate(failed)], strict=False)) if failed else [])
        else:
            raise RuntimeError(f"RayWorldModel: scenes {[scenes[int(b)].scene_id for _, run in todo for b in run]} "
                               "could not be observed on any actor")
        self._placement = placement
        return [(scene, observed[b]) for b, scene in enumerate(scenes)]

    # ------------------------------------------------------------------ hooks, served by the actors
    def reset(self, scenes: list[Scene], start_frames: Tensor, group_size: int) -> Sessions:
        """``SessionWorldModel.reset``, the scenes' logged frames observed on their actors (all at once)."""
        self._batch = (list(scenes), torch.as_tensor(start_frames, dtype=torch.long).reshape(-1))
        self._observed = []
        try:
            return super().reset(scenes, start_frames, group_size)
        finally:
            self._batch, self._observed = None, []

    def observe(self, scene: Scene, frames: Tensor) -> Tensor:
        if self._batch is None:
            raise RuntimeError("RayWorldModel.observe is called by its reset only")
        if not self._observed:  # the reset's first scene: observe them all (its arguments are checked by now)
            self._observed = self._observe_all(*self._batch)
        expected, observed = self._observed.pop(0)
        if expected is not scene:
            raise RuntimeError("RayWorldModel.observe: the reset asked for the scenes in another order")
        return observed

    def init_state(self, sessions: Sessions) -> dict[str, Tensor]:
        """Where each session lives (``ACTOR``) and the wrapped model's state: drawn here (``driver_state``) or on
        each session's actor."""
        state = {ACTOR: self._placement[sessions.scene_index]}
        if self.drawer is not None:
            return {**self.drawer.init_state(sessions), **state}
        ray = import_ray()
        calls = []
        for rows in self._rows_by_actor(replace(sessions, state=state), torch.arange(len(sessions))).values():
            part, scene_ids = session_rows(sessions, rows, video=False)
            keys = [self._key(sessions.scenes[int(b)]) for b in scene_ids]
            calls.append((rows, self.actors[int(state[ACTOR][rows[0]])].init_state.remote(pack_sessions(part, keys))))
        for rows, ref in calls:
            for name, array in ray.get(ref).items():
                value = _tensor(array)
                if name not in state:
                    state[name] = value.new_zeros(len(sessions), *value.shape[1:])
                state[name][rows] = value
        return state

    def _generate_isolated(self, sessions: Sessions, index: Tensor, commanded: Tensor, frames: Tensor
                           ) -> tuple[Tensor, list[tuple[int, str]]]:
        """The frames of ``index``'s sessions, each actor generating its own under the wrapped model's failure
        isolation, all at once; an actor lost (dead, restarted since the reset, past ``step_timeout_s``) fails
        its sessions."""
        ray = import_ray()
        calls = {}
        for actor, pos in self._rows_by_actor(sessions, index).items():
            if actor in self.retired:
                calls[actor] = (pos, None)
                continue
            part, scene_ids = session_rows(sessions, index[pos], video=False, history=self.reads_history)
            packed = pack_sessions(part, [self._key(sessions.scenes[int(b)]) for b in scene_ids])
            calls[actor] = (pos, self.actors[actor].generate.remote(packed, _wire(commanded[pos]), _wire(frames[pos])))
        refs = [ref for _, ref in calls.values() if ref is not None]
        if refs:
            ray.wait(refs, num_returns=len(refs), timeout=self.step_timeout_s)
        like = sessions.history
        out = torch.empty(len(index), self.chunk_frames, *like.shape[2:], device=like.device)  # undrawn: unset
        drawn = self._drawn_frames
        failures: list[tuple[int, str]] = []
        for actor, (pos, ref) in calls.items():
            problem = "its Ray actor is past its restarts" if ref is None else None
            if ref is not None:
                try:
                    result = ray.get(ref, timeout=0)
                except ray.exceptions.GetTimeoutError:
                    ray.kill(self.actors[actor], no_restart=False)
                    problem = f"its Ray actor did not answer within step_timeout_s={self.step_timeout_s:g} s (killed)"
                except ray.exceptions.RayTaskError as err:
                    if not isinstance(err.cause, SessionsLost):
                        raise err.as_instanceof_cause() from None
                    problem = f"its Ray actor was restarted after the reset ({err.cause})"
                except ray.exceptions.RayError as err:
                    problem = f"its Ray actor died during the step ({_first_line(err)})"
            rows = index[pos]
            pos = pos.to(out.device)
            if problem is None:
                got = _tensor(result["frames"], like.device)  # [n, drawn, C, 3, H, W]: one copy, of drawn frames
                for j, p in enumerate(drawn):
                    out[:, p].index_copy_(0, pos, got[:, j])
                for name, value in result["state"].items():  # what the model wrote, as it would in-process
                    sessions.state[name].index_copy_(0, rows.to(sessions.state[name].device), _tensor(value))
                failures += [(int(rows[j]), reason) for j, reason in result["failures"]]
            else:
                self._lost_actor = True
                log.warning("Ray world-model actor %d (rank %d): %s; %d live sessions of scenes %s failed", actor,
                            self.rank, problem, len(rows), sorted({sessions.scene_id[int(s)] for s in rows}))
                out.index_fill_(0, pos, 0.0)  # as SessionWorldModel leaves a failed session's frames
                failures += [(int(s), problem) for s in rows]
        return out, failures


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

    reads_history = False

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
        out = torch.empty(len(index), self.chunk_frames, 1, 3, self.height, self.width)
        out[:, self.draw_mask] = self.fill  # the frames it must draw (all of them without observed_history)
        return out
