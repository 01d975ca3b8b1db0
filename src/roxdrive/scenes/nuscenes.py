"""nuScenes v1.0 (official on-disk layout) -> canonical scenes at 12 Hz (paper Sec. 5: datasets).

Reads the v1.0 JSON tables and the map expansion directly (no nuscenes-devkit). Per scene:

* **timeline**: every CAM_FRONT ``sample_data`` of the scene (keyframes and sweeps; a sweep belongs to
  the sample after it) from its first to its last keyframe, each frame with its own ``ego_pose``;
  timestamps are seconds since the first frame. The other five cameras are matched to each frame by
  nearest timestamp. Images stay in the dataroot: ``out/samples`` and ``out/sweeps`` are symlinks to
  the dataroot's folders and ``camera_image`` holds the nuScenes ``filename`` (valid relative to both).
* **agents** (track id = ``instance_token``): an annotation belongs to its ``sample`` and holds at the
  sample's ``timestamp`` (the sample clock), which differs from its CAM_FRONT keyframe's timestamp (the
  camera clock) by up to tens of milliseconds. As in the devkit's ``NuScenes.get_boxes``, each frame
  between two annotations takes the box interpolated at its own camera timestamp on the sample clock
  (centre linear, rotation slerped, the time clamped into the pair's interval), and an annotated frame
  takes its annotation unchanged (``agent_keyframe`` marks those frames). ``agent_valid`` is True from an
  instance's first to its last annotated frame (no extrapolation) and the pose is zero elsewhere.
* **map** (``maps/expansion/<location>.json``), cropped to ``map_radius_m`` around the ego path:
  ``boundary`` = exteriors and interiors of the drivable surface (default: the union of the
  ``road_segment`` and ``lane`` polygons; ``surface="drivable_area"`` uses the drivable-area polygons),
  ``drivable`` = the rings of the cropped surface, ``divider`` = lane and road dividers, and one entry per
  ``lane`` in ``lane_centerline`` (discretised ``arcline_path_3``) / ``lane_left`` / ``lane_right``
  (the lane's left / right divider segments, oriented along the centerline).
* **split**: the official scene lists of the nuScenes devkit (``nuscenes/utils/splits.py``): 700 train /
  150 val for v1.0-trainval, ``mini_train`` / ``mini_val`` for v1.0-mini.
* **command** per frame from the expert future (``roxdrive.scenes.driving_commands``).
"""

from __future__ import annotations

import functools
import json
import math
import os
from collections import defaultdict
from collections.abc import Iterator
from concurrent.futures import FIRST_EXCEPTION, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import shapely
from tqdm import tqdm

from roxdrive.geometry import wrap_angle
from roxdrive.scenes import Polylines, Scene, driving_commands, write_index, write_scene

FRAME_RATE = 12.0
#: camera channels in the order stored in ``camera_name`` (CAM_FRONT first).
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
#: Renault Zoe length, width (with mirrors, as in the paper's appendix), height in metres.
EGO_SIZE = (4.084, 1.85, 1.562)
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
          "instance", "category", "log")
VERSIONS = ("v1.0-trainval", "v1.0-mini")
SCENES_DIR = "scenes"
Surface = Literal["road_lane", "drivable_area"]

#: nuScenes category prefix -> canonical category; the longest matching prefix wins, anything else is "other".
CATEGORY_MAP = {
    "vehicle.car": "car",
    "vehicle.truck": "truck",
    "vehicle.trailer": "truck",
    "vehicle.construction": "truck",
    "vehicle.bus": "bus",
    "human.pedestrian": "pedestrian",
    "vehicle.bicycle": "cyclist",
    "vehicle.motorcycle": "motorcycle",
    "movable_object.barrier": "barrier",
    "movable_object.trafficcone": "cone",
}


def _expand(ranges: str) -> tuple[str, ...]:
    """``"1-3 7"`` -> ``("scene-0001", "scene-0002", "scene-0003", "scene-0007")``."""
    names = []
    for part in ranges.split():
        lo, _, hi = part.partition("-")
        names += [f"scene-{n:04d}" for n in range(int(lo), int(hi or lo) + 1)]
    return tuple(names)


#: official v1.0-trainval split (nuscenes-devkit ``nuscenes/utils/splits.py`` ``train`` / ``val``),
#: written as scene-number ranges; 700 and 150 scenes.
TRAIN_SCENES = _expand(
    "1-2 4-11 19-34 41-76 120-135 138-139 149-152 154-155 157-168 170-185 187-188 190-196 199-200 202-204 "
    "206-214 218-220 222 224-264 283-306 315-318 321 323-324 328 347-386 388-403 405-408 410-459 461-465 "
    "467-469 471-472 474-480 499-502 504-515 517-518 525-539 541-546 566 568 570-578 580 582-600 639-679 681 "
    "683-689 695-698 700-701 703-719 726-728 730-731 733-741 744 746-747 749-752 757-765 767-769 786-787 "
    "789-792 803-806 808-813 815-817 819-822 847-856 858 860-866 868-873 875-878 880 882-903 945 947 949 "
    "952-953 955-961 975-984 988-992 994-1025 1044-1058 1074-1102 1104-1110")
VAL_SCENES = _expand(
    "3 12-18 35-36 38-39 92-110 221 268-278 329-332 344-346 519-524 552-565 625-627 629-630 632-638 770-771 "
    "775 777-778 780-784 794-800 802 904-917 919-931 962-963 966-969 971-972 1059-1073")
MINI_TRAIN_SCENES = _expand("61 553 655 757 796 1077 1094 1100")
MINI_VAL_SCENES = _expand("103 916")


class NuScenesError(ValueError):
    """The nuScenes input is missing or malformed; the message starts with the offending file."""


def official_split(version: str) -> dict[str, str]:
    """Scene name -> ``train`` | ``val`` for ``version`` (the nuScenes devkit's official scene lists)."""
    if version == "v1.0-trainval":
        train, val = TRAIN_SCENES, VAL_SCENES
    elif version == "v1.0-mini":
        train, val = MINI_TRAIN_SCENES, MINI_VAL_SCENES
    else:
        raise ValueError(f"version={version!r}: choose one of {VERSIONS}")
    return {**{n: "train" for n in train}, **{n: "val" for n in val}}


def canonical_category(name: str) -> str:
    """Canonical category (``roxdrive.scenes.CATEGORIES``) of a nuScenes category name such as ``vehicle.bus.rigid``."""
    best = max((p for p in CATEGORY_MAP if name == p or name.startswith(p + ".")), key=len, default=None)
    return CATEGORY_MAP[best] if best else "other"


# ------------------------------------------------------------------------------------------- geometry
def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` of unit quaternions ``q [..., 4]`` in nuScenes order (w, x, y, z).

    Column-vector convention (``v' = R v``); ``q`` is normalised first. (nuScenes ``rotation`` fields.)
    """
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def pose_matrix(translation: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """SE(3) ``[..., 4, 4]`` from ``translation [..., 3]`` (m) and quaternion ``rotation [..., 4]`` (w, x, y, z).

    For an ``ego_pose`` record this is ego-to-global; for a ``calibrated_sensor`` record sensor-to-ego.
    """
    translation = np.asarray(translation, dtype=np.float64)
    out = np.zeros(translation.shape[:-1] + (4, 4))
    out[..., :3, :3] = quaternion_to_matrix(rotation)
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw ``[...]`` (rad, counter-clockwise about +z, in [-pi, pi)) of quaternions ``q [..., 4]`` (w, x, y, z)."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return wrap_angle(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def slerp(q0: np.ndarray, q1: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Spherical linear interpolation ``[..., 4]`` from ``q0`` (f = 0) to ``q1`` (f = 1) along the shorter arc.

    ``q0, q1 [..., 4]`` unit quaternions (w, x, y, z), ``f [...]`` fractions; q and -q are the same rotation,
    so taking the shorter arc makes a yaw of pi - 0.1 -> -pi + 0.1 pass through pi, not through 0.
    """
    q0, q1 = np.asarray(q0, dtype=np.float64), np.asarray(q1, dtype=np.float64)
    f = np.asarray(f, dtype=np.float64)[..., None]
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    small = theta < 1e-8
    sin_theta = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1 - f, np.sin((1 - f) * theta) / sin_theta)
    w1 = np.where(small, f, np.sin(f * theta) / sin_theta)
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=-1, keepdims=True)


def interpolate_track(knot_t: np.ndarray, knot_frame: np.ndarray, centre: np.ndarray, rotation: np.ndarray,
                      t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Box poses of one instance at the frames ``t`` from its annotations (global frame; devkit ``get_boxes``).

    ``knot_t [K]`` strictly increasing annotation times on the sample clock (s), ``knot_frame [K]`` strictly
    increasing indices into ``t`` of the annotated frames, ``centre [K, 3]`` box centres (m), ``rotation [K, 4]``
    quaternions (w, x, y, z), ``t [T]`` frame times on the camera clock (s, same origin as ``knot_t``).
    Frame ``knot_frame[k]`` gets annotation ``k`` unchanged; a frame between ``knot_frame[k]`` and
    ``knot_frame[k + 1]`` gets the centre linear and the rotation slerped at ``t`` in ``[knot_t[k], knot_t[k + 1]]``
    (``t`` clamped into it); frames before ``knot_frame[0]`` or after ``knot_frame[-1]`` are invalid.
    Returns ``pose [T, 4]`` (x, y, z, yaw; zeros where invalid) and ``valid [T]`` bool.
    """
    knot_t, t = np.asarray(knot_t, dtype=np.float64), np.asarray(t, dtype=np.float64)
    knot_frame = np.asarray(knot_frame, dtype=np.int64)
    centre, rotation = np.asarray(centre, dtype=np.float64), np.asarray(rotation, dtype=np.float64)
    if np.any(np.diff(knot_t) <= 0):
        raise ValueError("knot_t: annotation times must be strictly increasing")
    if np.any(np.diff(knot_frame) <= 0) or knot_frame[0] < 0 or knot_frame[-1] >= len(t):
        raise ValueError(f"knot_frame: annotated frames must be strictly increasing indices into {len(t)} frames")
    frame = np.arange(len(t))
    valid = (frame >= knot_frame[0]) & (frame <= knot_frame[-1])
    pose = np.zeros((len(t), 4))
    if len(knot_t) == 1:
        pose[valid] = np.concatenate([centre[0], quaternion_yaw(rotation[0])[None]])
        return pose, valid
    fv = frame[valid]
    k = np.clip(np.searchsorted(knot_frame, fv, side="right") - 1, 0, len(knot_t) - 2)  # segment [k, k+1]
    f = np.clip((t[fv] - knot_t[k]) / (knot_t[k + 1] - knot_t[k]), 0.0, 1.0)
    f = np.where(fv == knot_frame[k], 0.0, np.where(fv == knot_frame[k + 1], 1.0, f))  # annotated: unchanged
    pose[valid, :3] = centre[k] + f[:, None] * (centre[k + 1] - centre[k])
    pose[valid, 3] = quaternion_yaw(slerp(rotation[k], rotation[k + 1], f))
    return pose, valid


def nearest_indices(reference: np.ndarray, times: np.ndarray) -> np.ndarray:
    """For each ``reference [T]`` time the index into sorted ``times [N]`` (N >= 1) of the nearest one (ties: earlier)."""
    reference, times = np.asarray(reference), np.asarray(times)
    right = np.clip(np.searchsorted(times, reference), 0, len(times) - 1)
    left = np.maximum(right - 1, 0)
    return np.where(np.abs(reference - times[left]) <= np.abs(times[right] - reference), left, right)


def arcline_to_polyline(path: dict, resolution_m: float = 0.5) -> np.ndarray:
    """Points ``[n, 2]`` (global x, y in m) along one map-expansion ``arcline_path_3`` record.

    The record is a Dubins path: ``start_pose`` (x, y, yaw rad), ``shape`` (three letters, L = left arc,
    S = straight, R = right arc, each arc of ``radius`` m) and ``segment_length`` (three arc lengths, m).
    Points are spaced at most ``resolution_m`` along the path and include both ends.
    """
    x0, y0, yaw0 = (float(v) for v in path["start_pose"])
    lengths = np.asarray(path["segment_length"], dtype=np.float64)
    curvature = np.array([{"L": 1.0, "S": 0.0, "R": -1.0}[c] for c in path["shape"]]) / float(path["radius"])
    total = float(lengths.sum())
    s = np.linspace(0.0, total, max(2, math.ceil(total / resolution_m) + 1))
    seg = np.minimum(np.searchsorted(np.cumsum(lengths), s, side="left"), 2)
    starts = np.zeros((3, 3))  # pose (x, y, yaw) at the start of each segment
    starts[0] = (x0, y0, yaw0)
    for i in range(2):
        starts[i + 1] = _arc_advance(starts[i], curvature[i], lengths[i])
    u = s - np.concatenate([[0.0], np.cumsum(lengths)])[seg]
    return _arc_advance(starts[seg].T, curvature[seg], u).T[:, :2]


def _arc_advance(pose: np.ndarray, curvature: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Pose ``[3, ...]`` after driving arc length ``u`` at constant ``curvature`` (1/m) from ``pose [3, ...]``."""
    x, y, yaw = pose
    k = np.asarray(curvature, dtype=np.float64)
    straight = np.abs(k) < 1e-12
    k_safe = np.where(straight, 1.0, k)
    fwd = np.where(straight, u, np.sin(k * u) / k_safe)  # displacement in the start heading's frame
    left = np.where(straight, 0.0, (1 - np.cos(k * u)) / k_safe)
    return np.stack([x + np.cos(yaw) * fwd - np.sin(yaw) * left, y + np.sin(yaw) * fwd + np.cos(yaw) * left,
                     yaw + k * u])


# ------------------------------------------------------------------------------------------------ map
@dataclass
class ExpansionMap:
    """One location's map expansion as shapely geometry (global frame, metres)."""

    file: str
    road_lane: np.ndarray  # [P] Polygon: road_segment and lane polygons
    drivable_area: np.ndarray  # [Q] Polygon: drivable_area polygons
    dividers: np.ndarray  # [D] LineString: lane_divider and road_divider lines
    lane_centerline: np.ndarray  # [N] LineString, one per lane with a centerline and both dividers
    lane_left: list[np.ndarray]  # N x [m, 2]
    lane_right: list[np.ndarray]  # N x [m, 2]


def _orient_along(line: np.ndarray, centerline: np.ndarray) -> np.ndarray:
    """``line [m, 2]`` reversed when it runs against ``centerline [n, 2]`` (end-to-end directions)."""
    return line[::-1] if np.dot(line[-1] - line[0], centerline[-1] - centerline[0]) < 0 else line


@functools.lru_cache(maxsize=8)
def load_expansion_map(file: str) -> ExpansionMap:
    """Parse ``maps/expansion/<location>.json`` (node / line / polygon tables and the layers using them)."""
    data = _read_json(Path(file))
    try:
        node = {n["token"]: (n["x"], n["y"]) for n in data["node"]}
        line = {r["token"]: np.array([node[t] for t in r["node_tokens"]], dtype=np.float64) for r in data["line"]}

        def polygon(token: str):
            rec = polygons[token]
            holes = [[node[t] for t in h["node_tokens"]] for h in rec.get("holes", [])]
            return shapely.Polygon([node[t] for t in rec["exterior_node_tokens"]], holes)

        polygons = {r["token"]: r for r in data["polygon"]}
        road_lane = [polygon(r["polygon_token"]) for r in data["road_segment"] + data["lane"]]
        drivable = [polygon(t) for r in data["drivable_area"] for t in r["polygon_tokens"]]
        dividers = [line[r["line_token"]] for r in data["lane_divider"] + data["road_divider"]]
        arclines = data.get("arcline_path_3", {})
        centre, left, right = [], [], []
        for lane in data["lane"]:
            sides = [np.array([node[s["node_token"]] for s in lane[key]], dtype=np.float64).reshape(-1, 2)
                     for key in ("left_lane_divider_segments", "right_lane_divider_segments")]
            if lane["token"] not in arclines or min(len(s) for s in sides) < 2:
                continue
            cl = np.concatenate([arcline_to_polyline(p) for p in arclines[lane["token"]]])
            cl = cl[np.concatenate([[True], np.any(np.abs(np.diff(cl, axis=0)) > 1e-9, axis=1)])]
            centre.append(cl)
            left.append(_orient_along(sides[0], cl))
            right.append(_orient_along(sides[1], cl))
    except (KeyError, TypeError, IndexError) as err:
        raise NuScenesError(f"{file}: malformed map expansion ({type(err).__name__}: {err})") from err
    return ExpansionMap(file, _valid_polygons(road_lane), _valid_polygons(drivable),
                        _linestrings(dividers), _linestrings(centre), left, right)


def _linestrings(lines: list[np.ndarray]) -> np.ndarray:
    """``[N]`` object array of LineStrings from ``N`` point arrays ``[n_i, 2]``."""
    out = np.empty(len(lines), dtype=object)
    out[:] = [shapely.LineString(line) for line in lines]
    return out


def _valid_polygons(polys: list) -> np.ndarray:
    """``[P]`` valid polygons: invalid input rings are repaired with ``make_valid`` (polygonal parts kept)."""
    arr = np.array(polys, dtype=object)
    if len(arr) == 0:
        return arr
    arr = np.where(shapely.is_valid(arr), arr, shapely.make_valid(arr))
    parts = shapely.get_parts(arr)
    return parts[shapely.get_type_id(parts) == shapely.GeometryType.POLYGON]


def _lines(geom) -> list[np.ndarray]:
    """The LineStrings (>= 2 points) inside a geometry (points from tangent intersections are dropped)."""
    parts = shapely.get_parts(shapely.line_merge(geom) if geom.geom_type == "MultiLineString" else geom)
    keep = parts[(shapely.get_type_id(parts) == shapely.GeometryType.LINESTRING) & (shapely.get_num_points(parts) >= 2)]
    return [shapely.get_coordinates(g) for g in keep]


def crop_map(nmap: ExpansionMap, ego_xy: np.ndarray, radius_m: float = 80.0, surface: Surface = "road_lane"
             ) -> dict[str, Polylines]:
    """Canonical map layers within ``radius_m`` of the ego path ``ego_xy [T, 2]`` (global frame, metres).

    ``boundary``: exteriors and interiors of the union of the ``surface`` polygons, clipped to the region
    (the clip introduces no boundary of its own); ``drivable``: the closed rings of the clipped surface;
    ``divider``: clipped divider lines; lanes: every lane whose centerline enters the region, uncut.
    The region's round ends are polygons of 128 edges per circle (within 0.03 % of ``radius_m``).
    """
    if radius_m <= 0:
        raise ValueError(f"radius_m={radius_m}: must be positive")
    if surface not in ("road_lane", "drivable_area"):
        raise ValueError(f"surface={surface!r}: choose road_lane or drivable_area")
    region = shapely.LineString(np.asarray(ego_xy, dtype=np.float64)).buffer(radius_m, quad_segs=32)
    polys = nmap.road_lane if surface == "road_lane" else nmap.drivable_area
    polys = polys[shapely.intersects(polys, region)] if len(polys) else polys
    union = shapely.union_all(polys)
    boundary = _lines(shapely.intersection(union.boundary, region)) if not union.is_empty else []
    rings = []
    for poly in shapely.get_parts(shapely.intersection(union, region)):
        if poly.geom_type == "Polygon":
            rings += [shapely.get_coordinates(r) for r in [poly.exterior, *poly.interiors]]
    dividers = []
    if len(nmap.dividers):
        for geom in shapely.intersection(nmap.dividers[shapely.intersects(nmap.dividers, region)], region):
            dividers += _lines(geom)
    lanes = np.flatnonzero(shapely.intersects(nmap.lane_centerline, region)) if len(nmap.lane_centerline) else []
    return {
        "boundary": Polylines.from_list(boundary),
        "divider": Polylines.from_list(dividers),
        "lane_centerline": Polylines.from_list([shapely.get_coordinates(nmap.lane_centerline[i]) for i in lanes]),
        "lane_left": Polylines.from_list([nmap.lane_left[i] for i in lanes]),
        "lane_right": Polylines.from_list([nmap.lane_right[i] for i in lanes]),
        "drivable": Polylines.from_list(rings),
    }


# --------------------------------------------------------------------------------------------- tables
def _read_json(path: Path):
    if not path.is_file():
        raise NuScenesError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise NuScenesError(f"{path}: not valid JSON ({err})") from err


def load_tables(dataroot: str | os.PathLike, version: str) -> dict[str, list[dict]]:
    """The v1.0 tables (``TABLES``) of ``dataroot/version/*.json``; a missing or broken table names its file."""
    if version not in VERSIONS:
        raise ValueError(f"version={version!r}: choose one of {VERSIONS}")
    folder = Path(dataroot) / version
    if not folder.is_dir():
        raise NuScenesError(f"{folder}: no table folder for version {version} under dataroot {dataroot}")
    return {name: _read_json(folder / f"{name}.json") for name in TABLES}


@dataclass
class SceneSource:
    """Everything one worker needs to convert one scene (gathered from the tables in the main process)."""

    name: str
    split: str
    map_file: str
    sample_data_file: str
    frame_us: np.ndarray  # [T] int64 CAM_FRONT timestamps (microseconds)
    ego_translation: np.ndarray  # [T, 3]
    ego_rotation: np.ndarray  # [T, 4] (w, x, y, z)
    camera_name: list[str]  # C channels, CAM_FRONT first
    camera_file: np.ndarray  # [C, T] str, relative to the dataroot
    camera_token: np.ndarray  # [C, T] str, sample_data tokens (for error messages)
    camera_translation: np.ndarray  # [C, 3] camera-to-ego
    camera_rotation: np.ndarray  # [C, 4]
    camera_intrinsic: np.ndarray  # [C, 3, 3]
    camera_hw: np.ndarray  # [C, 2]
    agent_id: list[str]  # A instance tokens
    agent_category: list[str]  # A nuScenes category names
    agent_frames: list[np.ndarray]  # A x [K] frame indices of the annotations
    agent_us: list[np.ndarray]  # A x [K] int64 sample timestamps of the annotations (microseconds)
    agent_translation: list[np.ndarray]  # A x [K, 3]
    agent_rotation: list[np.ndarray]  # A x [K, 4]
    agent_size_wlh: list[np.ndarray]  # A x [K, 3]


def scene_sources(tables: dict[str, list[dict]], dataroot: str | os.PathLike, version: str,
                  only: set[str] | None = None) -> Iterator[SceneSource]:
    """Join the tables into one ``SceneSource`` per scene (in ``scene`` table order; ``only``: these names)."""
    folder = Path(dataroot) / version
    sd_file = str(folder / "sample_data.json")
    split_of = official_split(version)
    try:
        channel_of = {s["token"]: s["channel"] for s in tables["sensor"]}
        calib = {c["token"]: c for c in tables["calibrated_sensor"]}
        sample_scene = {s["token"]: s["scene_token"] for s in tables["sample"]}
        sample_us = {s["token"]: s["timestamp"] for s in tables["sample"]}
        location = {g["token"]: g["location"] for g in tables["log"]}
        category = {c["token"]: c["name"] for c in tables["category"]}
        instance_cat = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
        by_scene: dict[tuple[str, str], list[dict]] = defaultdict(list)
        for sd in tables["sample_data"]:
            ch = channel_of[calib[sd["calibrated_sensor_token"]]["sensor_token"]]
            if ch in CAMERAS:
                by_scene[(sample_scene[sd["sample_token"]], ch)].append(sd)
        ann_by_scene: dict[str, list[dict]] = defaultdict(list)
        for ann in tables["sample_annotation"]:
            ann_by_scene[sample_scene[ann["sample_token"]]].append(ann)
        wanted = [s for s in tables["scene"] if only is None or s["name"] in only]
        needed = {r["ego_pose_token"] for s in wanted for r in by_scene.get((s["token"], "CAM_FRONT"), [])}
        ego = {e["token"]: e for e in tables["ego_pose"] if e["token"] in needed}
    except KeyError as err:
        raise NuScenesError(f"{folder}: tables reference a missing token or field {err}") from err
    for scene in wanted:
        name = scene["name"]
        if name not in split_of:
            raise NuScenesError(f"{folder / 'scene.json'}: scene {name} is in neither official split of {version}")
        loc = location[scene["log_token"]]
        cams = {ch: sorted(by_scene.get((scene["token"], ch), []), key=lambda r: r["timestamp"]) for ch in CAMERAS}
        front = cams["CAM_FRONT"]
        key_idx = [i for i, r in enumerate(front) if r["is_key_frame"]]
        if len(key_idx) < 2:
            raise NuScenesError(f"{sd_file}: scene {name} has {len(key_idx)} CAM_FRONT keyframes, needs at least 2")
        front = front[key_idx[0] : key_idx[-1] + 1]
        frame_us = np.array([r["timestamp"] for r in front], dtype=np.int64)
        if np.any(np.diff(frame_us) <= 0):
            raise NuScenesError(f"{sd_file}: scene {name}: CAM_FRONT timestamps are not strictly increasing")
        frame_of_sample = {r["sample_token"]: i for i, r in enumerate(front) if r["is_key_frame"]}
        names = [ch for ch in CAMERAS if cams[ch]]
        files, tokens, cal = [], [], []
        for ch in names:
            recs = cams[ch]
            idx = nearest_indices(frame_us, np.array([r["timestamp"] for r in recs], dtype=np.int64))
            files.append([recs[i]["filename"] for i in idx])
            tokens.append([recs[i]["token"] for i in idx])
            cal_tokens = {recs[i]["calibrated_sensor_token"] for i in idx}
            if len(cal_tokens) != 1:
                raise NuScenesError(f"{sd_file}: scene {name}: {ch} changes calibrated_sensor within the scene")
            cal.append((calib[cal_tokens.pop()], recs[idx[0]]))
        tracks: dict[str, list[dict]] = defaultdict(list)
        for ann in ann_by_scene.get(scene["token"], []):
            tracks[ann["instance_token"]].append(ann)
        agents = []
        for inst, anns in tracks.items():
            missing = [a["sample_token"] for a in anns if a["sample_token"] not in frame_of_sample]
            if missing:
                raise NuScenesError(f"{sd_file}: scene {name}: sample {missing[0]} has no CAM_FRONT keyframe")
            anns = sorted(anns, key=lambda a: frame_of_sample[a["sample_token"]])
            agents.append((inst, instance_cat[inst], anns))
        yield SceneSource(
            name=name, split=split_of[name],
            map_file=str(Path(dataroot) / "maps" / "expansion" / f"{loc}.json"), sample_data_file=sd_file,
            frame_us=frame_us,
            ego_translation=np.array([ego[r["ego_pose_token"]]["translation"] for r in front], dtype=np.float64),
            ego_rotation=np.array([ego[r["ego_pose_token"]]["rotation"] for r in front], dtype=np.float64),
            camera_name=names, camera_file=np.array(files, dtype=str), camera_token=np.array(tokens, dtype=str),
            camera_translation=np.array([c["translation"] for c, _ in cal], dtype=np.float64).reshape(-1, 3),
            camera_rotation=np.array([c["rotation"] for c, _ in cal], dtype=np.float64).reshape(-1, 4),
            camera_intrinsic=np.array([c["camera_intrinsic"] for c, _ in cal], dtype=np.float64).reshape(-1, 3, 3),
            camera_hw=np.array([[r["height"], r["width"]] for _, r in cal], dtype=np.int64).reshape(-1, 2),
            agent_id=[a[0] for a in agents], agent_category=[a[1] for a in agents],
            agent_frames=[np.array([frame_of_sample[x["sample_token"]] for x in a[2]]) for a in agents],
            agent_us=[np.array([sample_us[x["sample_token"]] for x in a[2]], dtype=np.int64) for a in agents],
            agent_translation=[np.array([x["translation"] for x in a[2]], dtype=np.float64) for a in agents],
            agent_rotation=[np.array([x["rotation"] for x in a[2]], dtype=np.float64) for a in agents],
            agent_size_wlh=[np.array([x["size"] for x in a[2]], dtype=np.float64) for a in agents],
        )


# ------------------------------------------------------------------------------------------ conversion
def build_scene(src: SceneSource, dataroot: str | os.PathLike, map_radius_m: float = 80.0,
                surface: Surface = "road_lane", command_threshold_m: float = 2.0,
                command_horizon_s: float = 3.0) -> Scene:
    """The canonical ``Scene`` of one ``SceneSource`` (checks that every camera image exists)."""
    root = Path(dataroot)
    for c, t in np.ndindex(src.camera_file.shape):
        if not (root / src.camera_file[c, t]).is_file():
            raise NuScenesError(f"{src.sample_data_file}: sample_data {src.camera_token[c, t]} points at a missing "
                                f"image {root / src.camera_file[c, t]}")
    t = (src.frame_us - src.frame_us[0]) / 1e6  # [T] camera clock: s since the first frame
    ego_pose = pose_matrix(src.ego_translation, src.ego_rotation)  # [T, 4, 4] ego-to-global
    T, A = len(t), len(src.agent_id)
    agent_pose, agent_valid = np.zeros((A, T, 4)), np.zeros((A, T), dtype=bool)
    agent_keyframe, agent_size = np.zeros((A, T), dtype=bool), np.zeros((A, 3), dtype=np.float32)
    for a in range(A):
        frames = src.agent_frames[a]
        knot_t = (src.agent_us[a] - src.frame_us[0]) / 1e6  # [K] sample clock, same origin as t
        try:
            agent_pose[a], agent_valid[a] = interpolate_track(knot_t, frames, src.agent_translation[a],
                                                              src.agent_rotation[a], t)
        except ValueError as err:
            raise NuScenesError(f"{src.sample_data_file}: scene {src.name}: instance {src.agent_id[a]}: {err}") from err
        agent_keyframe[a, frames] = True
        agent_size[a] = np.median(src.agent_size_wlh[a][:, [1, 0, 2]], axis=0)  # (w, l, h) -> (l, w, h)
    scene = Scene(
        scene_id=src.name, split=src.split, source="nuscenes", frame_rate=FRAME_RATE, timestamps=t,
        ego_pose=ego_pose, ego_size=np.array(EGO_SIZE, dtype=np.float32), command=np.zeros(T, dtype=np.int8),
        agent_id=np.array(src.agent_id, dtype=str), agent_category=np.array(
            [canonical_category(c) for c in src.agent_category], dtype=str),
        agent_size=agent_size, agent_pose=agent_pose, agent_valid=agent_valid, agent_keyframe=agent_keyframe,
        map=crop_map(load_expansion_map(src.map_file), ego_pose[:, :2, 3], map_radius_m, surface),
        camera_name=np.array(src.camera_name, dtype=str), camera_intrinsics=src.camera_intrinsic,
        camera_extrinsics=pose_matrix(src.camera_translation, src.camera_rotation),
        camera_image=src.camera_file, camera_hw=src.camera_hw,
    )
    scene.command = driving_commands(scene.ego_xyyaw(), FRAME_RATE, horizon_s=command_horizon_s,
                                     threshold_m=command_threshold_m)
    return scene


def _convert_one(src: SceneSource, dataroot: str, out: str, options: dict) -> str:
    """Worker: build one scene and write it atomically to ``out/scenes/<name>.npz``."""
    path = Path(out) / SCENES_DIR / f"{src.name}.npz"
    write_scene(build_scene(src, dataroot, **options), path)
    return src.name


def _link_images(dataroot: Path, out: Path) -> None:
    """``out/samples`` and ``out/sweeps`` -> the dataroot's folders, so ``camera_image`` resolves from ``out``."""
    for sub in ("samples", "sweeps"):
        link, target = out / sub, (dataroot / sub).resolve()
        if link.is_symlink() and link.resolve() == target:
            continue
        if link.exists() or link.is_symlink():
            raise NuScenesError(f"{link}: exists and is not a symlink to {target}; choose an empty --out folder")
        link.symlink_to(target, target_is_directory=True)


def convert(dataroot: str | os.PathLike, version: str = "v1.0-trainval", out: str | os.PathLike = "data/nuscenes",
            workers: int = 4, map_radius_m: float = 80.0, surface: Surface = "road_lane",
            command_threshold_m: float = 2.0, command_horizon_s: float = 3.0, progress: bool = True) -> list[str]:
    """Convert nuScenes at ``dataroot`` into canonical scenes in ``out`` (resumable); returns the names written.

    Args:
        dataroot: the nuScenes folder holding ``<version>/``, ``samples/``, ``sweeps/`` and ``maps/expansion/``.
        version: ``v1.0-trainval`` (official 700 train / 150 val) or ``v1.0-mini`` (mini_train / mini_val).
        out: output folder: ``scenes/<scene-name>.npz``, ``index.json`` and the ``samples`` / ``sweeps`` links.
        workers: processes of the worker pool; 0 converts in this process.
        map_radius_m: map elements are kept within this distance (m) of the ego path (default 80).
        surface: drivable surface whose outline is ``boundary``: ``road_lane`` (union of road_segment and
            lane polygons, the default) or ``drivable_area``.
        command_threshold_m, command_horizon_s: lateral offset (m) and look-ahead (s) of the driving command.
        progress: show a progress bar.

    Scenes whose ``.npz`` already exists are skipped (files are renamed into place only when complete);
    leftover ``*.npz.tmp`` files of an interrupted run are removed. ``index.json`` is rebuilt at the end.
    """
    problems = []
    if workers < 0:
        problems.append(f"workers={workers}: must be >= 0")
    if map_radius_m <= 0:
        problems.append(f"map_radius_m={map_radius_m}: must be positive")
    if surface not in ("road_lane", "drivable_area"):
        problems.append(f"surface={surface!r}: choose road_lane or drivable_area")
    if command_threshold_m <= 0 or command_horizon_s <= 0:
        problems.append("command_threshold_m and command_horizon_s must be positive")
    if problems:
        raise ValueError("convert: " + "; ".join(problems))
    dataroot, out = Path(dataroot), Path(out)
    tables = load_tables(dataroot, version)
    if out.resolve() == dataroot.resolve():
        raise ValueError(f"out={out}: must not be the dataroot")
    scene_dir = out / SCENES_DIR
    scene_dir.mkdir(parents=True, exist_ok=True)
    for stale in scene_dir.glob("*.npz.tmp"):
        stale.unlink()
    _link_images(dataroot, out)
    todo = {s["name"] for s in tables["scene"]} - {p.stem for p in scene_dir.glob("*.npz")}
    sources = list(scene_sources(tables, dataroot, version, only=todo))
    del tables  # the trainval tables take GBs: free them before the pool starts
    for map_file in sorted({s.map_file for s in sources}):
        if not Path(map_file).is_file():
            users = sorted(s.name for s in sources if s.map_file == map_file)
            raise NuScenesError(f"{map_file}: map expansion file not found (needed by {', '.join(users[:3])}"
                                f"{' ...' if len(users) > 3 else ''}); download the nuScenes map expansion")
    options = dict(map_radius_m=map_radius_m, surface=surface, command_threshold_m=command_threshold_m,
                   command_horizon_s=command_horizon_s)
    done: list[str] = []
    bar = tqdm(total=len(sources), desc=f"nuScenes {version}", unit="scene", disable=not progress)
    if workers == 0:
        for src in sources:
            done.append(_convert_one(src, str(dataroot), str(out), options))
            bar.update()
    elif sources:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures: set[Future] = {pool.submit(_convert_one, s, str(dataroot), str(out), options) for s in sources}
            while futures:
                finished, futures = wait(futures, return_when=FIRST_EXCEPTION)
                for fut in finished:
                    if fut.exception() is not None:
                        pool.shutdown(cancel_futures=True)
                        raise fut.exception()
                    done.append(fut.result())
                    bar.update()
    bar.close()
    write_index(out)
    return sorted(done)
