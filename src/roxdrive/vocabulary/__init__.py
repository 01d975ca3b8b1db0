"""Trajectory vocabulary: K anchor trajectories clustered from the expert futures of the training split.

The planner's candidates are these anchors plus predicted offsets (paper App. F:
an anchor-selection head over a fixed anchor set, 3,394 anchors in the in-house run, and an offset
regression head). Anchors are k-means centroids (scikit-learn ``KMeans``) of the flattened
``(x, y, yaw)`` sequences of every imitation window's expert future, ego frame, at the data rate.

Command line (``roxdrive.vocabulary.__main__``)::

    python -m roxdrive.vocabulary build --data configs/pretrain.yaml --k 128 --out runs/pretrain/vocabulary.npz

File format (``.npz``): ``anchors [K, n, 3] float32`` (x, y in m, yaw in rad; ego frame x forward, y left),
and scalars ``frame_rate`` (Hz), ``horizon_frames`` (n), ``source`` (str), ``k``, ``seed``, ``n_init``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from sklearn.cluster import KMeans


class VocabularyError(ValueError):
    """A vocabulary file is missing, malformed, or does not match the data (frame rate, horizon, K)."""


@dataclass
class Vocabulary:
    """A loaded vocabulary: ``anchors [K, n, 3]`` float32 (ego frame) and where it came from."""

    anchors: torch.Tensor
    frame_rate: float
    horizon_frames: int
    source: str
    k: int
    seed: int


def cluster_trajectories(futures: np.ndarray, k: int, seed: int = 0, n_init: int = 4) -> np.ndarray:
    """k-means anchors of expert futures (paper App. F, anchor vocabulary).

    Args:
        futures: ``[N, n, 3]`` expert futures (x, y m; yaw rad), ego frame of each window's current frame.
        k: number of anchors K (``N >= k``).
        seed: ``KMeans(random_state=seed)``; the same inputs and seed give the same anchors.
        n_init: k-means restarts; the run with the lowest inertia is kept.

    Returns:
        ``[K, n, 3]`` float32 centroids of the flattened ``(x, y, yaw)`` sequences, ordered by their
        x at the last point then y (a stable, readable order: slow to fast, right to left).

    Yaw (rad) is clustered with the same weight as metres; at the speeds of the data a 1 m offset and a
    1 rad heading error are both large, and the positions dominate the distance anyway.
    """
    futures = np.asarray(futures)
    if futures.ndim != 3 or futures.shape[-1] != 3:
        raise ValueError(f"futures must have shape [N, n, 3], got {list(futures.shape)}")
    if not np.all(np.isfinite(futures)):
        raise ValueError("futures contains NaN or inf")
    if k < 1 or futures.shape[0] < k:
        raise ValueError(f"k={k}: need 1 <= k <= N = {futures.shape[0]} expert futures")
    if n_init < 1:
        raise ValueError(f"n_init={n_init}: must be >= 1")
    n = futures.shape[1]
    flat = futures.reshape(len(futures), n * 3).astype(np.float64)  # (N, n*3)
    km = KMeans(n_clusters=k, n_init=n_init, random_state=seed).fit(flat)
    anchors = km.cluster_centers_.reshape(k, n, 3)
    order = np.lexsort((anchors[:, -1, 1], anchors[:, -1, 0]))
    return anchors[order].astype(np.float32)


def save_vocabulary(path: str | os.PathLike, anchors: np.ndarray, frame_rate: float, source: str, seed: int,
                    n_init: int) -> Path:
    """Write ``anchors [K, n, 3]`` and their metadata to ``path`` (.npz, written atomically)."""
    anchors = np.asarray(anchors, dtype=np.float32)
    if anchors.ndim != 3 or anchors.shape[-1] != 3:
        raise ValueError(f"anchors must have shape [K, n, 3], got {list(anchors.shape)}")
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"path={path}: the vocabulary file must end in .npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, anchors=anchors, frame_rate=np.float64(frame_rate), horizon_frames=np.int64(anchors.shape[1]),
             source=np.str_(source), k=np.int64(anchors.shape[0]), seed=np.int64(seed), n_init=np.int64(n_init))
    os.replace(tmp, path)
    return path


def load_vocabulary(path: str | os.PathLike, frame_rate: float, horizon_frames: int,
                    k: int | None = None) -> Vocabulary:
    """Load a vocabulary and check it against the data: its frame rate (Hz), horizon n and, if given, K.

    Raises ``VocabularyError`` naming the file, what it holds, what the data needs and how to rebuild it.
    """
    path = Path(path)
    rebuild = f"rebuild it with `python -m roxdrive.vocabulary build --data <config> --k K --out {path}`"
    if not path.is_file():
        raise VocabularyError(f"vocabulary {path} does not exist; {rebuild}")
    try:
        with np.load(path, allow_pickle=False) as z:
            anchors = z["anchors"]
            meta = dict(frame_rate=float(z["frame_rate"]), horizon_frames=int(z["horizon_frames"]),
                        source=str(z["source"]), k=int(z["k"]), seed=int(z["seed"]))
    except (OSError, KeyError, ValueError) as err:
        raise VocabularyError(f"vocabulary {path} is unreadable or incomplete ({err}); {rebuild}") from err
    problems = []
    if anchors.ndim != 3 or anchors.shape[-1] != 3 or anchors.shape[:2] != (meta["k"], meta["horizon_frames"]):
        problems.append(f"anchors have shape {list(anchors.shape)}, metadata says K={meta['k']}, "
                        f"n={meta['horizon_frames']}")
    if abs(meta["frame_rate"] - frame_rate) > 1e-6:
        problems.append(f"frame_rate is {meta['frame_rate']} Hz but the data runs at {frame_rate} Hz")
    if meta["horizon_frames"] != horizon_frames:
        problems.append(f"horizon is {meta['horizon_frames']} frames but the data's future has {horizon_frames}")
    if k is not None and meta["k"] != k:
        problems.append(f"K is {meta['k']} but the planner has {k} anchors")
    if problems:
        raise VocabularyError(f"vocabulary {path} does not match: " + "; ".join(problems) + f"; {rebuild}")
    return Vocabulary(anchors=torch.from_numpy(anchors.astype(np.float32)), **meta)


def build_from_datamodule(dm, k: int, out: str | os.PathLike, seed: int = 0, n_init: int = 4) -> Vocabulary:
    """Cluster ``dm.expert_futures("train")`` into ``k`` anchors, write them to ``out`` and return them."""
    dm.prepare_data()
    futures = dm.expert_futures("train")  # (N, n, 3)
    anchors = cluster_trajectories(futures, k=k, seed=seed, n_init=n_init)
    save_vocabulary(out, anchors, frame_rate=dm.frame_rate, source=f"{dm.source}:{dm.root}", seed=seed,
                    n_init=n_init)
    return load_vocabulary(out, frame_rate=dm.frame_rate, horizon_frames=dm.future_frames, k=k)
