"""Closed-loop rollout, metrics, tables, BEV pictures, action-following helpers and the evaluation stage."""

import csv
import math

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from closed_loop_scenes import TINY_CAMERA, ThreeSpeedPlanner, straight_scene
from lightning.pytorch.loggers import CSVLogger
from roxdrive.datamodules import DrivingDataModule
from torch import nn

from roxdrive.action_following import action_following, action_following_row, trajectory_errors
from roxdrive.avfe import AVFE, InverseDynamicsVelocityField
from roxdrive.checkpoints import CheckpointError, load_planner, planner_meta, stamp, weights_hash
from roxdrive.evaluation import (
    ClosedLoopEvaluator,
    ClosedLoopMetrics,
    closed_loop_outcomes,
    compare_planners,
    episode_starts,
    episode_summary,
    paired_flips,
)
from roxdrive.evaluation.__main__ import main
from roxdrive.planner import CameraPlanner, ConstantVelocityPlanner, PlannerOutput
from roxdrive.rollout import RolloutRecord, rollout, select_candidates
from roxdrive.scenes import write_index, write_scene
from roxdrive.stages.evaluation import ClosedLoopEvalModule
from roxdrive.tables import draw_bev, format_table, rollout_pictures
from roxdrive.vocabulary import Vocabulary
from roxdrive.world_model import EmbeddedWorldModel

CHUNK = 12


@pytest.fixture(scope="module")
def scenes():
    return [straight_scene("car_ahead", car_x=20.0), straight_scene("free")]


def test_rollout_stops_at_the_first_terminal_event(scenes):
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK)
    rec = rollout(ConstantVelocityPlanner(), wm, scenes, torch.tensor([10, 10]), group_size=1, steps=4)
    # By hand: the ego (box 4.084 m shifted 0.5 m forward) at x = 5 + 0.5 j after j frames touches the car's rear
    # (20 - 2.25 = 17.75 m) once x + 0.5 + 2.042 >= 17.75, i.e. x >= 15.208: j = 21, the 9th point of step 1.
    assert rec.is_valid[0, 0].tolist() == [True, True, False, False]
    assert rec.is_terminal[0, 0].tolist() == [False, True, False, False]
    assert rec.terminal_index[0, 0, 1].item() == 8 and rec.is_collision[0, 0, 1]
    assert rec.reward[0, 0, 1].item() == -5.0 and math.isnan(rec.reward[0, 0, 2].item())
    assert torch.isnan(rec.executed[0, 0, 2:]).all()
    assert rec.is_valid[1, 0].all() and not rec.is_terminal[1].any()
    # the executed chunks continue the log at 6 m/s: step 3 ends 48 frames after the start, at x = 5 + 24
    assert rec.executed[1, 0, 3, -1, 0].item() == pytest.approx(29.0)
    assert rec.video.shape == (2, 1, 1 + 4 * CHUNK, 3, 16, 32)
    assert rec.video_valid[0, 0].sum().item() == 1 + 2 * CHUNK
    assert rec.consumed_generated.all()  # steps >= 1 observed generated frames
    ep = episode_summary(rec)
    assert ep["obj_collision"].tolist() == [[True], [False]] and ep["driving_score"][0, 0].item() == 0.0
    assert ep["steps"].tolist() == [[2], [4]]


def test_driving_score_and_table_on_hand_numbers():
    B, G, Lh = 1, 2, 2
    nan = math.nan
    rec = hand_record(B, G, Lh,
                      q_prog=[[[0.8, 0.6], [0.4, nan]]], q_comf=[[[1.0, 0.5], [0.9, nan]]],
                      q_obj=[[[1.0, 0.5], [0.0, nan]]], q_lane=[[[1.0, 1.0], [1.0, nan]]],
                      is_terminal=[[[False, False], [True, False]]], is_collision=[[[False, False], [True, False]]],
                      is_valid=[[[True, True], [True, False]]])
    ep = episode_summary(rec)
    # session 0: means 0.7, 0.75, 0.75, 1.0 -> DS = (5 * 0.7 + 3 * 0.75 + 0.75 + 1.0) / 10 = 0.75
    assert ep["driving_score"][0, 0].item() == pytest.approx(0.75)
    assert ep["clearance"][0, 0].item() == pytest.approx((0.75 + 1.0) / 2)
    assert ep["driving_score"][0, 1].item() == 0.0 and ep["steps"].tolist() == [[2, 1]]
    metrics = ClosedLoopMetrics()
    metrics.update(rec)
    out = {k: v.item() for k, v in metrics.compute().items()}
    assert out["closed_loop/obj_collisions"] == 1 and out["closed_loop/lane_violations"] == 0
    assert out["closed_loop/driving_score"] == pytest.approx(0.375)
    assert out["closed_loop/progress"] == pytest.approx((0.7 + 0.4) / 2)
    assert out["closed_loop/comfort"] == pytest.approx((0.75 + 0.9) / 2)
    assert out["closed_loop/episodes"] == 2 and out["closed_loop/steps"] == pytest.approx(1.5)
    table = format_table({"hand": out})
    assert "| hand | 1 | 0 | 1 | 0 | 0 | 0.550 | 0.825 |" in table and "driving_score" in table  # no at-fault flags given
    paired = format_table({"a": {"fewer_failures": 39.0, "more_failures": 7.0, "sign_test_p": 1.8e-06}})
    assert paired.splitlines()[-1] == "| a | 39 | 7 | 1.8e-06 |"  # a tiny p keeps its digits, not 0.000
    both = hand_record(1, 1, 1, q_prog=[[[0.0]]], q_comf=[[[0.0]]], q_obj=[[[0.0]]], q_lane=[[[0.0]]],
                       is_terminal=[[[True]]], is_collision=[[[True]]], is_lane_violation=[[[True]]],
                       is_valid=[[[True]]])
    metrics.update(both)  # an episode with both contacts counts in both columns and once as a failure
    out = {k: v.item() for k, v in metrics.compute().items()}
    counts = out["closed_loop/obj_collisions"], out["closed_loop/lane_violations"], out["closed_loop/failures"]
    assert counts == (2, 1, 2)


def hand_record(B, G, Lh, **fields) -> RolloutRecord:
    """A RolloutRecord of given step terms; the rest is empty."""
    t = {k: torch.tensor(v) for k, v in fields.items()}
    zeros = torch.zeros(B, G, Lh, dtype=torch.float64)
    flags = torch.zeros(B, G, Lh, dtype=torch.bool)
    return RolloutRecord(
        scene_id=["hand"] * B, group_size=G, chunk_frames=1, index=torch.zeros(B, G, Lh, dtype=torch.long),
        log_prob=zeros, logits=torch.zeros(B, G, Lh, 1), executed=torch.zeros(B, G, Lh, 1, 3),
        executed_ego=torch.zeros(B, G, Lh, 1, 3), start_xyyaw=torch.zeros(B, G, Lh, 3),
        start_frame=torch.zeros(B, G, Lh, dtype=torch.long),
        terms=dict(reward=zeros, q_obj=t["q_obj"].double(), q_lane=t["q_lane"].double(), q_prog=t["q_prog"].double(),
                   q_comf=t["q_comf"].double(), q_ctr=torch.full_like(zeros, math.nan), d_obj=zeros, d_lane=zeros,
                   is_collision=t["is_collision"], is_lane_violation=t.get("is_lane_violation", flags),
                   is_terminal=t["is_terminal"]),
        terminal_index=torch.full((B, G, Lh), -1),
        is_valid=t["is_valid"], obs_frames=torch.zeros(B, G, Lh, 1, 1, 3, 1, 1), obs_speed=zeros.float(),
        obs_acceleration=zeros.float(), obs_command=torch.ones(B, G, Lh, dtype=torch.long),
        video=torch.zeros(B, G, 1, 3, 1, 1), video_valid=torch.ones(B, G, 1, dtype=torch.bool),
        is_session_failed=torch.zeros(B, G, dtype=torch.bool), failure_reason=[[None] * G] * B,
        consumed_generated=torch.zeros(B, G, dtype=torch.bool), is_faithful=torch.ones(B, G, dtype=torch.bool),
        error_kind=torch.full((B, G), -1))


def test_sampling_log_probs_and_stored_observations(scenes):
    logits = torch.tensor([[0.0, 1.0, 0.5], [2.0, 0.0, 0.0]])
    k, log_p = select_candidates(logits, "argmax")
    assert k.tolist() == [1, 0]
    assert log_p[0].item() == pytest.approx(1.0 - math.log(1 + math.e + math.exp(0.5)))
    draws = [select_candidates(logits.repeat(500, 1), "sample", 2.0, torch.Generator().manual_seed(3))
             for _ in range(2)]
    assert torch.equal(draws[0][0], draws[1][0])
    share = (draws[0][0][0::2] == 1).float().mean().item()  # softmax([0, 1, 0.5] / 2)[1] = 0.419
    assert abs(share - 0.419) < 0.07

    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK)
    planner = ThreeSpeedPlanner()
    rec = rollout(planner, wm, scenes[1:], torch.tensor([10]), group_size=3, steps=2, select="sample",
                  generator=torch.Generator().manual_seed(0))
    # the sessions of one scene share the initial observation, so their first-step logits are equal
    assert torch.equal(rec.logits[0, 0, 0], rec.logits[0, 1, 0]) and torch.equal(rec.logits[0, 0, 0], rec.logits[0, 2, 0])
    # the GRPO stage re-runs the policy on the stored observations: it must see what the rollout saw
    again = planner(rec.observations())
    assert torch.allclose(again.logits, rec.logits.flatten(0, 2))
    expect = torch.log_softmax(rec.logits, -1).gather(-1, rec.index[..., None]).squeeze(-1)
    assert torch.allclose(rec.log_prob, expect)
    # the executed chunk is the selected candidate: speed 0, 6 or 9 m/s over 12 frames
    assert torch.allclose(rec.executed_ego[..., -1, 0], torch.tensor([0.0, 6.0, 9.0])[rec.index].double())


def test_bev_picture_marks_the_terminal_event(scenes):
    executed = torch.zeros(24, 3, dtype=torch.float64)
    executed[:, 0] = 5 + 0.5 * torch.arange(1, 25)
    start = torch.tensor([5.0, 0.0, 0.0], dtype=torch.float64)
    hit = np.asarray(draw_bev(scenes[0], executed, start, 31, terminal_point=20))
    safe = np.asarray(draw_bev(scenes[0], executed, start, 31))
    red = lambda img: ((img[..., 0] == 255) & (img[..., 1] == 40)).sum()  # noqa: E731
    assert hit.shape == (256, 256, 3) and red(hit) > 10 and red(safe) == 0
    green = ((safe[..., 1] == 220) & (safe[..., 0] == 60)).sum()
    assert green > 20  # the ego path is drawn


def test_action_following_errors_by_hand():
    commanded = torch.zeros(2, 4, 3, dtype=torch.float64)
    commanded[..., 0] = torch.arange(1, 5).double()
    estimated = commanded.clone()
    estimated[0, -1, :2] += torch.tensor([3.0, 4.0])  # 5 m off at the end only
    estimated[1, :, 2] += math.radians(10.0)
    err = trajectory_errors(estimated, commanded)
    assert err["fde"].tolist() == pytest.approx([5.0, 0.0]) and err["ade"].tolist() == pytest.approx([1.25, 0.0])
    assert err["rot_mean"].tolist() == pytest.approx([0.0, 10.0]) and err["rot_final"][1].item() == pytest.approx(10.0)
    # unfaithful videos whose estimates are far off are all ranked above the faithful ones
    cmd = torch.zeros(6, 4, 3, dtype=torch.float64)
    cmd[..., 0] = torch.arange(1, 5).double() * 2
    est = cmd.clone()
    faithful = torch.tensor([True, True, True, False, False, False])
    est[~faithful, :, 1] += torch.tensor([1.0, 2.0, 3.0])[:, None]
    row = action_following_row(est, cmd, faithful)
    assert row["auroc"] == 1.0 and row["kept_faithful"] == 1.0 and row["rejected_unfaithful"] == 1.0


def stored_datamodule(root, scenes, batch_size: int = 2) -> DrivingDataModule:
    """A closed-loop DataModule over ``scenes`` written to ``root / "data"`` (every one a test scene)."""
    for scene in scenes:
        write_scene(scene, root / "data" / f"{scene.scene_id}.npz")
    write_index(root / "data")
    return DrivingDataModule(source="scenes", root=str(root / "data"), task="closed_loop", batch_size=batch_size,
                             num_workers=0, image_height=16, image_width=32, rollout_frames=48)


def test_eval_stage_runs_end_to_end(tmp_path, scenes, capsys):
    dm = stored_datamodule(tmp_path, scenes)
    module = ClosedLoopEvalModule(planner="constant_velocity", bev_images=2)
    trainer = pl.Trainer(accelerator="cpu", logger=CSVLogger(tmp_path / "runs"), enable_progress_bar=False,
                         enable_checkpointing=False, enable_model_summary=False)
    trainer.test(module, datamodule=dm)
    metrics = trainer.callback_metrics
    assert metrics["closed_loop/obj_collisions"].item() == 1.0 and metrics["closed_loop/episodes"].item() == 2.0
    assert metrics["closed_loop/lane_violations"].item() == 0.0
    folder = tmp_path / "runs" / "lightning_logs" / "version_0"
    assert (folder / "closed_loop.csv").is_file() and "driving_score" in (folder / "closed_loop.md").read_text()
    assert len(list((folder / "bev").glob("*.png"))) == 2
    assert f"| constant_velocity [{weights_hash(ConstantVelocityPlanner())}] | 1 | 0 |" in capsys.readouterr().out
    with pytest.raises(ValueError, match="preset"):
        ClosedLoopEvalModule(planner="constant_velocity", preset="carla")


def test_eval_stage_prints_the_paired_table_with_its_reference(tmp_path, scenes, capsys):
    planner, paths = planner_checkpoints(tmp_path)
    dm = stored_datamodule(tmp_path, scenes)
    module = ClosedLoopEvalModule(planner=str(paths["pretrain"]), reference="constant_velocity", steps=2,
                                  chunk_frames=CHUNK, episodes_per_scene=3, episode_stride=6, bev_images=0)
    trainer = pl.Trainer(accelerator="cpu", logger=CSVLogger(tmp_path / "runs"), enable_progress_bar=False,
                         enable_checkpointing=False, enable_model_summary=False)
    trainer.test(module, datamodule=dm)
    out, metrics = capsys.readouterr().out, trainer.callback_metrics
    # the same two planners, driven apart on the same episodes and paired outside the stage
    start = dm.window_spec().before  # a test scene's one closed-loop window starts after its history
    episodes, starts = episode_starts(scenes, torch.tensor([start, start]), 3, 6, 2 * CHUNK)
    expect = paired_flips(
        closed_loop_outcomes(ConstantVelocityPlanner(), EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK), episodes,
                             starts, 2),
        closed_loop_outcomes(planner.eval(), EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK), episodes, starts, 2))
    for key in ("closed_loop/fewer_failures", "closed_loop/more_failures", "closed_loop/scenes_fewer_failures",
                "closed_loop/scenes_more_failures", "closed_loop/paired_episodes", "closed_loop/paired_scenes"):
        assert metrics[key].item() == expect[key], key
    assert metrics["closed_loop/paired_scenes"].item() == 2 and metrics["closed_loop/paired_episodes"].item() == 6
    assert f"constant_velocity [{weights_hash(ConstantVelocityPlanner())}] (reference)" in out
    assert f"[{weights_hash(planner)}]" in out and "scene flips fewer / more" in out


def test_evaluator_pictures_and_sessions(scenes):
    evaluator = ClosedLoopEvaluator(EmbeddedWorldModel(TINY_CAMERA, chunk_frames=24), steps=2)
    rec = evaluator(ConstantVelocityPlanner(), scenes, torch.tensor([10, 10]))
    pictures = rollout_pictures(rec, scenes)
    assert [c.split(":")[1].split(",")[0].strip() for c, _ in pictures] == ["collision", "safe"]
    assert evaluator.metrics.compute()["closed_loop/obj_collisions"].item() == 1.0


def planner_checkpoints(tmp_path):
    """A tiny CameraPlanner saved as a ``pretrain`` checkpoint and as a ``grpo`` one (the GRPO stage stores the
    policy under ``policy.``), plus an ``avfe``-stamped file that must be refused."""
    planner = CameraPlanner(num_anchors=3, horizon=CHUNK, history_frames=3, channels=(8, 8), hidden_dim=16)
    anchors = torch.zeros(3, CHUNK, 3)
    anchors[..., 0] = torch.tensor([0.0, 6.0, 9.0])[:, None] * torch.arange(1, CHUNK + 1) / 12.0
    planner.set_vocabulary(anchors)
    with torch.no_grad():
        planner.classification_head.bias.add_(0.3)  # trained-looking weights
    vocab = Vocabulary(anchors=anchors, frame_rate=12.0, horizon_frames=CHUNK, source="test", k=3, seed=0)
    paths = {}
    for stage, prefix in (("pretrain", "planner."), ("grpo", "policy.")):
        ckpt = {"state_dict": {prefix + k: v for k, v in planner.state_dict().items()}}
        stamp(ckpt, stage, **planner_meta(planner, vocab, planner.config(), state_prefix=prefix))
        paths[stage] = tmp_path / f"{stage}.ckpt"
        torch.save(ckpt, paths[stage])
    paths["avfe"] = tmp_path / "avfe.ckpt"
    torch.save({"roxdrive_stage": "avfe", "state_dict": {}}, paths["avfe"])
    return planner, paths


def test_eval_stage_loads_pretrain_and_grpo_checkpoints(tmp_path, scenes):
    planner, paths = planner_checkpoints(tmp_path)
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK)
    expect = rollout(planner.eval(), wm, scenes, torch.tensor([10, 10]), 1, 2)
    for stage in ("pretrain", "grpo"):
        module = ClosedLoopEvalModule(planner=str(paths[stage]), steps=2, chunk_frames=CHUNK)
        rec = rollout(module.planner.eval(), wm, scenes, torch.tensor([10, 10]), 1, 2)
        assert torch.equal(rec.index, expect.index) and torch.allclose(rec.logits, expect.logits), stage
    with pytest.raises(CheckpointError, match="written by stage 'avfe'.*pretrain or grpo"):
        ClosedLoopEvalModule(planner=str(paths["avfe"]))
    with pytest.raises(CheckpointError, match="does not exist.*configs/pretrain.yaml"):
        ClosedLoopEvalModule(planner=str(tmp_path / "missing.ckpt"))


def test_presets_pick_horizon_and_scorer():
    for preset, (steps, chunk), quality in (("nuscenes", (2, 24), "clearance"), ("inhouse", (10, 8), "centering"),
                                            ("embedded", (4, 12), "clearance")):
        module = ClosedLoopEvalModule(planner="constant_velocity", preset=preset)
        assert (module.steps, module.chunk_frames) == (steps, chunk)
        assert module.scorer_config.quality_term == quality
    inhouse = ClosedLoopEvalModule(planner="constant_velocity", preset="inhouse").scorer_config
    assert inhouse.ego_length is None and inhouse.gate_progress and inhouse.ego_shift == 0.0
    ablation = ClosedLoopEvalModule(planner="constant_velocity", scorer_overrides={"use_collision": False})
    assert not ablation.scorer_config.use_collision and ablation.scorer_config.use_lane
    with pytest.raises(ValueError, match="unknown ScorerConfig fields"):
        ClosedLoopEvalModule(planner="constant_velocity", scorer_overrides={"c_fial": -1.0})


def test_closed_loop_command_compares_planners(tmp_path, scenes, capsys):
    _, paths = planner_checkpoints(tmp_path)
    for scene in scenes:
        write_scene(scene, tmp_path / "data" / f"{scene.scene_id}.npz")
    write_index(tmp_path / "data")
    main(["closed-loop", "--planner", str(paths["grpo"]), "constant_velocity", "--source", "scenes",
          "--root", str(tmp_path / "data"), "--image-height", "16", "--image-width", "32", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert ("| planner | obj_collisions | lane_violations | failures | at_fault_collisions | at_fault_failures | "
            "progress | comfort | clearance |") in out
    # constant velocity drives into the parked car ahead: a collision, at fault
    grpo, cv = (f"{paths['grpo']} [{weights_hash(load_planner(paths['grpo']))}]",
                f"constant_velocity [{weights_hash(ConstantVelocityPlanner())}]")
    assert f"| {grpo} |" in out and f"| {cv} | 1 | 0 | 1 | 1 | 1 |" in out
    assert "| episode flips fewer / more | episode p | scene flips fewer / more | scene p |" in out
    assert f"| {cv} | 2 | 2 | 0 / 1 |" in out  # paired with the first planner: 2 episodes on 2 scenes
    rows = list(csv.reader(open(tmp_path / "closed_loop.csv")))
    assert [r[0] for r in rows] == ["planner", grpo, cv] and "closed_loop/scene_sign_test_p" in rows[0]


def test_faithful_world_model_row_equals_the_logged_video_row(scenes):
    """At unfaithful_prob 0 the world model's videos are the logged renders, so with one session per scene and
    the same AVFE noise the Table 2 rows agree exactly (any AVFE, trained or not)."""
    torch.manual_seed(0)
    avfe = AVFE(InverseDynamicsVelocityField(d_model=16, num_layers=1, num_heads=2, channels=(8, 8))).eval()
    rows = action_following(avfe, scenes, torch.tensor([10, 10]), TINY_CAMERA, unfaithful_probs=(0.0,), frames=24,
                            group_size=1)
    assert list(rows) == ["GT video", "embedded p=0"]
    assert rows["GT video"] == rows["embedded p=0"] and rows["GT video"]["videos"] == 2


class SecondStepFails(EmbeddedWorldModel):
    """Session 1 raises at its second step; the embedded model otherwise."""

    def generate(self, sessions, index, commanded, frames):
        if 1 in index.tolist() and int(sessions.steps_taken[1]) == 1:
            raise RuntimeError("out of memory")
        return super().generate(sessions, index, commanded, frames)


def test_failed_session_leaves_the_rollout_and_the_table(scenes):
    evaluator = ClosedLoopEvaluator(SecondStepFails(TINY_CAMERA, chunk_frames=CHUNK), steps=3, group_size=2)
    rec = evaluator(ConstantVelocityPlanner(), scenes[1:], torch.tensor([10]))
    assert rec.is_session_failed.tolist() == [[False, True]] and "out of memory" in rec.failure_reason[0][1]
    assert rec.is_valid.tolist() == [[[True, True, True], [True, False, False]]]  # the batch went on
    assert not torch.isnan(rec.reward[0, 0]).any()  # the healthy session was scored at every step
    out = evaluator.metrics.compute()
    assert out["closed_loop/episodes"].item() == 1 and out["closed_loop/failed_sessions"].item() == 1


class StandStill(nn.Module):
    """One candidate: stay at the current pose (never reaches the parked car of ``car_ahead``)."""

    def forward(self, obs):
        return PlannerOutput(torch.zeros(len(obs.speed), 1, CHUNK, 3), torch.zeros(len(obs.speed), 1))


def test_episode_starts_keep_the_episodes_that_fit():
    long, short = straight_scene("a", T=80), straight_scene("b", T=40)
    scenes, starts = episode_starts([long, short], torch.tensor([10, 4]), per_scene=5, stride=12, span=24)
    assert starts.tolist() == [10, 22, 34, 46, 4]  # 58 + 24 > 79; 16 + 24 > 39
    assert [s.scene_id for s in scenes] == ["a", "a", "a", "a", "b"]


def test_compare_planners_pairs_each_planner_with_the_first(scenes):
    planners = {"cv": ConstantVelocityPlanner(), "still": StandStill(), "cv again": ConstantVelocityPlanner()}
    rows = compare_planners(planners, lambda: EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK), scenes,
                            torch.tensor([10, 10]), steps=2)
    assert rows["cv"]["closed_loop/failures"] == 1 and "closed_loop/fewer_failures" not in rows["cv"]
    assert rows["still"]["closed_loop/failures"] == 0  # the parked car at x = 20 m is never reached
    assert (rows["still"]["closed_loop/fewer_failures"], rows["still"]["closed_loop/more_failures"]) == (1, 0)
    assert rows["still"]["closed_loop/sign_test_p"] == 1.0  # one flip proves nothing
    assert (rows["cv again"]["closed_loop/fewer_failures"], rows["cv again"]["closed_loop/more_failures"]) == (0, 0)


class DrawLog(EmbeddedWorldModel):
    """The embedded world model, remembering each reset's error draw."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.draws = []

    def reset(self, scenes, start_frames, group_size):
        sessions = super().reset(scenes, start_frames, group_size)
        self.draws.append(sessions.state["error_kind"].clone())
        return sessions


def test_the_reference_drives_the_same_world_model_draws(tmp_path, scenes):
    """Planner and reference against an unfaithful world model: each batch's reference sessions are rewound to the
    planner's error draws (without the rewind the second reset of the same episodes draws other errors)."""
    _, paths = planner_checkpoints(tmp_path)
    dm = stored_datamodule(tmp_path, scenes, batch_size=1)
    wm = DrawLog(TINY_CAMERA, chunk_frames=CHUNK, unfaithful_prob=0.5, seed=3)
    module = ClosedLoopEvalModule(planner=str(paths["pretrain"]), reference="constant_velocity", world_model=wm,
                                  steps=2, group_size=8, bev_images=0)
    trainer = pl.Trainer(accelerator="cpu", logger=False, enable_progress_bar=False, enable_checkpointing=False,
                         enable_model_summary=False, default_root_dir=tmp_path)
    trainer.test(module, datamodule=dm)
    assert len(wm.draws) == 4  # two batches, each driven by the planner, then by the reference
    assert torch.equal(wm.draws[0], wm.draws[1]) and torch.equal(wm.draws[2], wm.draws[3])
    assert not torch.equal(wm.draws[0], wm.draws[2])  # the stream goes on from batch to batch
    assert (wm.draws[0] >= 0).any()  # some sessions are unfaithful
