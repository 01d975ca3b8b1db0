"""The world-model action-following study (paper Table 2): a world model's generated front video is read back by
the AVFE and compared with the commanded trajectory (SE(2) ADE / FDE, rotation mean / final error), beside the
logged video of the same frames; ``python -m roxdrive.evaluation action-following`` prints it."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from roxdrive.faithfulness import faithfulness_score, is_faithful
from roxdrive.geometry import global_to_ego_xyyaw, wrap_angle
from roxdrive.render import CameraConfig, SceneRenderer
from roxdrive.rollout import device_of
from roxdrive.scenes import Scene
from roxdrive.world_model import EmbeddedWorldModel, WorldModel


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
