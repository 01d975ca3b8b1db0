"""Tables and pictures of the evaluation: the markdown / CSV tables every evaluation prints and writes
(``format_table``, ``format_paired``, ``format_comparison``, ``write_table``) and bird's-eye pictures of rollouts
(``draw_bev``, ``rollout_pictures``: the GRPO and evaluation logs)."""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from torch import Tensor

from roxdrive.geometry import box_corners, global_to_ego_xyyaw
from roxdrive.metrics.paired import PairedStatistics
from roxdrive.render import CATEGORY_COLORS
from roxdrive.rollout import RolloutRecord
from roxdrive.scenes import Scene
from roxdrive.scoring import ScorerConfig

# -------------------------------------------------------------------------------------------- tables
#: table columns that count episodes or sessions (printed as integers; every other column with 3 decimals).
COUNT_COLUMNS = ("obj_collisions", "lane_violations", "failures", "at_fault_collisions", "at_fault_failures",
                 "fewer_failures", "more_failures", "episodes", "failed_sessions", "videos", "unfaithful",
                 # the paired statistics (roxdrive.metrics.paired.PairedStatistics)
                 "paired_episodes", "paired_scenes", "scenes_fewer_failures", "scenes_more_failures",
                 # the filter-quality table (roxdrive.filter_quality)
                 "sessions",
                 # the headroom table (roxdrive.headroom.Headroom.summary)
                 "at_fault", "not_at_fault", "safe_sample", "safe_candidate", "avoidable", "unavoidable",
                 "unavoidable_at_fault")


def table_columns(rows: dict[str, dict[str, float]]) -> list[str]:
    """Every key of ``rows``, in order of first appearance (rows may add columns, e.g. the filter's AUROC)."""
    if not rows:
        raise ValueError("rows: nothing to tabulate")
    return list(dict.fromkeys(k for row in rows.values() for k in row))


def format_table(rows: dict[str, dict[str, float]], title: str = "method",
                 counts: Sequence[str] = COUNT_COLUMNS) -> str:
    """A markdown table: one row per name, one column per key (``table_columns``, ``closed_loop/`` dropped).

    Columns named in ``counts`` are printed as integers, p-values (``sign_test_p``, ``scene_sign_test_p``) with two
    significant digits (a p-value below 0.0005 stays readable), the others with three decimals (a rate of 1 stays ``1.000``, so counts and rates
    cannot be confused); a key a row lacks prints as ``nan``.
    """
    keys = table_columns(rows)
    short = [k.split("/")[-1] for k in keys]

    def cell(v: float, column: str) -> str:
        v = float(v)
        if column in counts and math.isfinite(v):
            return f"{v:.0f}"
        return f"{v:.2g}" if column.endswith("sign_test_p") else f"{v:.3f}"

    lines = ["| " + " | ".join([title, *short]) + " |", "|" + "---|" * (len(short) + 1)]
    for name, row in rows.items():
        cells = [cell(row.get(k, math.nan), c) for k, c in zip(keys, short, strict=True)]
        lines.append("| " + " | ".join([name, *cells]) + " |")
    return "\n".join(lines)


def format_paired(rows: dict[str, dict[str, float]]) -> str:
    """The paired statistics of the rows that have them (``evaluation.paired_flips``), one line each: episodes and
    scenes, the episode and scene flips (fewer / more failures than the reference) with their exact sign tests, and
    the differences from the reference with their scene-bootstrap 95 % intervals."""
    lines = ["| planner vs reference | episodes | scenes | episode flips fewer / more | episode p | scene flips "
             "fewer / more | scene p | failure-rate diff [95 % CI] | DS diff [95 % CI] |", "|" + "---|" * 9]
    for name, row in rows.items():
        if "closed_loop/scene_sign_test_p" not in row:
            continue
        r = {k.split("/")[-1]: float(v) for k, v in row.items()}
        lines.append(f"| {name} | {r['paired_episodes']:.0f} | {r['paired_scenes']:.0f} | {r['fewer_failures']:.0f} / "
                     f"{r['more_failures']:.0f} | {r['sign_test_p']:.2g} | {r['scenes_fewer_failures']:.0f} / "
                     f"{r['scenes_more_failures']:.0f} | {r['scene_sign_test_p']:.2g} | {r['failure_rate_diff']:+.3f} "
                     f"[{r['failure_rate_diff_low']:+.3f}, {r['failure_rate_diff_high']:+.3f}] | "
                     f"{r['driving_score_diff']:+.3f} [{r['driving_score_diff_low']:+.3f}, "
                     f"{r['driving_score_diff_high']:+.3f}] |")
    return "\n".join(lines)


def format_comparison(rows: dict[str, dict[str, float]]) -> str:
    """A paired closed-loop table: every row's closed-loop metrics, then ``format_paired`` of the paired rows."""
    paired = {f"closed_loop/{f.name}" for f in fields(PairedStatistics)}
    metrics = format_table({name: {k: v for k, v in row.items() if k not in paired} for name, row in rows.items()},
                           "planner")
    return metrics + "\n\n" + format_paired(rows)


def write_table(rows: dict[str, dict[str, float]], folder: str | Path, stem: str, title: str = "method") -> list[Path]:
    """Write ``rows`` as ``<stem>.csv`` and ``<stem>.md`` into ``folder``; returns the two paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    keys = table_columns(rows)
    with open(folder / f"{stem}.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([title, *keys])
        writer.writerows([[name, *(float(row.get(k, math.nan)) for k in keys)] for name, row in rows.items()])
    (folder / f"{stem}.md").write_text(format_table(rows, title) + "\n")
    return [folder / f"{stem}.csv", folder / f"{stem}.md"]


# ---------------------------------------------------------------------------------------------- BEV
def draw_bev(scene: Scene, executed: Tensor, start_xyyaw: Tensor, frame: int, terminal_point: int | None = None,
             size: int = 256, extent_m: float = 70.0, ego_length: float = 4.084, ego_width: float = 1.85,
             ego_shift: float = 0.5, title: str = "") -> Image.Image:
    """A bird's-eye picture of one rollout, drawn with Pillow in the start pose's ego frame (forward = up).

    ``executed [t, 3]`` global executed poses (NaN rows ignored), ``start_xyyaw [3]`` global start pose,
    ``frame`` the scene frame whose agents are drawn (usually the last driven or the terminal one),
    ``terminal_point`` the index into ``executed`` of the terminal event (marked with a red box and cross).
    Drawn: drivable area, boundaries (white), dividers (grey), the expert path (yellow), agents (category
    colours), the ego path (green) and the ego box at its last pose (blue), the box as the scorer places it
    (``ego_length`` x ``ego_width``, centre ``ego_shift`` m ahead of the pose). ``extent_m`` metres span the width.
    """
    img = Image.new("RGB", (size, size), (40, 60, 35))
    draw = ImageDraw.Draw(img)
    scale = size / extent_m
    start = torch.as_tensor(start_xyyaw, dtype=torch.float64)

    def px(xy_global: np.ndarray) -> list[tuple[float, float]]:
        xy = np.asarray(xy_global, dtype=np.float64).reshape(-1, 2)
        pose = torch.cat([torch.from_numpy(xy), torch.zeros(len(xy), 1, dtype=torch.float64)], -1)
        local = global_to_ego_xyyaw(pose, start).numpy()  # ego x forward (up), y left
        return [(size / 2 - y * scale, size * 0.8 - x * scale) for x, y, _ in local]

    for ring in scene.map.get("drivable", None).lines() if "drivable" in scene.map else []:
        draw.polygon(px(ring), fill=(70, 70, 74))
    for layer, colour, width in (("divider", (150, 150, 150), 1), ("boundary", (235, 235, 235), 2)):
        for line in scene.map[layer].lines() if layer in scene.map else []:
            draw.line(px(line), fill=colour, width=width)
    expert = scene.ego_xyyaw()[:, :2]
    draw.line(px(expert), fill=(220, 200, 40), width=1)
    f = min(max(int(frame), 0), scene.num_frames - 1)
    for a in np.nonzero(scene.agent_valid[:, f])[0]:
        pose = scene.agent_pose[a, f][[0, 1, 3]]
        corners = box_corners(pose, scene.agent_size[a, 0], scene.agent_size[a, 1])
        colour = tuple(int(255 * c) for c in CATEGORY_COLORS.get(str(scene.agent_category[a]), (0.8, 0.8, 0.8)))
        draw.polygon(px(corners), outline=colour, fill=colour)
    path = executed[~torch.isnan(executed).any(-1)].double().numpy()
    if len(path):
        draw.line(px(np.concatenate([start[None, :2].numpy(), path[:, :2]])), fill=(60, 220, 90), width=2)
        draw.polygon(px(box_corners(path[-1], ego_length, ego_width, ego_shift)), outline=(80, 140, 255))
    if terminal_point is not None and 0 <= terminal_point < len(executed):
        hit = executed[terminal_point].double().numpy()
        draw.polygon(px(box_corners(hit, ego_length, ego_width, ego_shift)), outline=(255, 40, 40))
        (cx, cy), r = px(hit[None, :2])[0], 6
        draw.line([(cx - r, cy - r), (cx + r, cy + r)], fill=(255, 40, 40), width=2)
        draw.line([(cx - r, cy + r), (cx + r, cy - r)], fill=(255, 40, 40), width=2)
    if title:
        draw.text((4, 4), title, fill=(255, 255, 255))
    return img


def rollout_pictures(record: RolloutRecord, scenes: list[Scene], limit: int = 4,
                     scorer_config: ScorerConfig | None = None) -> list[tuple[str, Image.Image]]:
    """BEV pictures ``(caption, image)`` of the first session of up to ``limit`` scenes of a rollout; the ego box
    is the one ``scorer_config`` (default nuScenes) scores: its size or the scene's own, and its shift."""
    cfg = scorer_config if scorer_config is not None else ScorerConfig.nuscenes()
    out = []
    for b, scene in enumerate(scenes[:limit]):
        length, width = ((cfg.ego_length, cfg.ego_width) if cfg.ego_length is not None
                         else (float(scene.ego_size[0]), float(scene.ego_size[1])))
        valid = record.is_valid[b, 0]
        executed = record.executed[b, 0].flatten(0, 1)  # (L chunk, 3)
        terminal = torch.nonzero(record.is_terminal[b, 0] & valid).flatten()
        point, frame = None, int(record.start_frame[b, 0, 0])
        if len(terminal):
            step = int(terminal[0])
            point = step * record.chunk_frames + int(record.terminal_index[b, 0, step])
            frame += point + 1
        else:
            frame += int(valid.sum()) * record.chunk_frames
        outcome = "safe" if point is None else ("collision" if bool(record.is_collision[b, 0].any())
                                                else "lane violation")
        caption = f"{scene.scene_id}: {outcome}, reward {float(record.reward[b, 0].nansum()):.2f}"
        out.append((caption, draw_bev(scene, executed, record.start_xyyaw[b, 0, 0], frame, point,
                                      ego_length=length, ego_width=width, ego_shift=cfg.ego_shift, title=caption)))
    return out
