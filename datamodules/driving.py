"""DrivingDataModule: one LightningDataModule for every stage, every source and every task window."""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import lightning.pytorch as pl
import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset, DistributedSampler, IterableDataset, get_worker_info

from roxdrive.batches import ClosedLoopBatch, ImitationBatch, InverseDynamicsBatch
from roxdrive.geometry import (
    ego_speed_accel,
    global_to_ego_xyyaw,
    poses_to_tokens,
    se2_tokens_from_xyyaw,
    xyyaw_to_tokens,
)
from roxdrive.render import CameraConfig, SceneRenderer
from roxdrive.scenes import IndexEntry, Scene, SceneError, SceneIndex

log = logging.getLogger(__name__)

Task = Literal["imitation", "inverse_dynamics", "closed_loop"]
#: streamed training scenes a DataModule keeps for hard-scene revision (``DrivingDataModule.streamed_scene``)
STREAM_SCENES_KEPT = 16


# --------------------------------------------------------------------------------------------- sources
def _prepare_synthetic(root: Path, num_scenes: int, seed: int, duration_s: float,
                       split_fractions: tuple[float, float, float]) -> None:
    """Generate the embedded synthetic dataset into ``root`` unless it is already there; a folder there that holds
    other scenes (another generator seed, scene count or split) is a ``SceneError`` that says so."""
    from roxdrive.scenes.synthetic import generate_dataset, generated_mismatch, summarize

    if (root / "index.json").is_file():
        problem = generated_mismatch(SceneIndex(root), seed, num_scenes, split_fractions)
        if problem is not None:
            raise SceneError(f"{root}: synthetic_seed / synthetic_scenes: this folder is not the config's dataset: "
                             f"{problem}; point root at another folder, or delete this one to generate it again")
        return

    log.info("generating %d synthetic scenes (seed %d) into %s", num_scenes, seed, root)
    generate_dataset(root, num_scenes=num_scenes, seed=seed, duration_s=duration_s, split_fractions=split_fractions)
    log.info("%s", summarize(root))


def _prepare_converted(root: Path, hint: str) -> None:
    if not (root / "index.json").is_file():
        raise SceneError(f"{root}: file: no converted scenes here (no index.json); {hint}")


#: the plug-in point for data sources: each prepares ``root`` (generate, check, convert) in
#: ``prepare_data``; afterwards every source is read through the canonical scene format.
SOURCES: dict[str, Callable[..., None]] = {
    "synthetic": lambda root, dm: _prepare_synthetic(root, dm.synthetic_scenes, dm.synthetic_seed,
                                                     dm.synthetic_duration_s, dm.synthetic_split_fractions),
    "scenes": lambda root, dm: _prepare_converted(root, "write scenes with roxdrive.scenes.write_scene and run "
                                                  "`python -m roxdrive.scenes index DIR`"),
    "nuscenes": lambda root, dm: _prepare_converted(root, "run `python -m roxdrive.scenes convert-nuscenes "
                                                    f"--dataroot <nuScenes> --out {root}` first"),
}


# ------------------------------------------------------------------------------------------ scene store
def render_logged(renderer: SceneRenderer, frames: np.ndarray) -> torch.Tensor:
    """``[len(frames), 3, H, W]`` front frames of ``renderer``'s scene at its logged ego poses of ``frames``."""
    xyyaw = torch.as_tensor(renderer.scene.ego_xyyaw()[frames], dtype=torch.float64)
    return renderer.front(xyyaw, torch.as_tensor(frames, dtype=torch.long))


class SceneStore:
    """Lazy, per-process access to the scenes of one dataset folder with a small LRU cache.

    Each DataLoader worker holds its own store (it is created lazily after the fork), so no scene is
    loaded in the main process and no scene is read twice while it stays in the cache.
    """

    def __init__(self, root: str | Path, camera: CameraConfig, cache_size: int = 16, cache_frames: bool = False):
        self.root = Path(root)
        self.index = SceneIndex(self.root)
        self.camera = camera
        self.cache_size = cache_size
        self.cache_frames = cache_frames
        self._cache: OrderedDict[str, dict] = OrderedDict()

    def _slot(self, entry: IndexEntry) -> dict:
        slot = self._cache.pop(entry.file, None) or {"scene": self.index.read(entry)}
        self._cache[entry.file] = slot
        while len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return slot

    def scene(self, entry: IndexEntry) -> Scene:
        return self._slot(entry)["scene"]

    def front_frames(self, entry: IndexEntry, frames: np.ndarray, camera: str) -> torch.Tensor:
        """``[len(frames), 3, H, W]`` frames of ``camera``: the scene's images, or rendered when it has none."""
        slot = self._slot(entry)
        scene = slot["scene"]
        if scene.has_cameras and camera in scene.camera_name.tolist():
            c = scene.camera_name.tolist().index(camera)
            return torch.stack([self._load_image(scene.camera_image[c, t]) for t in frames])
        if camera != "front":
            raise SceneError(f"scene {scene.scene_id} has no camera images; only the rendered 'front' camera is "
                             f"available, but {camera!r} was asked for (set data.cameras: [front])")
        if "renderer" not in slot:
            slot["renderer"] = SceneRenderer(scene, self.camera)
        if not self.cache_frames:
            return self._render(slot, frames)
        # a rendered frame depends only on (scene, frame, camera), so keeping it is exact
        done = slot.setdefault("frames", {})
        missing = sorted({int(t) for t in frames} - done.keys())
        if missing:
            done.update(zip(missing, self._render(slot, np.asarray(missing)), strict=True))
        return torch.stack([done[int(t)] for t in frames])

    def front_frames_at(self, entry: IndexEntry, xyyaw: torch.Tensor, frames: np.ndarray) -> torch.Tensor:
        """``[len(frames), 3, H, W]`` rendered front frames of the scene seen from global poses ``xyyaw [N, 3]`` (any
        path, not only the log's; never cached), the agents of scene frame ``frames [N]``."""
        slot = self._slot(entry)
        if "renderer" not in slot:
            slot["renderer"] = SceneRenderer(slot["scene"], self.camera)
        return slot["renderer"].front(xyyaw.double(), torch.as_tensor(frames, dtype=torch.long))

    def _render(self, slot: dict, frames: np.ndarray) -> torch.Tensor:
        return render_logged(slot["renderer"], frames)

    def _load_image(self, rel: str) -> torch.Tensor:
        path = self.root / str(rel)
        try:
            with Image.open(path) as img:
                img = img.convert("RGB").resize((self.camera.width, self.camera.height), Image.BILINEAR)
                arr = np.asarray(img, dtype=np.float32) / 255.0
        except OSError as err:
            raise SceneError(f"{path}: camera_image: cannot read image ({err})") from err
        return torch.from_numpy(arr).permute(2, 0, 1).contiguous()


# ---------------------------------------------------------------------------------------------- windows
@dataclass(frozen=True)
class WindowSpec:
    """Frames a task window needs before and after its anchor frame t (the frame "now")."""

    before: int
    after: int
    stride: int


def window_starts(num_frames: int, spec: WindowSpec, one_per_scene: bool) -> list[int]:
    """Anchor frames t with ``t - before >= 0`` and ``t + after <= num_frames - 1``."""
    first, last = spec.before, num_frames - 1 - spec.after
    if last < first:
        return []
    return [first] if one_per_scene else list(range(first, last + 1, spec.stride))


class SceneGroupedSampler(DistributedSampler):
    """Shuffled training order that keeps each worker's scene cache warm, sharded over DDP ranks.

    Every epoch (seeded by ``seed`` and ``set_epoch``, identically on every rank) shuffles the scenes,
    cuts them into groups of ``group_scenes`` and emits each group's windows, shuffled together, before
    the next group's. A worker whose cache holds a group then builds each scene (and its renderer) about
    once per epoch rather than once per sample, while a batch still mixes up to ``group_scenes`` scenes.
    Rank r takes every ``num_replicas``-th index of the order, padded by wrapping to equal length as in
    ``DistributedSampler`` (which this is, so Lightning leaves it in place instead of wrapping it).

    Args:
        window_scene: scene number of each window (dataset index -> scene).
        group_scenes: scenes per group (>= 1).
        seed: base seed; the epoch's order depends only on (seed, epoch).
        num_replicas, rank: DDP world size and rank; default to the initialized process group, else 1, 0.

    ``skip``: this rank's windows the next epoch iterated leaves out from its start (a resume mid-epoch continues
    where the checkpoint stopped, ``DrivingDataModule.train_dataloader``); later epochs are whole.
    """

    def __init__(self, window_scene: list[int], group_scenes: int, seed: int = 0, num_replicas: int | None = None,
                 rank: int | None = None):
        if group_scenes < 1:
            raise ValueError(f"group_scenes must be >= 1, got {group_scenes}")
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        num_replicas = num_replicas if num_replicas is not None else (
            torch.distributed.get_world_size() if distributed else 1)
        rank = rank if rank is not None else (torch.distributed.get_rank() if distributed else 0)
        super().__init__(window_scene, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed)
        self.window_scene = np.asarray(window_scene)
        self.group_scenes = group_scenes
        self.skip = 0

    def epoch_order(self) -> list[int]:
        """The whole epoch's window order, before sharding (the same on every rank)."""
        rng = np.random.default_rng([self.seed, self.epoch])
        scenes = rng.permutation(np.unique(self.window_scene))
        order = [rng.permutation(np.flatnonzero(np.isin(self.window_scene, scenes[lo : lo + self.group_scenes])))
                 for lo in range(0, len(scenes), self.group_scenes)]
        return np.concatenate(order).tolist() if order else []

    def __iter__(self):
        order = self.epoch_order()
        while order and len(order) < self.total_size:
            order += order[: self.total_size - len(order)]
        skip, self.skip = self.skip, 0
        return iter(order[self.rank : self.total_size : self.num_replicas][skip:])


class WindowDataset(Dataset):
    """Map-style dataset over (scene, anchor frame) windows of one split; scenes are read lazily."""

    def __init__(self, dm: DrivingDataModule, split: str):
        self.dm = dm
        self.split = split
        self.root = Path(dm.root)
        index = SceneIndex(self.root)
        entries = index.split(split)
        if dm.max_scenes is not None:
            entries = entries[: dm.max_scenes]
        for e in entries:
            if abs(e.frame_rate - dm.frame_rate) > 1e-6:
                raise SceneError(f"{self.root / e.file}: frame_rate: {e.frame_rate} Hz, but the data module runs at "
                                 f"{dm.frame_rate} Hz")
        spec = dm.window_spec()
        one = split != "train" and dm.task == "closed_loop"
        self.windows = [(e, t) for e in entries for t in window_starts(e.num_frames, spec, one)]
        self.window_scene = [k for k, e in enumerate(entries) for _ in window_starts(e.num_frames, spec, one)]
        if not self.windows:
            raise SceneError(f"{self.root}: split {split!r} has no window of {spec.before + spec.after + 1} frames "
                             f"for task {dm.task!r} ({len(entries)} scenes)")
        self._store: SceneStore | None = None

    @property
    def store(self) -> SceneStore:
        if self._store is None:
            self._store = SceneStore(self.root, self.dm.camera_config(), self.dm.scene_cache, self.dm.cache_frames)
        return self._store

    def __len__(self) -> int:
        return len(self.windows)

    def __getitem__(self, i: int) -> dict:
        entry, t = self.windows[i]
        if self.dm.task == "closed_loop":
            scene = self.store.scene(entry)
            return dict(scene=scene, start_frame=t, scene_id=scene.scene_id)
        if self.dm.task == "inverse_dynamics":
            # training windows may be redrawn along perturbed paths, from torch's (per-worker, seeded) stream
            rng = np.random.default_rng(int(torch.randint(2**62, ()))) if self.split == "train" else None
            return inverse_dynamics_item(self.store, entry, t, self.dm, rng)
        return imitation_item(self.store, entry, t, self.dm)


def imitation_item(store: SceneStore, entry: IndexEntry, t: int, dm: DrivingDataModule) -> dict:
    """One ``ImitationBatch`` row: history frames up to t, ego status at t, expert future and agents."""
    return scene_imitation_item(store.scene(entry), lambda frames, camera: store.front_frames(entry, frames, camera),
                                t, dm)


def scene_imitation_item(scene: Scene, front_frames: Callable[[np.ndarray, str], torch.Tensor], t: int,
                         dm: DrivingDataModule) -> dict:
    """``imitation_item`` of a scene in memory, its frames from ``front_frames(frames, camera)``."""
    xyyaw = scene.ego_xyyaw()
    hist = t - dm.history_stride * np.arange(dm.history_frames - 1, -1, -1)
    frames = torch.stack([front_frames(hist, cam) for cam in dm.cameras], dim=1)
    fut = np.arange(t + 1, t + dm.future_frames + 1)
    ego = torch.as_tensor(xyyaw[t], dtype=torch.float64)
    future = global_to_ego_xyyaw(torch.as_tensor(xyyaw[fut]), ego).float()
    valid = scene.agent_valid[:, fut]
    keep = valid.any(axis=1)
    agents = torch.zeros((int(keep.sum()), len(fut), 5))
    if keep.any():
        pose = torch.as_tensor(scene.agent_pose[keep][:, fut][..., [0, 1, 3]])
        agents[..., :3] = global_to_ego_xyyaw(pose, ego).float()
        agents[..., 3:] = torch.as_tensor(scene.agent_size[keep][:, None, :2]).float()
    speed, accel = ego_speed_accel(xyyaw, t, scene.frame_rate)
    return dict(frames=frames, speed=speed, acceleration=accel, command=int(scene.command[t]), future=future,
                agents=agents, agents_valid=torch.as_tensor(valid[keep]), scene_id=scene.scene_id, frame=t)


@dataclass(frozen=True)
class PathPerturbation:
    """How ``perturbed_path`` redraws a logged ego path as a policy-like one (ours, docs/avfe.md): per chunk of
    ``chunk_frames`` frames (a planner's decision step) the log's speed is scaled by a factor drawn from
    ``speed_scale``, and a lateral speed (m/s) and a yaw-rate offset (rad/s) drawn from centred normals of std
    ``lateral_std`` and ``yaw_rate_std`` are added; the first chunk starts at a random phase. ``lateral_std`` is 0 by
    default: the tokens are normalised by the log's statistics, whose sideways std is ~2 mm per frame, so a slip of
    0.3 m/s is ~14 stds and swamps the RF loss (measured: val 3 s ADE 3.6 m against 2.3 m at 400 steps)."""

    chunk_frames: int = 12
    speed_scale: tuple[float, float] = (0.5, 1.5)
    lateral_std: float = 0.0
    yaw_rate_std: float = 0.1


def perturbed_path(xyyaw: np.ndarray, frame_rate: float, perturbation: PathPerturbation,
                   rng: np.random.Generator) -> np.ndarray:
    """A policy-like planar path ``[T, 3]`` (global x, y, yaw) from the logged one ``xyyaw [T, 3]``: the same start
    pose, each step's log motion (its displacement in the previous pose's frame and its turn) changed chunk by chunk
    as ``perturbation`` says (the displacement scaled, a sideways slip and a turn added; never backwards) and
    integrated again."""
    xyyaw = np.asarray(xyyaw, dtype=np.float64)
    if xyyaw.ndim != 2 or xyyaw.shape[1] != 3 or len(xyyaw) < 2:
        raise ValueError(f"xyyaw must have shape [T >= 2, 3], got {xyyaw.shape}")
    steps = len(xyyaw) - 1
    local = se2_tokens_from_xyyaw(torch.as_tensor(xyyaw)).numpy()  # (T-1, 3) per step: dx, dy, dyaw
    dt = 1.0 / frame_rate
    k = (np.arange(steps) + rng.integers(perturbation.chunk_frames)) // perturbation.chunk_frames  # chunk per step
    chunks = int(k.max()) + 1
    scale = rng.uniform(*perturbation.speed_scale, size=chunks)[k]
    lateral = rng.normal(0.0, perturbation.lateral_std, size=chunks)[k] * dt
    dyaw = local[:, 2] + rng.normal(0.0, perturbation.yaw_rate_std, size=chunks)[k] * dt
    scale = np.where(local[:, 0] * scale > 0, scale, 0.0)  # no step backwards
    forward, lateral = local[:, 0] * scale, local[:, 1] * scale + lateral
    out = np.empty_like(xyyaw)
    out[0] = xyyaw[0]
    for i in range(steps):
        x, y, yaw = out[i]
        c, s = np.cos(yaw), np.sin(yaw)
        out[i + 1] = (x + c * forward[i] - s * lateral[i], y + s * forward[i] + c * lateral[i], yaw + dyaw[i])
    return out


def inverse_dynamics_item(store: SceneStore, entry: IndexEntry, t: int, dm: DrivingDataModule,
                          rng: np.random.Generator | None = None) -> dict:
    """One ``InverseDynamicsBatch`` row: ``window_frames`` front frames from t and the tokens between them; with
    ``rng`` and ``dm.perturb_prob``, that share of the windows is rendered along a ``perturbed_path`` instead of
    the log's, and ``dm.flip_prob`` of them mirrored (``mirrored_window``)."""
    scene = store.scene(entry)
    idx = np.arange(t, t + dm.window_frames)
    if rng is not None and dm.perturb_prob and rng.random() < dm.perturb_prob:
        path = perturbed_path(scene.ego_xyyaw()[idx], scene.frame_rate, dm.perturbation, rng)
        xyyaw = torch.as_tensor(path)
        frames = store.front_frames_at(entry, xyyaw, idx)
        rel = global_to_ego_xyyaw(xyyaw, xyyaw[0]).float()
        item = dict(frames=frames, tokens=xyyaw_to_tokens(xyyaw).float(), poses=rel, scene_id=scene.scene_id, frame=t)
    else:
        item = _log_window(store, entry, scene, idx, dm, t)
    if rng is not None and dm.flip_prob and rng.random() < dm.flip_prob:
        item = mirrored_window(item)
    return item


def mirrored_window(item: dict) -> dict:
    """A planar inverse-dynamics window mirrored left-right: the frames flipped along their width (the render of the
    mirrored world: the camera sits on the ego's axis, its principal point at the image centre), the poses
    ``(x, y, yaw) -> (x, -y, -yaw)`` and the tokens those poses' own."""
    poses = item["poses"].double() * torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64)
    return dict(item, frames=item["frames"].flip(-1), poses=poses.float(), tokens=xyyaw_to_tokens(poses).float())


def _log_window(store: SceneStore, entry: IndexEntry, scene: Scene, idx: np.ndarray, dm: DrivingDataModule,
                t: int) -> dict:
    """The window of the log's own path: its frames (cached when ``cache_frames``), tokens and poses."""
    frames = store.front_frames(entry, idx, dm.cameras[0])
    poses = torch.as_tensor(scene.ego_pose[idx])
    tokens = poses_to_tokens(poses).float()
    xyyaw = torch.as_tensor(scene.ego_xyyaw()[idx])
    rel = global_to_ego_xyyaw(xyyaw, xyyaw[0]).float()
    return dict(frames=frames, tokens=tokens, poses=rel, scene_id=scene.scene_id, frame=t)


class SceneStream(IterableDataset):
    """``closed_loop`` training windows from synthetic scenes generated as they are drawn, so that no training scene
    repeats (the training stream of ``DrivingDataModule(train_stream=True)``; Sec. 4.3 draws B scenes per update).

    Window ``j`` (0, 1, 2, ...) lies in scene ``j // windows_per_scene`` of the stream, the scenes being the indices
    ``i >= first_index`` of the generator ``seed`` whose ``scene_split(seed, i)`` is ``train`` (so the dataset's own
    scenes, below ``first_index``, and every validation and test index are never drawn); its start frame is drawn
    uniformly from the rollout windows of the scene by a generator seeded ``(seed, j)``. Batch ``k`` (global over
    DDP ranks: ``k * world_size + rank``) holds windows ``[k B, (k + 1) B)``; loader worker ``w`` of ``N`` yields
    batches ``first_batch + w, first_batch + w + N, ...``, which is the order a DataLoader reads them in, so the
    stream is the same for any worker count and a resumed run continues it (``first_batch`` = updates done).
    With ``renderer_camera`` each scene's ``SceneRenderer`` for that camera is built with it, where the scene is
    generated (in a loader worker, off the training process), and travels with its windows (``renderer``).
    """

    def __init__(self, seed: int, first_index: int, windows_per_scene: int, batch_size: int, spec: WindowSpec,
                 duration_s: float, first_batch: int = 0, rank: int = 0, world_size: int = 1,
                 renderer_camera: CameraConfig | None = None):
        super().__init__()
        self.seed, self.first_index, self.windows_per_scene = seed, first_index, windows_per_scene
        self.batch_size, self.spec, self.duration_s = batch_size, spec, duration_s
        self.first_batch, self.rank, self.world_size = first_batch, rank, world_size
        self.renderer_camera = renderer_camera
        self._train_indices: list[int] = []
        self._scene: Scene | None = None
        self._renderer: SceneRenderer | None = None
        self._scene_index = -1

    def scene_index(self, position: int) -> int:
        """The generator index of the stream's ``position``-th scene."""
        from roxdrive.scenes.synthetic import scene_split

        candidate = self._train_indices[-1] + 1 if self._train_indices else self.first_index
        while len(self._train_indices) <= position:
            if scene_split(self.seed, candidate) == "train":
                self._train_indices.append(candidate)
            candidate += 1
        return self._train_indices[position]

    def window(self, j: int) -> dict:
        """Window ``j`` of the stream: its scene (generated, the last one kept) and start frame."""
        from roxdrive.scenes.synthetic import generate_scene

        index = self.scene_index(j // self.windows_per_scene)
        if self._scene is None or self._scene_index != index:
            self._scene, self._scene_index = generate_scene(self.seed, index, "train", self.duration_s), index
            if self.renderer_camera is not None:
                self._renderer = SceneRenderer(self._scene, self.renderer_camera)
        starts = window_starts(self._scene.num_frames, self.spec, one_per_scene=False)
        start = starts[int(np.random.default_rng([self.seed, j]).integers(len(starts)))]
        window = dict(scene=self._scene, start_frame=start, scene_id=self._scene.scene_id)
        return window | (dict(renderer=self._renderer) if self.renderer_camera is not None else {})

    def __iter__(self):
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        k = self.first_batch + worker
        while True:
            first = (k * self.world_size + self.rank) * self.batch_size
            for j in range(first, first + self.batch_size):
                yield self.window(j)
            k += workers


def collate(items: list[dict]):
    """Stack window dicts into the task's typed batch (agents padded to the batch maximum)."""
    first = items[0]
    if "scene" in first:
        return ClosedLoopBatch(scenes=[it["scene"] for it in items],
                               start_frame=torch.tensor([it["start_frame"] for it in items]),
                               scene_id=[it["scene_id"] for it in items],
                               renderers=[it["renderer"] for it in items] if "renderer" in first else None)
    if "tokens" in first:
        return InverseDynamicsBatch(frames=torch.stack([it["frames"] for it in items]),
                                    tokens=torch.stack([it["tokens"] for it in items]),
                                    poses=torch.stack([it["poses"] for it in items]),
                                    scene_id=[it["scene_id"] for it in items],
                                    frame=torch.tensor([it["frame"] for it in items]))
    n = first["future"].shape[0]
    a_max = max(1, max(len(it["agents"]) for it in items))
    agents = torch.zeros(len(items), a_max, n, 5)
    agents_valid = torch.zeros(len(items), a_max, n, dtype=torch.bool)
    for b, it in enumerate(items):
        agents[b, : len(it["agents"])] = it["agents"]
        agents_valid[b, : len(it["agents"])] = it["agents_valid"]
    return ImitationBatch(frames=torch.stack([it["frames"] for it in items]),
                          speed=torch.tensor([it["speed"] for it in items], dtype=torch.float32),
                          acceleration=torch.tensor([it["acceleration"] for it in items], dtype=torch.float32),
                          command=torch.tensor([it["command"] for it in items]),
                          future=torch.stack([it["future"] for it in items]),
                          agents=agents, agents_valid=agents_valid,
                          scene_id=[it["scene_id"] for it in items],
                          frame=torch.tensor([it["frame"] for it in items]))


# ----------------------------------------------------------------------------------------- data module
class DrivingDataModule(pl.LightningDataModule):
    """One DataModule for every stage: a ``source`` of canonical scenes cut into ``task`` windows.

    Args:
        source: ``synthetic`` (the embedded default, generated into ``root`` when empty), ``scenes``
            (a folder in the documented canonical format) or ``nuscenes`` (a converted nuScenes folder).
        root: dataset folder holding ``index.json`` and the ``.npz`` scenes.
        task: ``imitation`` (planner pre-training), ``inverse_dynamics`` (AVFE) or ``closed_loop``
            (GRPO and closed-loop evaluation); the batch types are in ``roxdrive.batches``.
        batch_size: windows (or scenes, for ``closed_loop``) per batch and per device.
        num_workers: DataLoader worker processes (each keeps its own scene cache).
        cameras: camera names; scenes without images provide only the rendered ``front`` camera.
        image_height, image_width, hfov_deg: observation size and horizontal field of view of the
            rendered front camera; real images are resized to this size.
        frame_rate: the data rate in Hz; scenes at another rate are an error (12 Hz in the paper).
        window_frames: ``inverse_dynamics`` frames per window (49 = 48 action tokens = 4 s at 12 Hz).
        history_frames, history_stride: ``imitation`` observation history: frames and spacing in frames.
        future_frames: ``imitation`` expert future points n (36 = 3 s at 12 Hz).
        rollout_frames: ``closed_loop`` frames after the start frame the rollout may cover.
        window_stride: frames between consecutive training windows of a scene.
        max_scenes: use only the first N scenes of each split (quick experiments and tests).
        scene_cache: scenes (with their renderers) kept per worker process.
        shuffle_scene_group: training windows are shuffled within groups of this many scenes, one group
            after another (``SceneGroupedSampler``), so each worker builds a scene's renderer about once
            per epoch; keep it <= ``scene_cache``. 0 shuffles all windows uniformly, as one group (then nearly
            every sample misses the cache on a dataset much larger than ``scene_cache``). Either way the
            order is the (seed, epoch)'s, so a resumed run continues its epoch where the checkpoint stopped.
        cache_frames: also keep every rendered front frame of a cached scene (exact; ``12 H W`` bytes per
            frame and scene, per worker). Pays off for ``inverse_dynamics``, whose overlapping windows
            render each frame ``window_frames / window_stride`` times.
        synthetic_scenes, synthetic_seed, synthetic_duration_s: the embedded dataset's size, seed and
            seconds per scene, used only when ``root`` is empty and ``source`` is ``synthetic``.
        synthetic_split_fractions: train / val / test shares of the generated scenes (``scene_split``); the
            held-out benchmark of ``configs/eval.yaml`` is ``[0, 0, 1]`` of another seed.
        train_stream: ``closed_loop`` with ``source: synthetic`` only: the training windows come from a
            ``SceneStream`` of new scenes of ``synthetic_seed`` (train-split indices from ``synthetic_scenes`` on),
            generated as they are drawn, instead of the folder's training split; no training scene repeats, and
            validation and test scenes are never drawn (ours, not the paper's: docs/grpo.md).
        stream_windows_per_scene: rollout windows drawn from each streamed scene (>= 1).
        perturb_prob: ``inverse_dynamics`` training windows only: the share rendered along a policy-like
            ``perturbed_path`` (its tokens the path's own) instead of the log's path (0 = log only; ours, docs/avfe.md):
            the AVFE then sees motions like a planner's rollouts, speed jumps at replans included.
        perturb_chunk_frames, perturb_speed_scale, perturb_lateral_std, perturb_yaw_rate_std: the
            ``PathPerturbation`` (frames per chunk 12, speed factor range (0.5, 1.5), lateral speed std 0 m/s,
            yaw-rate offset std 0.1 rad/s).
        flip_prob: ``inverse_dynamics`` training windows only: the share mirrored left-right (``mirrored_window``:
            frames flipped, lateral motion and turns negated; planar scenes; 0 = none; ours).
        stream_renderers: ``train_stream`` only: the stream also builds each new scene's ``SceneRenderer`` for the
            data's camera, so that with a loader worker (``num_workers >= 1``) the build (about as long as
            generating the scene) runs on another core; the batches carry them (``ClosedLoopBatch.renderers``) and
            the embedded world model adopts them, drawing the same frames it would draw with its own.
    """

    def __init__(
        self,
        source: Literal["synthetic", "scenes", "nuscenes"] = "synthetic",
        root: str = "data/synthetic",
        task: Task = "imitation",
        batch_size: int = 16,
        num_workers: int = 2,
        cameras: list[str] | None = None,
        image_height: int = 64,
        image_width: int = 128,
        hfov_deg: float = 100.0,
        frame_rate: float = 12.0,
        window_frames: int = 49,
        history_frames: int = 3,
        history_stride: int = 4,
        future_frames: int = 36,
        rollout_frames: int = 48,
        window_stride: int = 6,
        max_scenes: int | None = None,
        scene_cache: int = 16,
        cache_frames: bool = False,
        shuffle_scene_group: int = 16,
        synthetic_scenes: int = 64,
        synthetic_seed: int = 0,
        synthetic_duration_s: float = 20.0,
        synthetic_split_fractions: tuple[float, float, float] = (0.8, 0.1, 0.1),
        train_stream: bool = False,
        stream_windows_per_scene: int = 2,
        stream_renderers: bool = False,
        perturb_prob: float = 0.0,
        perturb_chunk_frames: int = 12,
        perturb_speed_scale: tuple[float, float] = (0.5, 1.5),
        perturb_lateral_std: float = 0.0,
        perturb_yaw_rate_std: float = 0.1,
        flip_prob: float = 0.0,
    ):
        super().__init__()
        problems = []
        if source not in SOURCES:
            problems.append(f"source={source!r}: choose one of {sorted(SOURCES)}")
        if task not in ("imitation", "inverse_dynamics", "closed_loop"):
            problems.append(f"task={task!r}: choose imitation, inverse_dynamics or closed_loop")
        for name, value, low in (("batch_size", batch_size, 1), ("window_frames", window_frames, 2),
                                 ("history_frames", history_frames, 1), ("history_stride", history_stride, 1),
                                 ("future_frames", future_frames, 1), ("rollout_frames", rollout_frames, 1),
                                 ("window_stride", window_stride, 1), ("num_workers", num_workers, 0),
                                 ("shuffle_scene_group", shuffle_scene_group, 0),
                                 ("stream_windows_per_scene", stream_windows_per_scene, 1)):
            if value < low:
                problems.append(f"{name}={value}: must be >= {low}")
        for name, value in (("perturb_prob", perturb_prob), ("flip_prob", flip_prob)):
            if not 0.0 <= value <= 1.0:
                problems.append(f"{name}={value}: must be in [0, 1]")
        if perturb_chunk_frames < 1:
            problems.append(f"perturb_chunk_frames={perturb_chunk_frames}: must be >= 1")
        if len(perturb_speed_scale) != 2 or not 0.0 <= perturb_speed_scale[0] <= perturb_speed_scale[1]:
            problems.append(f"perturb_speed_scale={list(perturb_speed_scale)}: must be [low, high], 0 <= low <= high")
        if perturb_lateral_std < 0 or perturb_yaw_rate_std < 0:
            problems.append(f"perturb_lateral_std={perturb_lateral_std}, perturb_yaw_rate_std={perturb_yaw_rate_std}: "
                            "must be >= 0")
        if train_stream and (source != "synthetic" or task != "closed_loop"):
            problems.append(f"train_stream=True needs source='synthetic' and task='closed_loop' (got {source!r}, "
                            f"{task!r}): only the embedded generator can draw new scenes")
        if stream_renderers and not train_stream:
            problems.append("stream_renderers=True builds the renderers of the training stream's scenes: it needs "
                            "train_stream=True")
        if problems:
            raise ValueError("DrivingDataModule: " + "; ".join(problems))
        self.source, self.root, self.task = source, root, task
        self.train_stream, self.stream_windows_per_scene = train_stream, stream_windows_per_scene
        self.stream_renderers = stream_renderers
        self._stream_scenes: OrderedDict[str, Scene] = OrderedDict()
        self._stream_renderers: dict[str, SceneRenderer] = {}
        self.batch_size, self.num_workers = batch_size, num_workers
        self.cameras = list(cameras) if cameras else ["front"]
        self.image_height, self.image_width, self.hfov_deg = image_height, image_width, hfov_deg
        self.frame_rate = frame_rate
        self.window_frames, self.history_frames, self.history_stride = window_frames, history_frames, history_stride
        self.future_frames, self.rollout_frames, self.window_stride = future_frames, rollout_frames, window_stride
        self.max_scenes, self.scene_cache, self.cache_frames = max_scenes, scene_cache, cache_frames
        self.shuffle_scene_group = shuffle_scene_group
        self.synthetic_scenes, self.synthetic_seed = synthetic_scenes, synthetic_seed
        self.synthetic_duration_s = synthetic_duration_s
        self.synthetic_split_fractions = tuple(synthetic_split_fractions)
        self.perturb_prob, self.flip_prob = perturb_prob, flip_prob
        self.perturbation = PathPerturbation(perturb_chunk_frames, tuple(perturb_speed_scale), perturb_lateral_std,
                                             perturb_yaw_rate_std)
        self.datasets: dict[str, WindowDataset] = {}

    def camera_config(self) -> CameraConfig:
        return CameraConfig(height=self.image_height, width=self.image_width, hfov_deg=self.hfov_deg)

    def window_spec(self) -> WindowSpec:
        if self.task == "inverse_dynamics":
            return WindowSpec(0, self.window_frames - 1, self.window_stride)
        before = (self.history_frames - 1) * self.history_stride
        after = self.future_frames if self.task == "imitation" else self.rollout_frames
        return WindowSpec(before, after, self.window_stride)

    def prepare_data(self) -> None:
        SOURCES[self.source](Path(self.root), self)

    def setup(self, stage: str | None = None) -> None:
        self.prepare_data()
        wanted = {"fit": ("train", "val"), "validate": ("val",), "test": ("test",), "predict": ("test",)}
        for split in wanted.get(stage, ("train", "val", "test")):
            if split not in self.datasets:
                self.datasets[split] = WindowDataset(self, split)

    @property
    def train_dataset(self) -> WindowDataset:
        self.setup("fit")
        return self.datasets["train"]

    def stored_scene_frames(self, scene_id: str) -> int | None:
        """``roxdrive.grpo.RevisionData``: the number of frames of the training scene ``scene_id``, stored or (with
        ``train_stream``) streamed (None: no training scene of this dataset has that id)."""
        entry = self._training_entries().get(scene_id)
        if entry is not None:
            return entry.num_frames
        scene = self.streamed_scene(scene_id)
        return None if scene is None else scene.num_frames

    def revision_samples(self, states: list[tuple[str, int]]) -> ImitationBatch | None:
        """``roxdrive.grpo.RevisionData``: one imitation batch of the logged states ``(scene_id, frame)`` of training
        scenes, stored or streamed (hard-scene revision, Eq. 12); None for no state."""
        if not states:
            return None
        dataset, entries, items = self.train_dataset, self._training_entries(), []
        for sid, t in states:
            if sid in entries:
                items.append(imitation_item(dataset.store, entries[sid], t, self))
                continue
            scene = self.streamed_scene(sid)
            if scene is None:
                raise SceneError(f"hard scene {sid} is neither a stored nor a streamed training scene of {self.root}")
            if sid not in self._stream_renderers:
                self._stream_renderers[sid] = SceneRenderer(scene, self.camera_config())
            renderer = self._stream_renderers[sid]
            items.append(scene_imitation_item(scene, lambda frames, camera, r=renderer: render_logged(r, frames), t,
                                              self))
        return collate(items)

    def streamed_scene(self, scene_id: str) -> Scene | None:
        """The training stream's scene ``scene_id`` (``SceneStream``), generated again from its generator index: a
        streamed scene is deterministic in ``(synthetic_seed, index)``, so a hard-scene queue keeps only its id and
        survives a resume. The last ``STREAM_SCENES_KEPT`` are kept. None: not a scene this stream draws."""
        from roxdrive.scenes.synthetic import generate_scene, parse_scene_id, scene_split

        if not self.train_stream:
            return None
        try:
            info = parse_scene_id(scene_id)
        except ValueError:
            return None
        seed, index = info["seed"], info["index"]
        if seed != self.synthetic_seed or index < self.synthetic_scenes or scene_split(seed, index) != "train":
            return None  # the rule SceneStream draws by
        scene = self._stream_scenes.pop(scene_id, None)
        if scene is None:
            scene = generate_scene(seed, index, "train", self.synthetic_duration_s)
            if scene.scene_id != scene_id:
                return None
        self._stream_scenes[scene_id] = scene
        while len(self._stream_scenes) > STREAM_SCENES_KEPT:
            dropped, _ = self._stream_scenes.popitem(last=False)
            self._stream_renderers.pop(dropped, None)
        return scene

    def _training_entries(self) -> dict[str, IndexEntry]:
        return {entry.scene_id: entry for entry, _ in self.train_dataset.windows}

    @property
    def val_dataset(self) -> WindowDataset:
        self.setup("validate")
        return self.datasets["val"]

    def check_trainable(self, split: str) -> None:
        """Refuse to train or validate (``split`` train or val) on a held-out generator seed
        (``roxdrive.scenes.synthetic.HELD_OUT_SEEDS``): no training path may draw the benchmark's scenes."""
        from roxdrive.scenes.synthetic import HELD_OUT_SEEDS

        if self.source == "synthetic" and split in ("train", "val") and self.synthetic_seed in HELD_OUT_SEEDS:
            raise SceneError(f"{self.root}: synthetic_seed: seed {self.synthetic_seed} is the held-out "
                             f"{HELD_OUT_SEEDS[self.synthetic_seed]}; no stage trains or validates on it (split "
                             f"{split!r}): use another seed (the training data is seed 0)")

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        self.check_trainable(split)
        if split not in self.datasets:
            self.datasets[split] = WindowDataset(self, split)
        dataset, sampler = self.datasets[split], None
        if shuffle:
            # seeded like Lightning's own DistributedSampler: from seed_everything's PL_GLOBAL_SEED; group 0 is one
            # group of every scene (a uniform shuffle), still the order of (seed, epoch), so a resume continues it
            group = self.shuffle_scene_group or max(1, len(set(dataset.window_scene)))
            sampler = SceneGroupedSampler(dataset.window_scene, group, seed=int(os.getenv("PL_GLOBAL_SEED", 0)))
        return DataLoader(dataset, batch_size=self.batch_size, sampler=sampler,
                          num_workers=self.num_workers, collate_fn=collate,
                          persistent_workers=self.num_workers > 0, drop_last=False)

    def train_dataloader(self) -> DataLoader:
        if not self.train_stream:
            loader = self._loader("train", shuffle=True)
            trainer = self.trainer
            if trainer is not None and trainer.global_step:
                # a resume mid-epoch: the epoch's order is (seed, epoch)'s, so the batches the checkpoint had
                # consumed (accumulate_grad_batches per optimizer step) are skipped
                consumed = trainer.global_step * trainer.accumulate_grad_batches
                loader.sampler.skip = consumed % len(loader) * self.batch_size
            return loader
        self.check_trainable("train")
        trainer = self.trainer
        stream = SceneStream(self.synthetic_seed, self.synthetic_scenes, self.stream_windows_per_scene, self.batch_size,
                             self.window_spec(), self.synthetic_duration_s,
                             first_batch=trainer.global_step if trainer is not None else 0,
                             rank=trainer.global_rank if trainer is not None else 0,
                             world_size=trainer.world_size if trainer is not None else 1,
                             renderer_camera=self.camera_config() if self.stream_renderers else None)
        return DataLoader(stream, batch_size=self.batch_size, num_workers=self.num_workers, collate_fn=collate,
                          persistent_workers=self.num_workers > 0)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def predict_dataloader(self) -> DataLoader:
        return self._loader("test", shuffle=False)

    def transfer_batch_to_device(self, batch, device, dataloader_idx: int):
        return batch.to(device)

    # --------------------------------------------------------------- statistics from poses (no pixels)
    def _split_scenes(self, split: str):
        self.check_trainable(split)
        index = SceneIndex(self.root)
        entries = index.split(split)
        if self.max_scenes is not None:
            entries = entries[: self.max_scenes]
        for e in entries:
            yield index.read(e)

    def token_statistics(self, split: str = "train") -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std ``[9]`` of the action tokens of every adjacent frame pair in ``split``."""
        tokens = torch.cat([poses_to_tokens(torch.as_tensor(s.ego_pose)) for s in self._split_scenes(split)])
        return tokens.mean(0).float(), tokens.std(0).float()

    def expert_futures(self, split: str = "train") -> np.ndarray:
        """Expert futures ``[N, n, 3]`` (ego frame) of every imitation window of ``split`` (vocabulary building)."""
        spec = WindowSpec((self.history_frames - 1) * self.history_stride, self.future_frames, self.window_stride)
        out = []
        for scene in self._split_scenes(split):
            xyyaw = torch.as_tensor(scene.ego_xyyaw())
            for t in window_starts(scene.num_frames, spec, one_per_scene=False):
                out.append(global_to_ego_xyyaw(xyyaw[t + 1 : t + 1 + self.future_frames], xyyaw[t]))
        if not out:
            raise SceneError(f"{self.root}: split {split!r} has no imitation window of {self.future_frames} frames")
        return torch.stack(out).numpy().astype(np.float32)
