"""Builder of a tiny nuScenes dataset in the official on-disk layout, with known ground truth.

``dataroot/<version>/*.json`` (the v1.0 tables), ``samples/`` and ``sweeps/`` camera JPEGs and
``maps/expansion/<location>.json``. Per scene: ``keyframes`` samples, one every 6th CAM_FRONT frame
(12 Hz with +/-3 ms jitter; a sample's own timestamp, the LIDAR_TOP one, is ``SAMPLE_OFFSET_US`` after its
CAM_FRONT keyframe: +20 ms for even k, -14 ms for odd k), sweeps in between and ``LEAD`` sweeps before the first keyframe, six
cameras at fixed offsets from CAM_FRONT (CAM_BACK misses one sweep), a LIDAR_TOP keyframe per sample,
and instances that enter and leave. The ego drives at ``SPEED`` along +x (``straight``) or on a circle
of ``TURN_RADIUS`` (``left`` / ``right``); annotation centres and yaws are given per keyframe ``k``.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

SPEED = 5.0  # m/s
TURN_RADIUS = 20.0  # m
LEAD = 2  # CAM_FRONT sweeps before the first keyframe (dropped by the converter)
KEY_EVERY = 6
#: sample timestamp minus its CAM_FRONT keyframe timestamp (us), by keyframe parity: the clocks differ both ways.
SAMPLE_OFFSET_US = (20000, -14000)
CAMERA_OFFSET_US = {"CAM_FRONT": 0, "CAM_FRONT_LEFT": -8000, "CAM_FRONT_RIGHT": 8000, "CAM_BACK": 25000,
                    "CAM_BACK_LEFT": 17000, "CAM_BACK_RIGHT": -17000}
CAMERA_YAW = {"CAM_FRONT": 0.0, "CAM_FRONT_LEFT": 0.96, "CAM_FRONT_RIGHT": -0.96, "CAM_BACK": math.pi,
              "CAM_BACK_LEFT": 1.9, "CAM_BACK_RIGHT": -1.9}
#: CAM_FRONT camera-to-ego rotation (w, x, y, z): camera z -> ego x, camera x -> ego -y, camera y -> ego -z.
FRONT_ROTATION = (0.5, -0.5, 0.5, -0.5)
FRONT_TRANSLATION = (1.70, 0.0, 1.51)
INTRINSIC = [[12.0, 0.0, 8.0], [0.0, 12.0, 4.5], [0.0, 0.0, 1.0]]
IMAGE_HW = (9, 16)
SIZES_WLH = {"vehicle.car": (1.9, 4.6, 1.7), "vehicle.truck": (2.5, 7.0, 3.0), "vehicle.emergency.police": (2.0, 5.0, 1.8),
             "human.pedestrian.adult": (0.7, 0.8, 1.8), "movable_object.trafficcone": (0.4, 0.4, 0.9),
             "vehicle.bus.rigid": (2.9, 11.0, 3.4), "vehicle.bicycle": (0.6, 1.8, 1.3),
             "movable_object.barrier": (2.0, 0.5, 1.0), "vehicle.trailer": (2.6, 9.0, 3.8),
             "vehicle.motorcycle": (0.9, 2.2, 1.5), "vehicle.construction": (2.8, 6.5, 3.2)}
MAP_VERSION = {"singapore-onenorth": "1.3", "boston-seaport": "1.0"}


@dataclass
class Track:
    """One instance: its nuScenes category, annotated keyframes and pose per keyframe k."""

    token: str
    category: str
    keyframes: list[int]
    centre: object  # k -> (x, y, z)
    yaw: object  # k -> yaw (rad)


@dataclass
class FixtureScene:
    name: str
    location: str
    motion: str  # straight | left | right
    tracks: list[Track]
    cam_us: dict[str, list[int]] = field(default_factory=dict)  # channel -> timestamps (all frames)
    cam_files: dict[str, list[str]] = field(default_factory=dict)
    sample_us: list[int] = field(default_factory=list)  # keyframe k -> the sample's timestamp
    dropped_back: int = -1  # CAM_FRONT frame index whose CAM_BACK sweep is missing

    def key_frame_index(self, k: int) -> int:
        """CAM_FRONT frame index (including the lead sweeps) of keyframe k."""
        return LEAD + KEY_EVERY * k


@dataclass
class Fixture:
    root: Path
    version: str
    scenes: dict[str, FixtureScene]


def ego_xyyaw(motion: str, s: float) -> tuple[float, float, float]:
    """Ego global (x, y, yaw) after driving arc length ``s`` (m) from the origin heading +x."""
    if motion == "straight":
        return s, 0.0, 0.0
    sign = 1.0 if motion == "left" else -1.0
    a = s / TURN_RADIUS
    return TURN_RADIUS * math.sin(a), sign * TURN_RADIUS * (1 - math.cos(a)), sign * a


def yaw_quaternion(yaw: float) -> list[float]:
    """(w, x, y, z) of a rotation by ``yaw`` about +z."""
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _quat_mul(a, b) -> list[float]:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return [w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2]


def default_scenes(keyframes: int, crowd: int) -> list[FixtureScene]:
    """The three fixture scenes (real scene names, so the official splits apply)."""
    last = keyframes - 1
    every = list(range(keyframes))

    def still(x, y):
        return lambda k: (x, y, 0.5)

    straight = [
        Track("0061-car", "vehicle.car", every, lambda k: (10 + 8 * k * 0.5, 3.5, 0.8), lambda k: 0.0),
        Track("0061-seam", "vehicle.truck", [3, 4, 5, 6], lambda k: (30 + 2 * k, -4 + 0.5 * k, 1.0),
              lambda k: math.pi - 0.1 + 0.2 * (k - 3)),
        Track("0061-ped", "human.pedestrian.adult", [2, 3, 4, 5], lambda k: (20, -12 + 2 * k, 0.9),
              lambda k: math.pi / 2),
        Track("0061-cone", "movable_object.trafficcone", every, still(15, -6), lambda k: 0.0),
        Track("0061-police", "vehicle.emergency.police", list(range(min(7, last), keyframes)),
              lambda k: (60 - 3 * k, -3.5, 0.9), lambda k: math.pi),
    ]
    left = [
        Track("0103-bus", "vehicle.bus.rigid", every, lambda k: (-20 + 2 * k, -5, 1.7), lambda k: 0.1),
        Track("0103-bike", "vehicle.bicycle", list(range(min(5, keyframes))), lambda k: (5 + k, 8, 0.6),
              lambda k: -0.5),
        Track("0103-barrier", "movable_object.barrier", list(range(1, max(2, last))), still(-5, 5), lambda k: 1.0),
    ]
    right = [
        Track("0553-trailer", "vehicle.trailer", every, lambda k: (30, 10 + k, 1.9), lambda k: -math.pi / 2),
        Track("0553-moto", "vehicle.motorcycle", list(range(min(5, last), keyframes)),
              lambda k: (k, -20 + k, 0.7), lambda k: 2.0),
        Track("0553-digger", "vehicle.construction", list(range(min(4, keyframes))), still(-10, -10), lambda k: 0.3),
    ]
    scenes = [FixtureScene("scene-0061", "singapore-onenorth", "straight", straight),
              FixtureScene("scene-0103", "boston-seaport", "left", left),
              FixtureScene("scene-0553", "boston-seaport", "right", right)]
    for sc in scenes:  # short scenes keep the keyframes that exist
        for tr in sc.tracks:
            tr.keyframes = [k for k in tr.keyframes if k < keyframes]
        sc.tracks = [tr for tr in sc.tracks if tr.keyframes]
        for i in range(crowd):
            sc.tracks.append(Track(f"{sc.name}-crowd{i}", "vehicle.car", every,
                                   lambda k, i=i: (-30 + 3 * i + 4 * k * 0.5, 7 + (i % 3), 0.8), lambda k: 0.0))
    return scenes


def _jpeg() -> bytes:
    buf = io.BytesIO()
    Image.new("RGB", IMAGE_HW[::-1], (90, 120, 150)).save(buf, format="JPEG")
    return buf.getvalue()


def build_nuscenes(root: str | Path, version: str = "v1.0-mini", keyframes: int = 11, crowd: int = 0,
                   seed: int = 0) -> Fixture:
    """Write the fixture dataset into ``root`` and return its ground truth."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    scenes = default_scenes(keyframes, crowd)
    jpeg = _jpeg()
    t = {name: [] for name in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor",
                               "sample_annotation", "instance", "category", "log", "map", "attribute",
                               "visibility")}
    channels = list(CAMERA_OFFSET_US) + ["LIDAR_TOP"]
    for ch in channels:
        t["sensor"].append(dict(token=f"sensor-{ch}", channel=ch, modality="lidar" if ch == "LIDAR_TOP" else "camera"))
    categories = sorted({tr.category for sc in scenes for tr in sc.tracks})
    t["category"] = [dict(token=f"cat-{c}", name=c, description=c) for c in categories]
    n_frames = LEAD + KEY_EVERY * (keyframes - 1) + 1
    for si, sc in enumerate(scenes):
        t["log"].append(dict(token=f"log-{sc.name}", logfile=f"log-{sc.name}", vehicle="n015",
                             date_captured="2018-08-01", location=sc.location))
        t["map"].append(dict(token=f"map-{sc.name}", log_tokens=[f"log-{sc.name}"], category="semantic_prior",
                             filename=f"maps/{sc.location}.png"))
        t0 = 1_533_000_000_000_000 + si * 100_000_000
        front = [t0 + round(i * 1e6 / 12) + int(rng.integers(-3000, 3001)) for i in range(n_frames)]
        key_us = front[LEAD]
        samples = [f"{sc.name}-sample-{k}" for k in range(keyframes)]
        sc.sample_us = [front[LEAD + KEY_EVERY * k] + SAMPLE_OFFSET_US[k % 2] for k in range(keyframes)]
        for k, tok in enumerate(samples):
            t["sample"].append(dict(token=tok, timestamp=sc.sample_us[k],
                                    prev=samples[k - 1] if k else "", next=samples[k + 1] if k < keyframes - 1 else "",
                                    scene_token=f"st-{sc.name}"))
        t["scene"].append(dict(token=f"st-{sc.name}", log_token=f"log-{sc.name}", nbr_samples=keyframes,
                               first_sample_token=samples[0], last_sample_token=samples[-1], name=sc.name,
                               description="fixture"))
        sc.dropped_back = LEAD + KEY_EVERY + 3

        def add_sd(ch, i, ts, key, sample, filename, sc=sc, key_us=key_us):
            pose_tok = f"ep-{sc.name}-{ch}-{i}"
            x, y, yaw = ego_xyyaw(sc.motion, SPEED * (ts - key_us) / 1e6)
            t["ego_pose"].append(dict(token=pose_tok, timestamp=ts, rotation=yaw_quaternion(yaw), translation=[x, y, 0.0]))
            rec = dict(token=f"sd-{sc.name}-{ch}-{i}", sample_token=sample, ego_pose_token=pose_tok,
                       calibrated_sensor_token=f"cs-{sc.name}-{ch}", timestamp=ts, fileformat=filename[-3:],
                       is_key_frame=key, height=IMAGE_HW[0] if ch != "LIDAR_TOP" else 0,
                       width=IMAGE_HW[1] if ch != "LIDAR_TOP" else 0, filename=filename, prev="", next="")
            t["sample_data"].append(rec)
            return rec

        for ch, offset in CAMERA_OFFSET_US.items():
            rot = _quat_mul(yaw_quaternion(CAMERA_YAW[ch]), FRONT_ROTATION)
            t["calibrated_sensor"].append(dict(token=f"cs-{sc.name}-{ch}", sensor_token=f"sensor-{ch}",
                                               translation=list(FRONT_TRANSLATION), rotation=rot,
                                               camera_intrinsic=INTRINSIC))
            sc.cam_us[ch], sc.cam_files[ch] = [], []
            chain = []
            for i in range(n_frames):
                if ch == "CAM_BACK" and i == sc.dropped_back:
                    continue
                ts = front[i] + offset + (int(rng.integers(-1000, 1001)) if offset else 0)
                key = i >= LEAD and (i - LEAD) % KEY_EVERY == 0
                k = max(0, -(-(i - LEAD) // KEY_EVERY))
                folder = "samples" if key else "sweeps"
                filename = f"{folder}/{ch}/n015-{sc.name}__{ch}__{ts}.jpg"
                chain.append(add_sd(ch, i, ts, key, samples[k], filename))
                sc.cam_us[ch].append(ts)
                sc.cam_files[ch].append(filename)
                path = root / filename
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_bytes(jpeg)
            for a, b in zip(chain[:-1], chain[1:], strict=True):
                a["next"], b["prev"] = b["token"], a["token"]
        t["calibrated_sensor"].append(dict(token=f"cs-{sc.name}-LIDAR_TOP", sensor_token="sensor-LIDAR_TOP",
                                           translation=[0.94, 0.0, 1.84], rotation=[0.7071, 0, 0, -0.7071],
                                           camera_intrinsic=[]))
        for k, tok in enumerate(samples):
            ts = sc.sample_us[k]
            add_sd("LIDAR_TOP", k, ts, True, tok, f"samples/LIDAR_TOP/n015-{sc.name}__LIDAR_TOP__{ts}.pcd.bin")
        for tr in sc.tracks:
            anns = [f"ann-{tr.token}-{k}" for k in tr.keyframes]
            t["instance"].append(dict(token=tr.token, category_token=f"cat-{tr.category}", nbr_annotations=len(anns),
                                      first_annotation_token=anns[0], last_annotation_token=anns[-1]))
            for j, k in enumerate(tr.keyframes):
                t["sample_annotation"].append(dict(
                    token=anns[j], sample_token=samples[k], instance_token=tr.token, visibility_token="4",
                    attribute_tokens=[], translation=list(tr.centre(k)), size=list(SIZES_WLH[tr.category]),
                    rotation=yaw_quaternion(math.remainder(tr.yaw(k), 2 * math.pi)), prev=anns[j - 1] if j else "",
                    next=anns[j + 1] if j < len(anns) - 1 else "", num_lidar_pts=12, num_radar_pts=0))
    tables = root / version
    tables.mkdir(parents=True, exist_ok=True)
    for name, rows in t.items():
        (tables / f"{name}.json").write_text(json.dumps(rows))
    for location in MAP_VERSION:
        write_map(root, location)
    return Fixture(root, version, {sc.name: sc for sc in scenes})


def _rect(x0, y0, x1, y1):
    return [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]


#: the fixture maps' geometry: polygons (exterior, holes), lines and lanes, per location.
MAPS = {
    "singapore-onenorth": dict(
        road_segment=[(_rect(-50, -10, 250, 10), [_rect(50, -2, 60, 2)])],
        lane=[("lane-main", _rect(80, -4, 300, 4), [(80, 4), (190, 4), (300, 4)], [(300, -4), (80, -4)],
               [dict(start_pose=[80.0, 0.0, 0.0], end_pose=[300.0, 0.0, 0.0], shape="LSR", radius=999.0,
                     segment_length=[0.0, 220.0, 0.0])]),
              ("lane-nodiv", _rect(-50, -10, 0, -4), [], [],
               [dict(start_pose=[-50.0, -7.0, 0.0], end_pose=[0.0, -7.0, 0.0], shape="LSR", radius=999.0,
                     segment_length=[0.0, 50.0, 0.0])])],
        drivable_area=[_rect(-60, -12, 310, 12)],
        lane_divider=[[(0, 0), (100, 0), (200, 0)]],
        road_divider=[[(-50, 6), (250, 6)]],
    ),
    "boston-seaport": dict(
        road_segment=[(_rect(-40, -40, 60, 60), [_rect(20, -30, 30, -20)])],
        lane=[("lane-b", _rect(-40, -3, 60, 3), [(-40, 3), (60, 3)], [(-40, -3), (60, -3)], None)],
        drivable_area=[_rect(-40, -40, 60, 60)],
        lane_divider=[[(-40, 0), (60, 0)]],
        road_divider=[],
    ),
}


def write_map(root: Path, location: str) -> Path:
    """Write ``maps/expansion/<location>.json`` in the map-expansion format (node / line / polygon tables)."""
    spec = MAPS[location]
    m = {k: [] for k in ("node", "line", "polygon", "drivable_area", "road_segment", "road_block", "lane",
                         "ped_crossing", "walkway", "stop_line", "carpark_area", "road_divider", "lane_divider",
                         "traffic_light", "lane_connector")}
    m["version"] = MAP_VERSION[location]
    m["canvas_edge"] = [400.0, 400.0]
    m["connectivity"] = {}

    def node(p):
        tok = f"n{len(m['node'])}"
        m["node"].append(dict(token=tok, x=float(p[0]), y=float(p[1])))
        return tok

    def polygon(exterior, holes=()):
        tok = f"p{len(m['polygon'])}"
        m["polygon"].append(dict(token=tok, exterior_node_tokens=[node(p) for p in exterior],
                                 holes=[dict(node_tokens=[node(p) for p in h]) for h in holes]))
        return tok

    def line(points):
        tok = f"l{len(m['line'])}"
        m["line"].append(dict(token=tok, node_tokens=[node(p) for p in points]))
        return tok

    da = [polygon(r) for r in spec["drivable_area"]]
    m["drivable_area"].append(dict(token="da0", polygon_tokens=da))
    for i, (ext, holes) in enumerate(spec["road_segment"]):
        m["road_segment"].append(dict(token=f"rs{i}", polygon_token=polygon(ext, holes), is_intersection=False,
                                      drivable_area_token="da0"))
    arclines = {}
    for tok, ext, left, right, arc in spec["lane"]:
        m["lane"].append(dict(token=tok, polygon_token=polygon(ext), lane_type="CAR", from_edge_line_token="",
                              to_edge_line_token="",
                              left_lane_divider_segments=[dict(node_token=node(p), segment_type="DOUBLE_DASHED_WHITE")
                                                          for p in left],
                              right_lane_divider_segments=[dict(node_token=node(p), segment_type="SINGLE_SOLID_WHITE")
                                                           for p in right]))
        if arc is not None:
            arclines[tok] = arc
    if MAP_VERSION[location] != "1.0":
        m["arcline_path_3"] = arclines
    for i, pts in enumerate(spec["lane_divider"]):
        m["lane_divider"].append(dict(token=f"ld{i}", line_token=line(pts), lane_divider_segments=[]))
    for i, pts in enumerate(spec["road_divider"]):
        m["road_divider"].append(dict(token=f"rd{i}", line_token=line(pts), road_segment_token="rs0"))
    path = root / "maps" / "expansion" / f"{location}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(m))
    return path
