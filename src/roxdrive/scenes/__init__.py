"""Canonical scene format ("in-house" format): one record per driving clip, written by every source.

Storage: one uncompressed ``.npz`` file per scene plus an ``index.json`` per dataset folder.
Why: a DataLoader worker opens only the scene it samples (``np.load`` of a zip reads just the
arrays asked for), the index holds one small row per scene so 130K scenes index in ~15 MB without
opening any scene, files are written to a temporary name and atomically renamed so a crash never
leaves a file the reader accepts, and the format needs nothing beyond numpy on any node.

Fields (T frames at ``frame_rate`` Hz, A agents; "global" = the scene's world frame, metres):

=====================  =================  =====================================================
field                  shape / dtype      meaning
=====================  =================  =====================================================
schema_version         str                ``SCHEMA_VERSION``
scene_id, split        str                unique id; ``train`` | ``val`` | ``test``
source                 str                ``synthetic`` | ``nuscenes`` | ``inhouse`` | ...
frame_rate             float              Hz (12.0 for every shipped source)
timestamps             [T] float64        seconds, strictly increasing
ego_pose               [T, 4, 4] float64  ego-to-global SE(3) (x forward, y left, z up)
ego_size               [3] float32        length, width, height of the ego vehicle (m)
command                [T] int8           driving command: 0 left, 1 straight, 2 right
agent_id               [A] str            track id
agent_category         [A] str            one of ``CATEGORIES``
agent_size             [A, 3] float32     length, width, height (m)
agent_pose             [A, T, 4] float64  global x, y, z (box centre), yaw (rad)
agent_valid            [A, T] bool        the agent exists (pose meaningful) at that frame
agent_keyframe         [A, T] bool        annotated (True) vs interpolated frame
map_<layer>_points     [P, 2] float64     global x, y of all polylines of a layer, concatenated
map_<layer>_offsets    [N + 1] int64      polyline i is points[offsets[i]:offsets[i+1]]
camera_name            [C] str            optional (absent: observations are rendered)
camera_intrinsics      [C, 3, 3] float64  pinhole K (pixels)
camera_extrinsics      [C, 4, 4] float64  camera-to-ego SE(3); camera axes x right, y down, z fwd
camera_image           [C, T] str         image paths relative to the dataset folder
camera_hw              [C, 2] int64       image height, width (pixels)
=====================  =================  =====================================================

Map layers (``MAP_LAYERS``): ``boundary`` non-crossable road boundaries (terminal when touched),
``divider`` crossable lane markings, ``lane_centerline`` / ``lane_left`` / ``lane_right`` one
entry per lane (same count in all three; left/right as seen driving along the lane, used for
lane centering), ``drivable`` closed rings outlining the drivable surface (used for rendering).
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

SCHEMA_VERSION = "1.0"
SUPPORTED_SCHEMA_VERSIONS = ("1.0",)
CATEGORIES = ("car", "truck", "bus", "pedestrian", "cyclist", "motorcycle", "barrier", "cone", "other")
#: categories checked for collisions at every frame; the rest only at their annotated keyframes.
EVERY_FRAME_CATEGORIES = ("car", "truck")
MAP_LAYERS = ("boundary", "divider", "lane_centerline", "lane_left", "lane_right", "drivable")
COMMANDS = ("left", "straight", "right")
SPLITS = ("train", "val", "test")
INDEX_FILE = "index.json"


class SceneError(ValueError):
    """A scene file or record is malformed; the message names the file and every offending field."""


@dataclass(frozen=True)
class Problem:
    """One validation finding: the file, the field and what is wrong with it."""

    file: str
    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.file}: {self.field}: {self.message}"


@dataclass
class Polylines:
    """A ragged set of 2D polylines stored as concatenated ``points [P, 2]`` and ``offsets [N+1]``."""

    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, dtype=np.int64))

    @classmethod
    def from_list(cls, lines: Iterable[np.ndarray]) -> Polylines:
        lines = [np.asarray(line, dtype=np.float64).reshape(-1, 2) for line in lines]
        if not lines:
            return cls()
        offsets = np.concatenate([[0], np.cumsum([len(line) for line in lines])]).astype(np.int64)
        return cls(np.concatenate(lines, axis=0), offsets)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    def __getitem__(self, i: int) -> np.ndarray:
        return self.points[self.offsets[i] : self.offsets[i + 1]]

    def lines(self) -> list[np.ndarray]:
        return [self[i] for i in range(len(self))]


@dataclass
class Scene:
    """One driving clip in the canonical format (see the module docstring for every field)."""

    scene_id: str
    split: str
    source: str
    frame_rate: float
    timestamps: np.ndarray
    ego_pose: np.ndarray
    ego_size: np.ndarray
    command: np.ndarray
    agent_id: np.ndarray
    agent_category: np.ndarray
    agent_size: np.ndarray
    agent_pose: np.ndarray
    agent_valid: np.ndarray
    agent_keyframe: np.ndarray
    map: dict[str, Polylines]
    camera_name: np.ndarray | None = None
    camera_intrinsics: np.ndarray | None = None
    camera_extrinsics: np.ndarray | None = None
    camera_image: np.ndarray | None = None
    camera_hw: np.ndarray | None = None
    schema_version: str = SCHEMA_VERSION

    @property
    def num_frames(self) -> int:
        return int(len(self.timestamps))

    @property
    def num_agents(self) -> int:
        return int(len(self.agent_id))

    @property
    def has_cameras(self) -> bool:
        return self.camera_name is not None and len(self.camera_name) > 0

    def ego_xyyaw(self) -> np.ndarray:
        """Ego ``[T, 3]`` global x, y, yaw from the SE(3) poses."""
        yaw = np.arctan2(self.ego_pose[:, 1, 0], self.ego_pose[:, 0, 0])
        return np.stack([self.ego_pose[:, 0, 3], self.ego_pose[:, 1, 3], yaw], axis=-1)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Flatten to the ``.npz`` key/array layout."""
        out: dict[str, np.ndarray] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "map":
                for layer in MAP_LAYERS:
                    poly = value.get(layer, Polylines())
                    out[f"map_{layer}_points"] = np.asarray(poly.points, dtype=np.float64).reshape(-1, 2)
                    out[f"map_{layer}_offsets"] = np.asarray(poly.offsets, dtype=np.int64)
            elif value is not None:
                out[f.name] = np.asarray(value)
        return out


_SCALAR_STR = ("schema_version", "scene_id", "split", "source")
_REQUIRED = (
    "schema_version", "scene_id", "split", "source", "frame_rate", "timestamps", "ego_pose", "ego_size",
    "command", "agent_id", "agent_category", "agent_size", "agent_pose", "agent_valid", "agent_keyframe",
)
_CAMERA = ("camera_name", "camera_intrinsics", "camera_extrinsics", "camera_image", "camera_hw")


def write_scene(scene: Scene, path: str | os.PathLike) -> Path:
    """Write ``scene`` atomically to ``path`` (``.npz``): a crash leaves no file the reader accepts."""
    path = Path(path)
    if path.suffix != ".npz":
        raise ValueError(f"scene files end in .npz, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        np.savez(fh, **scene.to_arrays())
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def _load_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise SceneError(f"{path}: file: unreadable scene file ({type(err).__name__}: {err})") from err


def _scene_from_arrays(arrays: dict[str, np.ndarray]) -> Scene:
    kwargs: dict = {}
    for f in fields(Scene):
        if f.name == "map":
            kwargs["map"] = {
                layer: Polylines(arrays[f"map_{layer}_points"], arrays[f"map_{layer}_offsets"])
                for layer in MAP_LAYERS
                if f"map_{layer}_points" in arrays
            }
        elif f.name in arrays:
            value = arrays[f.name]
            if f.name in _SCALAR_STR:
                value = str(value)
            elif f.name == "frame_rate":
                value = float(value)
            kwargs[f.name] = value
    return Scene(**kwargs)


def _check_shape(problems: list[Problem], file: str, name: str, arr, shape: Sequence[int | None]) -> bool:
    arr = np.asarray(arr)
    ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape, strict=False))
    if not ok:
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        problems.append(Problem(file, name, f"wrong shape {list(arr.shape)}, expected {want}"))
    return ok


def validate_arrays(arrays: dict[str, np.ndarray], file: str, root: Path | None = None) -> list[Problem]:
    """Check one scene's arrays against the schema; ``root`` resolves camera image paths."""
    problems: list[Problem] = []
    missing = [k for k in _REQUIRED if k not in arrays]
    missing += [f"map_{layer}_{part}" for layer in MAP_LAYERS for part in ("points", "offsets")
                if f"map_{layer}_{part}" not in arrays]
    for k in missing:
        problems.append(Problem(file, k, "missing field"))
    if "schema_version" in arrays and str(arrays["schema_version"]) not in SUPPORTED_SCHEMA_VERSIONS:
        problems.append(Problem(file, "schema_version", f"unknown schema version {str(arrays['schema_version'])!r}; "
                                f"supported: {', '.join(SUPPORTED_SCHEMA_VERSIONS)}"))
    if missing:
        return problems
    if str(arrays["split"]) not in SPLITS:
        problems.append(Problem(file, "split", f"unknown split {str(arrays['split'])!r}; expected one of {SPLITS}"))
    rate = float(arrays["frame_rate"])
    ts = np.asarray(arrays["timestamps"], dtype=np.float64)
    if not np.isfinite(rate) or rate <= 0:
        problems.append(Problem(file, "frame_rate", f"must be a positive number, got {rate}"))
    if _check_shape(problems, file, "timestamps", ts, [None]):
        if len(ts) < 2:
            problems.append(Problem(file, "timestamps", f"needs at least 2 frames, got {len(ts)}"))
        elif not np.all(np.isfinite(ts)):
            problems.append(Problem(file, "timestamps", "contains NaN or inf"))
        elif not np.all(np.diff(ts) > 0):
            bad = int(np.argmax(np.diff(ts) <= 0))
            problems.append(Problem(file, "timestamps", f"not strictly increasing at frame {bad + 1}"))
        elif rate > 0 and abs(float(np.median(np.diff(ts))) * rate - 1.0) > 0.25:
            problems.append(Problem(file, "timestamps", f"median step {np.median(np.diff(ts)):.4f} s does not match "
                                    f"frame_rate {rate} Hz"))
    T = len(ts)
    pose = np.asarray(arrays["ego_pose"])
    if _check_shape(problems, file, "ego_pose", pose, [T, 4, 4]):
        if not np.all(np.isfinite(pose)):
            frame = int(np.argmax(~np.isfinite(pose).all(axis=(1, 2))))
            problems.append(Problem(file, "ego_pose", f"NaN or inf pose at frame {frame}"))
        else:
            rot = pose[:, :3, :3]
            err = np.abs(np.einsum("tij,tkj->tik", rot, rot) - np.eye(3)).max()
            if err > 1e-4 or np.abs(pose[:, 3] - np.array([0, 0, 0, 1])).max() > 1e-6:
                problems.append(Problem(file, "ego_pose", f"not a rigid transform (orthonormality error {err:.2e})"))
    ego_size = np.asarray(arrays["ego_size"])
    if _check_shape(problems, file, "ego_size", ego_size, [3]) and not (np.all(np.isfinite(ego_size)) and
                                                                        np.all(ego_size > 0)):
        problems.append(Problem(file, "ego_size", f"sizes must be positive and finite, got {ego_size.tolist()}"))
    cmd = np.asarray(arrays["command"])
    if _check_shape(problems, file, "command", cmd, [T]) and not np.isin(cmd, [0, 1, 2]).all():
        problems.append(Problem(file, "command", "values must be 0 (left), 1 (straight) or 2 (right)"))
    ids = np.asarray(arrays["agent_id"])
    A = len(ids) if ids.ndim == 1 else -1
    _check_shape(problems, file, "agent_id", ids, [None])
    cats = np.asarray(arrays["agent_category"])
    if _check_shape(problems, file, "agent_category", cats, [A]):
        unknown = sorted(set(cats.tolist()) - set(CATEGORIES))
        if unknown:
            problems.append(Problem(file, "agent_category", f"unknown categories {unknown}; expected {CATEGORIES}"))
    size = np.asarray(arrays["agent_size"])
    if _check_shape(problems, file, "agent_size", size, [A, 3]) and not (np.all(np.isfinite(size)) and
                                                                         np.all(size > 0)):
        problems.append(Problem(file, "agent_size", "sizes must be positive and finite"))
    valid = np.asarray(arrays["agent_valid"])
    apose = np.asarray(arrays["agent_pose"])
    if _check_shape(problems, file, "agent_valid", valid, [A, T]) and valid.dtype != np.bool_:
        problems.append(Problem(file, "agent_valid", f"dtype must be bool, got {valid.dtype}"))
    if _check_shape(problems, file, "agent_pose", apose, [A, T, 4]) and valid.shape == (A, T):
        bad = ~np.isfinite(apose).all(axis=-1) & valid.astype(bool)
        if bad.any():
            a, t = map(int, np.argwhere(bad)[0])
            problems.append(Problem(file, "agent_pose", f"NaN or inf pose for valid agent {ids[a]} at frame {t}"))
    key = np.asarray(arrays["agent_keyframe"])
    if _check_shape(problems, file, "agent_keyframe", key, [A, T]) and key.dtype != np.bool_:
        problems.append(Problem(file, "agent_keyframe", f"dtype must be bool, got {key.dtype}"))
    lane_counts = {}
    for layer in MAP_LAYERS:
        pts, off = np.asarray(arrays[f"map_{layer}_points"]), np.asarray(arrays[f"map_{layer}_offsets"])
        if not _check_shape(problems, file, f"map_{layer}_points", pts, [None, 2]):
            continue
        if not np.all(np.isfinite(pts)):
            problems.append(Problem(file, f"map_{layer}_points", "contains NaN or inf"))
        if (off.ndim != 1 or len(off) < 1 or off[0] != 0 or off[-1] != len(pts) or np.any(np.diff(off) < 2)):
            problems.append(Problem(file, f"map_{layer}_offsets", "must start at 0, end at the point count and give "
                                    "every polyline at least 2 points"))
        lane_counts[layer] = len(off) - 1
    if len({lane_counts.get(k) for k in ("lane_centerline", "lane_left", "lane_right")}) > 1:
        problems.append(Problem(file, "map_lane_left", "lane_centerline, lane_left and lane_right must have the same "
                                "number of polylines"))
    present = [k for k in _CAMERA if k in arrays]
    if present and len(present) != len(_CAMERA):
        for k in sorted(set(_CAMERA) - set(present)):
            problems.append(Problem(file, k, "missing field (camera fields come all together or not at all)"))
    elif present:
        names = np.asarray(arrays["camera_name"])
        C = len(names)
        _check_shape(problems, file, "camera_intrinsics", arrays["camera_intrinsics"], [C, 3, 3])
        _check_shape(problems, file, "camera_extrinsics", arrays["camera_extrinsics"], [C, 4, 4])
        _check_shape(problems, file, "camera_hw", arrays["camera_hw"], [C, 2])
        images = np.asarray(arrays["camera_image"])
        if _check_shape(problems, file, "camera_image", images, [C, T]) and root is not None:
            for c, t in np.ndindex(images.shape):
                if not (root / str(images[c, t])).is_file():
                    problems.append(Problem(file, "camera_image", f"missing image file {images[c, t]} "
                                            f"(camera {names[c]}, frame {t})"))
                    break
    return problems


def validate_file(path: str | os.PathLike, root: str | os.PathLike | None = None) -> list[Problem]:
    """Validate one ``.npz`` scene file; ``root`` (default: its folder) resolves image paths."""
    path = Path(path)
    try:
        arrays = _load_arrays(path)
    except SceneError as err:
        return [Problem(str(path), "file", str(err).split(": file: ", 1)[-1])]
    return validate_arrays(arrays, str(path), Path(root) if root is not None else path.parent)


def read_scene(path: str | os.PathLike, root: str | os.PathLike | None = None, validate: bool = True) -> Scene:
    """Read and (by default) validate one scene; raises ``SceneError`` naming the file and fields."""
    path = Path(path)
    arrays = _load_arrays(path)
    if validate:
        problems = validate_arrays(arrays, str(path), None if root is None else Path(root))
        if problems:
            raise SceneError("invalid scene:\n  " + "\n  ".join(map(str, problems)))
    return _scene_from_arrays(arrays)


@dataclass(frozen=True)
class IndexEntry:
    """One row of a dataset's ``index.json``."""

    scene_id: str
    split: str
    file: str
    num_frames: int
    frame_rate: float
    source: str


class SceneIndex:
    """The scenes of one dataset folder, listed from ``index.json`` without opening any scene."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        index_path = self.root / INDEX_FILE
        if not index_path.is_file():
            raise SceneError(f"{index_path}: file: no scene index; run `python -m roxdrive.scenes index {self.root}`")
        try:
            rows = json.loads(index_path.read_text())
            self.entries = [IndexEntry(**row) for row in rows["scenes"]]
        except (json.JSONDecodeError, KeyError, TypeError) as err:
            raise SceneError(f"{index_path}: file: corrupt scene index ({err})") from err

    def split(self, name: str) -> list[IndexEntry]:
        return [e for e in self.entries if e.split == name]

    def read(self, entry: IndexEntry, validate: bool = True) -> Scene:
        return read_scene(self.root / entry.file, root=self.root, validate=validate)

    def __len__(self) -> int:
        return len(self.entries)


def write_index(root: str | os.PathLike) -> Path:
    """(Re)build ``index.json`` from the ``.npz`` scenes in ``root`` (reads only their small fields)."""
    root = Path(root)
    rows = []
    for path in sorted(root.rglob("*.npz")):
        try:
            with np.load(path, allow_pickle=False) as data:
                rows.append(dict(scene_id=str(data["scene_id"]), split=str(data["split"]),
                                 file=str(path.relative_to(root)), num_frames=int(len(data["timestamps"])),
                                 frame_rate=float(data["frame_rate"]), source=str(data["source"])))
        except (zipfile.BadZipFile, OSError, KeyError, ValueError, EOFError) as err:
            raise SceneError(f"{path}: file: cannot index unreadable scene ({err})") from err
    tmp = root / (INDEX_FILE + ".tmp")
    tmp.write_text(json.dumps({"schema_version": SCHEMA_VERSION, "scenes": rows}, indent=0))
    os.replace(tmp, root / INDEX_FILE)
    return root / INDEX_FILE


def validate_dir(root: str | os.PathLike) -> list[Problem]:
    """Validate every scene file of a dataset folder, and that the index lists exactly those files."""
    root = Path(root)
    files = sorted(root.rglob("*.npz"))
    problems: list[Problem] = []
    if not files:
        problems.append(Problem(str(root), "file", "no .npz scene files found"))
    for path in files:
        problems.extend(validate_file(path, root))
    try:
        listed = {e.file for e in SceneIndex(root).entries}
        on_disk = {str(p.relative_to(root)) for p in files}
        for f in sorted(listed - on_disk):
            problems.append(Problem(str(root / INDEX_FILE), "scenes", f"lists {f}, which does not exist"))
        for f in sorted(on_disk - listed):
            problems.append(Problem(str(root / INDEX_FILE), "scenes", f"does not list {f}"))
    except SceneError as err:
        problems.append(Problem(str(root / INDEX_FILE), "file", str(err).split(": file: ", 1)[-1]))
    return problems


def driving_commands(ego_xyyaw: np.ndarray, frame_rate: float, horizon_s: float = 3.0,
                     threshold_m: float = 2.0) -> np.ndarray:
    """Per-frame driving command from the expert future (as in the nuScenes planning literature).

    ``ego_xyyaw [T, 3]`` global x, y, yaw. The command at frame t looks at the pose ``horizon_s``
    later (clamped to the last frame) in frame t's ego frame: lateral offset y > ``threshold_m`` is
    left (0), y < -``threshold_m`` is right (2), otherwise straight (1). Returns ``[T] int8``.
    """
    xyyaw = np.asarray(ego_xyyaw, dtype=np.float64)
    T = len(xyyaw)
    future = np.minimum(np.arange(T) + int(round(horizon_s * frame_rate)), T - 1)
    delta = xyyaw[future, :2] - xyyaw[:, :2]
    lateral = -np.sin(xyyaw[:, 2]) * delta[:, 0] + np.cos(xyyaw[:, 2]) * delta[:, 1]
    cmd = np.full(T, 1, dtype=np.int8)
    cmd[lateral > threshold_m] = 0
    cmd[lateral < -threshold_m] = 2
    return cmd
