"""Unfaithful embedded world-model sessions are caught by Eq. 22 on a trained AVFE's estimates, and the
action-following command (paper Table 2) runs on an AVFE checkpoint.

A tiny AVFE is trained in-test (about 30-50 s on one CPU thread) on front videos rendered at random commanded
arcs; it is then asked to read back videos of the embedded world model with half of its sessions unfaithful.
"""

import math

import pytest
import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene

from roxdrive.action_following import action_following_row
from roxdrive.avfe import AVFE, InverseDynamicsVelocityField
from roxdrive.evaluation.__main__ import main
from roxdrive.faithfulness import faithfulness_score
from roxdrive.flow import sample_sigma
from roxdrive.geometry import ego_to_global_xyyaw, global_to_ego_xyyaw, xyyaw_to_tokens
from roxdrive.render import SceneRenderer
from roxdrive.scenes import write_index, write_scene
from roxdrive.stages.avfe import AVFEModule
from roxdrive.world_model import FAITHFUL, EmbeddedWorldModel

FRAMES = 12  # one 1 s chunk per video
TRAIN_WINDOWS, TRAIN_STEPS, BATCH = 1024, 400, 32


def arcs(n: int, speed: tuple[float, float], max_yaw_rate: float, g: torch.Generator) -> torch.Tensor:
    """``[n, FRAMES + 1, 3]`` constant-speed, constant-yaw-rate arcs from the origin (ego frame, 12 Hz)."""
    v = speed[0] + (speed[1] - speed[0]) * torch.rand(n, 1, generator=g, dtype=torch.float64)
    w = (2 * torch.rand(n, 1, generator=g, dtype=torch.float64) - 1) * max_yaw_rate
    t = torch.arange(FRAMES + 1, dtype=torch.float64) / 12.0
    heading = w * t
    safe_w = torch.where(w.abs() > 1e-9, w, 1.0)
    x = torch.where(w.abs() > 1e-9, v / safe_w * torch.sin(heading), v * t)
    y = torch.where(w.abs() > 1e-9, v / safe_w * (1 - torch.cos(heading)), 0.0 * t)
    return torch.stack([x, y, heading], -1)


@pytest.fixture(scope="module")
def scene():
    return straight_scene("long_straight", T=240)


@pytest.fixture(scope="module")
def trained_avfe(scene):
    """An AVFE trained with ``AVFEModule.avfe_loss`` on rendered (video, commanded arc) pairs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # tiny convolutions: one thread is fastest and reproducible on a shared machine
    try:
        torch.manual_seed(0)
        g = torch.Generator().manual_seed(0)
        local = arcs(TRAIN_WINDOWS, (0.0, 11.0), 0.3, g)  # slow and still motion too: what unfaithful videos show
        start_frame = torch.randint(0, 150, (TRAIN_WINDOWS,), generator=g)
        start = torch.as_tensor(scene.ego_xyyaw())[start_frame]
        start[:, 1] += 4 * torch.rand(TRAIN_WINDOWS, generator=g, dtype=torch.float64) - 2
        poses = ego_to_global_xyyaw(local, start)
        frames = start_frame[:, None] + torch.arange(FRAMES + 1)
        video = SceneRenderer(scene, TINY_CAMERA).front(poses.reshape(-1, 3), frames.reshape(-1))
        video = video.reshape(TRAIN_WINDOWS, FRAMES + 1, 3, TINY_CAMERA.height, TINY_CAMERA.width)
        tokens = xyyaw_to_tokens(local).float()  # (N, FRAMES, 9)
        module = AVFEModule(InverseDynamicsVelocityField(d_model=32, num_layers=1, num_heads=2, channels=(8, 16, 16)),
                            horizons_s=(0.5, 1.0))
        module.avfe.normalizer.set_statistics(tokens.flatten(0, 1).mean(0), tokens.flatten(0, 1).std(0))
        opt = torch.optim.AdamW(module.parameters(), lr=3e-3)
        schedule = torch.optim.lr_scheduler.OneCycleLR(opt, 3e-3, total_steps=TRAIN_STEPS, pct_start=0.1)
        for _ in range(TRAIN_STEPS):
            idx = torch.randint(0, TRAIN_WINDOWS, (BATCH,), generator=g)
            eps = torch.randn(BATCH, FRAMES, 9, generator=g)
            sigma = sample_sigma(BATCH, module.hparams.sigma_shift, generator=g)
            loss = module.avfe_loss(video[idx], tokens[idx], eps, sigma)["loss"]
            opt.zero_grad()
            loss.backward()
            opt.step()
            schedule.step()
        yield module
    finally:
        torch.set_num_threads(threads)


def test_unfaithful_sessions_detected_by_the_trained_avfe(scene, trained_avfe):
    avfe: AVFE = trained_avfe.avfe.eval()
    g = torch.Generator().manual_seed(1)
    n = 128
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=FRAMES, unfaithful_prob=0.5, seed=1)
    sessions = wm.reset([scene] * n, torch.randint(20, 150, (n,), generator=g), group_size=1)
    commanded = arcs(n, (5.0, 9.0), 0.2, g)[:, 1:]  # (n, FRAMES, 3) ego frame of each start
    result = wm.step(sessions, commanded)
    assert result.is_valid.all()
    faithful = result.sessions.state["is_faithful"]
    assert 40 < int(faithful.sum()) < 88  # both kinds are present
    with torch.no_grad():
        estimated = avfe.estimate_trajectory(result.sessions.front_video, generator=torch.Generator().manual_seed(0))
    row = action_following_row(estimated.double(), commanded, faithful)
    # ranking faithful below unfaithful sessions by S_g (Eq. 22): chance is 0.5; this tiny AVFE reaches ~0.8
    assert row["auroc"] > 0.7, row
    score = faithfulness_score(estimated.double(), commanded)
    kind = result.sessions.state["error_kind"]
    for k, name in enumerate(wm.error_kinds):  # the gross errors score above the typical faithful session
        if name in ("speed_scale", "lag", "freeze") and bool((kind == k).any()):
            assert score[kind == k].median() > score[kind == FAITHFUL].median(), name
    # the ground-truth-error path: Eq. 22 of the poses the frames actually show separates the two perfectly
    # (a 1 s video of the mildest heading drift, 8 deg/s, scores about 0.4)
    start = sessions.start_xyyaw  # (n, 3)
    shown = torch.stack([wm.shown_poses(sessions, s, ego_to_global_xyyaw(commanded[s], start[s])) for s in range(n)])
    exact = faithfulness_score(global_to_ego_xyyaw(shown, start), commanded)
    assert float(exact[faithful].max()) < 1e-9 and float(exact[~faithful].min()) > 0.1
    assert math.isfinite(row["ade"]) and row["kept_faithful"] + row["rejected_unfaithful"] > 1.0


def test_action_following_command_prints_table_2(tmp_path, trained_avfe, capsys):
    ckpt = {"state_dict": trained_avfe.state_dict()}
    trained_avfe.on_save_checkpoint(ckpt)
    torch.save(ckpt, tmp_path / "avfe.ckpt")
    for sid in ("a", "b", "c"):
        write_scene(straight_scene(sid, T=60), tmp_path / "data" / f"{sid}.npz")
    write_index(tmp_path / "data")
    main(["action-following", "--avfe", str(tmp_path / "avfe.ckpt"), "--source", "scenes",
          "--root", str(tmp_path / "data"), "--unfaithful-prob", "0", "1", "--frames", "24", "--chunk-frames", "12",
          "--image-height", "16", "--image-width", "32", "--group-size", "2", "--out", str(tmp_path / "out")])
    lines = capsys.readouterr().out.splitlines()
    assert "| video | ade | fde | rot_mean | rot_final | videos |" in lines
    rows = {line.split(" | ")[0][2:]: line for line in lines if line.startswith("| ") and " | " in line}
    assert rows["GT video"].endswith("| 3 |")  # one logged video per scene, G world-model sessions per scene
    assert rows["embedded p=0"].endswith("| 6 |") and rows["embedded p=1"].endswith("| 6 |")
    assert (tmp_path / "out" / "action_following.csv").is_file()
    torch.save({"roxdrive_stage": "pretrain"}, tmp_path / "planner.ckpt")
    with pytest.raises(SystemExit) as refused:  # a planner checkpoint is refused with the command to run
        main(["action-following", "--avfe", str(tmp_path / "planner.ckpt"), "--source", "scenes",
              "--root", str(tmp_path / "data")])
    assert refused.value.code == 2
    first = capsys.readouterr().err.splitlines()[0]
    assert first.startswith("error: checkpoint ") and "configs/avfe.yaml" in first
