"""Reports of the evaluation: tables, BEV pictures, the world-model action-following study and the command line.

* ``format_table`` / ``write_table``: the markdown / CSV tables every evaluation prints and writes.
* ``draw_bev`` / ``rollout_pictures``: bird's-eye pictures of rollouts (GRPO and evaluation logs).
* ``action_following`` gives paper Table 2: a world model's generated front video is read back by the AVFE
  and compared with the commanded trajectory (SE(2) ADE / FDE, rotation mean / final error).
* ``main``, the command line ``python -m roxdrive.evaluation`` (``roxdrive.evaluation`` hands its ``__main__``
  here):

  - ``action-following --avfe runs/avfe/checkpoints/last.ckpt`` (Table 2);
  - ``closed-loop --planner runs/pretrain/checkpoints/last.ckpt constant_velocity``: the closed-loop table of
    several planners on the same episodes, each paired with the first (``roxdrive.evaluation.compare_planners``:
    the episodes it turns from failed to safe and back, and the exact sign test of those flips).

The data come from the DataModule named by ``--datamodule`` (a class path, default ``DATAMODULE``), built from
the data options (``roxdrive.batches.build_datamodule``).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from PIL import Image, ImageDraw
from torch import Tensor

from roxdrive.batches import DATAMODULE, build_datamodule
from roxdrive.checkpoints import weights_hash
from roxdrive.errors import DEBUG_ENV, argparse_options, debug_requested, readable_errors
from roxdrive.evaluation import (
    CONSTANT_VELOCITY,
    PRESETS,
    PlannerOutcomes,
    closed_loop_outcomes,
    compare_planners,
    episode_starts,
    load_eval_planner,
)
from roxdrive.faithfulness import faithfulness_score, is_faithful
from roxdrive.geometry import box_corners, global_to_ego_xyyaw, wrap_angle
from roxdrive.headroom import headroom
from roxdrive.metrics.paired import PairedStatistics
from roxdrive.render import CATEGORY_COLORS, CameraConfig, SceneRenderer
from roxdrive.rollout import RolloutRecord, device_of
from roxdrive.scenes import Scene
from roxdrive.scoring import ScorerConfig
from roxdrive.world_model import EmbeddedWorldModel, WorldModel

# -------------------------------------------------------------------------------------------- tables
#: table columns that count episodes or sessions (printed as integers; every other column with 3 decimals).
COUNT_COLUMNS = ("obj_collisions", "lane_violations", "failures", "at_fault_collisions", "at_fault_failures",
                 "fewer_failures", "more_failures", "episodes", "failed_sessions", "videos", "unfaithful",
                 # the paired statistics (roxdrive.metrics.paired.PairedStatistics)
                 "paired_episodes", "paired_scenes", "scenes_fewer_failures", "scenes_more_failures",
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


# --------------------------------------------------------------------------------- action following
def trajectory_errors(estimated: Tensor, commanded: Tensor) -> dict[str, Tensor]:
    """Paper Table 2 errors of ``estimated`` vs ``commanded`` ``[..., T, 3]`` (same frame; m, rad) -> ``[...]``:
    SE(2) ADE / FDE (m, mean / final planar displacement), rotation mean / final (deg, |wrapped yaw error|)."""
    if estimated.shape != commanded.shape or estimated.shape[-1] != 3:
        raise ValueError(f"estimated {tuple(estimated.shape)} and commanded {tuple(commanded.shape)} must match "
                         "as [..., T, 3]")
    disp = torch.linalg.vector_norm(estimated[..., :2] - commanded[..., :2], dim=-1)  # (..., T)
    rot = torch.rad2deg(wrap_angle(estimated[..., 2] - commanded[..., 2]).abs())
    return {"ade": disp.mean(-1), "fde": disp[..., -1], "rot_mean": rot.mean(-1), "rot_final": rot[..., -1]}


def expert_actions(scene: Scene, frame: int, count: int) -> Tensor:
    """The log's next ``count`` poses after ``frame`` in the ego frame of ``frame`` ``[count, 3]`` float64."""
    xyyaw = torch.as_tensor(scene.ego_xyyaw())
    last = scene.num_frames - 1
    future = xyyaw[torch.clamp(torch.arange(frame + 1, frame + 1 + count), max=last)]
    return global_to_ego_xyyaw(future, xyyaw[min(frame, last)])


def world_model_video(world_model: WorldModel, scenes: list[Scene], start_frames: Tensor, frames: int,
                      group_size: int = 1) -> tuple[Tensor, Tensor, Tensor]:
    """Drive ``group_size`` sessions of ``world_model`` per scene along the scene's expert log for ``frames``
    frames (S = B x G sessions, scene-major; each session draws its own action-following error).

    Returns the front video ``[S, 1 + frames, 3, H, W]``, the commanded trajectory ``[S, frames, 3]`` in the start
    ego frame, and the model's ground-truth faithfulness ``[S]`` (all True when it reports none).
    """
    chunk = world_model.chunk_frames
    if frames % chunk:
        raise ValueError(f"frames={frames} must be a multiple of the world model's chunk_frames={chunk}")
    sessions = world_model.reset(scenes, start_frames, group_size)
    for _ in range(frames // chunk):
        actions = torch.stack([expert_actions(scenes[int(b)], int(f), chunk)
                               for b, f in zip(sessions.scene_index, sessions.frame, strict=True)])
        result = world_model.step(sessions, actions)
        sessions = result.sessions
    if sessions.is_session_failed.any():
        raise RuntimeError(f"world-model sessions failed: {[r for r in sessions.failure_reason if r]}")
    if sessions.front_video.shape[1] != 1 + frames:
        raise ValueError(f"the world model kept {sessions.front_video.shape[1]} front-video frames of {1 + frames}: "
                         "build it without observed_history (the action-following tables read every frame)")
    commanded = global_to_ego_xyyaw(sessions.executed, sessions.start_xyyaw)
    faithful = sessions.state.get("is_faithful", torch.ones(len(sessions), dtype=torch.bool))
    return sessions.front_video, commanded, faithful


def logged_video(scenes: list[Scene], start_frames: Tensor, frames: int, camera: CameraConfig
                 ) -> tuple[Tensor, Tensor]:
    """The "GT video" row: front frames rendered at the logged poses ``[B, 1 + frames, 3, H, W]`` and the logged
    trajectory ``[B, frames, 3]`` in the start ego frame."""
    videos, trajs = [], []
    for scene, t in zip(scenes, torch.as_tensor(start_frames).tolist(), strict=True):
        idx = torch.arange(t, t + frames + 1).clamp(max=scene.num_frames - 1)
        xyyaw = torch.as_tensor(scene.ego_xyyaw())[idx]
        videos.append(SceneRenderer(scene, camera).front(xyyaw, idx))
        trajs.append(global_to_ego_xyyaw(xyyaw[1:], xyyaw[0]))
    return torch.stack(videos), torch.stack(trajs)


def action_following_row(estimated: Tensor, commanded: Tensor, faithful: Tensor | None = None,
                         eta: float = 0.75) -> dict[str, float]:
    """Table 2 row (means over videos) from AVFE estimates and commanded trajectories ``[B, T, 3]``.

    ``videos`` counts the videos. With both faithful and unfaithful videos (``faithful [B]``), adds the
    faithfulness-filter diagnostics of Eq. 22: ``unfaithful`` (their count), AUROC of the score S for telling
    unfaithful from faithful videos, the kept share of faithful videos and the rejected share of unfaithful ones
    at ``eta``.
    """
    row = {k: float(v.mean()) for k, v in trajectory_errors(estimated.double(), commanded.double()).items()}
    row["videos"] = float(len(estimated))
    if faithful is not None and 0 < int(faithful.sum()) < len(faithful):
        from sklearn.metrics import roc_auc_score

        score = faithfulness_score(estimated.double(), commanded.double())
        row["unfaithful"] = float((~faithful).sum())
        row["auroc"] = float(roc_auc_score((~faithful).numpy(), score.numpy()))
        kept = is_faithful(score, eta)
        row["kept_faithful"] = float(kept[faithful].float().mean())
        row["rejected_unfaithful"] = float((~kept[~faithful]).float().mean())
    return row


def action_following(avfe, scenes: list[Scene], start_frames: Tensor, camera: CameraConfig,
                     unfaithful_probs: Sequence[float] = (0.0, 0.5), frames: int = 48, chunk_frames: int = 12,
                     batch_size: int = 8, seed: int = 0, group_size: int = 4) -> dict[str, dict[str, float]]:
    """Paper Table 2 for the embedded world model: rows ``GT video`` and ``embedded p=<prob>`` per probability.

    Each scene's expert log trajectory is commanded for ``frames`` frames; the AVFE (``estimate_trajectory``)
    reads the front video back and ``action_following_row`` compares it with the command. The GT row has one
    video per scene, the world-model rows ``group_size`` sessions per scene (each with its own error draw).
    """
    start_frames = torch.as_tensor(start_frames, dtype=torch.long)
    batches = [range(i, min(i + batch_size, len(scenes))) for i in range(0, len(scenes), batch_size)]

    def estimate(video: Tensor, gen: torch.Generator) -> Tensor:
        return avfe.estimate_trajectory(video.to(device_of(avfe)), generator=gen).cpu()

    rows = {}
    est, cmd = [], []
    gen = torch.Generator().manual_seed(seed)  # every row starts from the same AVFE noise stream
    for idx in batches:
        video, traj = logged_video([scenes[i] for i in idx], start_frames[list(idx)], frames, camera)
        est.append(estimate(video, gen))
        cmd.append(traj)
    rows["GT video"] = action_following_row(torch.cat(est), torch.cat(cmd))
    for p in unfaithful_probs:
        model = EmbeddedWorldModel(camera, chunk_frames=chunk_frames, unfaithful_prob=p, seed=seed)
        est, cmd, faithful = [], [], []
        gen = torch.Generator().manual_seed(seed)
        for idx in batches:
            video, traj, ok = world_model_video(model, [scenes[i] for i in idx], start_frames[list(idx)], frames,
                                                group_size)
            est.append(estimate(video, gen))
            cmd.append(traj)
            faithful.append(ok)
        rows[f"embedded p={p:g}"] = action_following_row(torch.cat(est), torch.cat(cmd), torch.cat(faithful))
    return rows


def _split_items(args: argparse.Namespace, frames: int) -> tuple[object, list[Scene], Tensor]:
    """The DataModule of the CLI's data options and its ``closed_loop`` scenes and start frames of ``args.split``."""
    dm = build_datamodule(args.datamodule, source=args.source, root=args.root, task="closed_loop", rollout_frames=frames,
                           image_height=args.image_height, image_width=args.image_width, hfov_deg=args.hfov_deg,
                           max_scenes=args.max_scenes, num_workers=0)
    dm.setup("validate" if args.split == "val" else "test")
    dataset = dm.datasets[args.split]
    items = [dataset[i] for i in range(len(dataset))]
    return dm, [it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items])


def config_episodes(path: str | Path) -> tuple[object, list[Scene], Tensor, int, int]:
    """The closed-loop episodes that a ``train.py test`` config evaluates (``configs/eval.yaml``: the held-out
    benchmark, docs/grpo.md): its ``data`` block's test scenes cut by its model's ``episodes_per_scene`` and
    ``episode_stride`` for its ``preset``. Returns the DataModule, the episodes' scenes and start frames, L and
    the frames per step."""
    import yaml

    config = yaml.safe_load(open(path))
    model, data = config["model"]["init_args"], config["data"]
    steps, chunk = PRESETS[model.get("preset", "embedded")]
    dm = build_datamodule(data["class_path"], **data.get("init_args", {}))
    dm.setup("test")
    dataset = dm.datasets["test"]
    items = [dataset[i] for i in range(len(dataset))]
    scenes, starts = episode_starts([it["scene"] for it in items], torch.tensor([it["start_frame"] for it in items]),
                                    model.get("episodes_per_scene", 1), model.get("episode_stride", 12), steps * chunk)
    return dm, scenes, starts, steps, chunk


class HeldOutSet:
    """The episodes of one eval config (``config_episodes``: the development or the test set of the benchmark
    protocol) and a store of each planner's greedy outcomes on them against the faithful embedded world model,
    ``<results>/<config stem>/<weights hash>.json``: a planner whose weights were evaluated on the same episodes is
    read back."""

    def __init__(self, eval_config: Path, results: Path):
        self.name = eval_config.stem
        self.dm, self.scenes, self.starts, self.steps, self.chunk = config_episodes(eval_config)
        self.folder = results / self.name
        self.folder.mkdir(parents=True, exist_ok=True)

    def outcomes(self, checkpoint: str | Path) -> tuple[str, PlannerOutcomes]:
        """The weights hash of the planner ``checkpoint`` names (a checkpoint or ``constant_velocity``) and its
        outcomes (stored, or driven now and stored)."""
        planner = load_eval_planner(str(checkpoint), max(36, self.chunk))
        key = weights_hash(planner)
        stored = self.folder / f"{key}.json"
        if stored.exists():
            out = PlannerOutcomes.from_record(json.loads(stored.read_text()))
            if out.scene == tuple(scene.scene_id for scene in self.scenes):  # the same episodes: read back
                return key, out
        out = closed_loop_outcomes(planner, embedded_world_model(self.dm, self.chunk), self.scenes, self.starts,
                                   self.steps, ScorerConfig.nuscenes(), history_frames=self.dm.history_frames,
                                   history_stride=self.dm.history_stride)
        stored.write_text(json.dumps(out.to_record() | {"checkpoint": str(checkpoint)}))
        return key, out

    def describe(self) -> str:
        """The episodes, scenes, folder and generator seed, in words."""
        return (f"{len(self.scenes)} greedy episodes on {len(set(s.scene_id for s in self.scenes))} scenes "
                f"({self.dm.root}, generator seed {self.dm.synthetic_seed}, {self.steps} x {self.chunk} frames, "
                "faithful embedded world model)")


def embedded_world_model(dm, chunk: int, unfaithful_prob: float = 0.0, seed: int = 0) -> EmbeddedWorldModel:
    """The embedded world model of a closed-loop evaluation on ``dm``'s camera, rate and history window, drawing only
    the frames the planner observes (``observed_history``: closed-loop metrics read no video)."""
    return EmbeddedWorldModel(dm.camera_config(), chunk_frames=chunk, unfaithful_prob=unfaithful_prob,
                              frame_rate=dm.frame_rate, context_frames=(dm.history_frames - 1) * dm.history_stride + 1,
                              seed=seed, observed_history=(dm.history_frames, dm.history_stride))


def _headroom_main(args: argparse.Namespace) -> None:
    dm, scenes, starts, steps, chunk = config_episodes(args.config)
    planner = load_eval_planner(args.planner, max(36, chunk))
    result = headroom(planner, lambda: embedded_world_model(dm, chunk), scenes, starts, steps, ScorerConfig.nuscenes(),
                      args.samples, args.temperature, args.batch_size, args.seed, dm.history_frames, dm.history_stride)
    print(f"Headroom of {args.planner} on the {len(scenes)} episodes of {args.config} ({steps} x {chunk} frames): for "
          f"each greedy failure, {args.samples} sampled rollouts at T = {args.temperature:g} and every one of the "
          f"{planner.num_anchors} candidates as the first decision (then greedy)")
    rows = {args.planner: {k: float(v) for k, v in result.summary().items()}}
    print(format_table(rows, "planner"))
    if args.out:
        for path in write_table(rows, args.out, "headroom", "planner"):
            print(f"wrote {path}")


def _action_following_main(args: argparse.Namespace) -> None:
    from roxdrive.avfe import AVFE

    dm, scenes, starts = _split_items(args, args.frames)
    avfe = AVFE.from_checkpoint(args.avfe)
    rows = action_following(avfe, scenes, starts, dm.camera_config(), args.unfaithful_prob, args.frames,
                            args.chunk_frames, args.batch_size, args.seed, args.group_size)
    print(f"World-model action following ({len(scenes)} test scenes, {args.frames} frames, AVFE {args.avfe})")
    print(format_table(rows, "video"))
    if args.out:
        for path in write_table(rows, args.out, "action_following", "video"):
            print(f"wrote {path}")


def _closed_loop_main(args: argparse.Namespace) -> None:
    if args.config is not None:  # a held-out set of the benchmark protocol: its episodes and preset
        dm, scenes, starts, steps, chunk = config_episodes(args.config)
        where = f"{args.config} ({dm.root})"
    else:
        steps, chunk = PRESETS[args.preset]
        dm, scenes, starts = _split_items(args, steps * chunk)
        scenes, starts = episode_starts(scenes, starts, args.episodes_per_scene, args.episode_stride, steps * chunk)
        where = f"the {args.split} split of {args.root}"
    scorer = ScorerConfig.inhouse() if args.preset == "inhouse" else ScorerConfig.nuscenes()
    planners = {spec: load_eval_planner(spec, max(36, chunk)) for spec in args.planner}
    rows = compare_planners(planners, lambda: embedded_world_model(dm, chunk, args.unfaithful_prob, args.seed), scenes,
                            starts, steps, scorer, args.batch_size,
                            dm.history_frames, dm.history_stride)
    rows = {f"{name} [{weights_hash(planners[name])}]": row for name, row in rows.items()}
    print(f"Closed-loop evaluation ({len(scenes)} episodes on {len({s.scene_id for s in scenes})} scenes of {where}: "
          f"{steps} steps x {chunk} frames, argmax, embedded world model unfaithful_prob {args.unfaithful_prob:g}; "
          f"each planner is paired with {args.planner[0]}, the reference)")
    print(format_comparison(rows) if len(rows) > 1 else format_table(rows, "planner"))
    if args.out:
        for path in write_table(rows, args.out, "closed_loop", "planner"):
            print(f"wrote {path}")


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m roxdrive.evaluation {action-following, closed-loop, headroom} [options]`` (paper Tables 2 and
    3-4, and the headroom of docs/grpo.md)."""
    parser = argparse.ArgumentParser(prog="python -m roxdrive.evaluation", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=f"show the traceback of an error (or {DEBUG_ENV}=1)")
    data = argparse.ArgumentParser(add_help=False)
    data.add_argument("--datamodule", default=DATAMODULE, help="class path of the DataModule the data come from")
    data.add_argument("--source", default="synthetic", help="DataModule source (synthetic | scenes | nuscenes)")
    data.add_argument("--root", default="data/synthetic", help="dataset folder")
    data.add_argument("--image-height", type=int, default=64)
    data.add_argument("--image-width", type=int, default=128)
    data.add_argument("--hfov-deg", type=float, default=100.0)
    data.add_argument("--split", choices=("val", "test"), default="test", help="the scenes' split")
    data.add_argument("--max-scenes", type=int, default=None, help="use the first N scenes of the split")
    data.add_argument("--batch-size", type=int, default=8)
    data.add_argument("--seed", type=int, default=0, help="seed of the world model's error draws (and AVFE noise)")
    data.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    sub = parser.add_subparsers(dest="command", required=True)
    af = sub.add_parser("action-following", parents=[data],
                        help="AVFE read-back of world-model videos (paper Table 2)")
    af.add_argument("--avfe", default="runs/avfe/checkpoints/last.ckpt", help="AVFE stage checkpoint")
    af.add_argument("--unfaithful-prob", type=float, nargs="+", default=[0.0, 0.5],
                    help="embedded world-model rows, one per unfaithfulness probability")
    af.add_argument("--frames", type=int, default=48, help="commanded frames per video (the AVFE window - 1)")
    af.add_argument("--chunk-frames", type=int, default=12, help="world-model frames per step")
    af.add_argument("--group-size", type=int, default=4, help="world-model sessions (videos) per scene")
    cl = sub.add_parser("closed-loop", parents=[data],
                        help="closed-loop table of several planners on the embedded world model (Tables 3-4)")
    cl.add_argument("--planner", nargs="+", default=["runs/pretrain/checkpoints/last.ckpt", CONSTANT_VELOCITY],
                    help=f"pretrain / grpo checkpoints or {CONSTANT_VELOCITY}, one table row each")
    cl.add_argument("--preset", choices=sorted(PRESETS), default="embedded", help="steps x frames per step")
    cl.add_argument("--unfaithful-prob", type=float, default=0.0, help="the embedded world model's error rate")
    cl.add_argument("--episodes-per-scene", type=int, default=1, help="episodes per scene (the GRPO validation: 16)")
    cl.add_argument("--episode-stride", type=int, default=12, help="frames between a scene's episode starts")
    cl.add_argument("--config", default=None, help="take the episodes (and preset) of this test config instead of the "
                    "data options: configs/eval.yaml (the development set) or configs/eval_test.yaml (the test set)")
    hr = sub.add_parser("headroom", help="for each greedy failure: is any sampled rollout or first-step candidate "
                        "safe, and is the failure at fault (docs/grpo.md)")
    hr.add_argument("--config", default="configs/eval.yaml", help="the test config whose episodes to search")
    hr.add_argument("--planner", default="runs/pretrain/checkpoints/last.ckpt", help="pretrain / grpo checkpoint")
    hr.add_argument("--samples", type=int, default=16, help="sampled rollouts per failure")
    hr.add_argument("--temperature", type=float, default=1.0, help="sampling temperature")
    hr.add_argument("--batch-size", type=int, default=8, help="episodes per greedy rollout batch")
    hr.add_argument("--seed", type=int, default=0, help="seed of the sampling generator")
    hr.add_argument("--out", default=None, help="folder for the table as .csv / .md")
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    mains = {"action-following": _action_following_main, "closed-loop": _closed_loop_main, "headroom": _headroom_main}
    with readable_errors(debug, argparse_options(args)):
        mains[args.command](args)


if __name__ == "__main__":
    main()
