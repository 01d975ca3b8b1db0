"""The GRPO stage on a tiny world: checkpoint errors, the optimizer's reach and schedule, tree rollouts, a fit
with filtering / revision / validation / checkpointing, and kill-and-resume (the 2-process DDP run is in
test_grpo_ddp.py)."""

import copy

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene
from grpo_world import CHUNK, STEPS, N, anchors, datamodule, make_world
from lightning.pytorch.callbacks import Callback, ModelCheckpoint
from roxdrive.callbacks import AVFEFilter, HardScene, HardSceneQueue
from roxdrive.datamodules import DrivingDataModule
from update_trace import UpdateTrace

from roxdrive.batches import ClosedLoopBatch
from roxdrive.checkpoints import CheckpointError, load_checkpoint_file, load_planner
from roxdrive.evaluation import ClosedLoopEvaluator
from roxdrive.grpo_update import (
    AdvantageConfig,
    AllScenes,
    DynamicSampling,
    GreedyFailureMining,
    GroupConfig,
    GRPOUpdate,
    OptimisationConfig,
    RegularisationConfig,
    SelectionConfig,
    ValidationConfig,
)
from roxdrive.planner import CameraPlanner
from roxdrive.rollout import observation_rows, tree_rollout
from roxdrive.scoring import ScorerConfig
from roxdrive.stages.checkpoint_io import SafeCheckpointIO
from roxdrive.stages.grpo import GRPOModule
from roxdrive.timing import Timer
from roxdrive.vocabulary import VocabularyError, save_vocabulary
from roxdrive.world_model import EmbeddedWorldModel


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return make_world(tmp_path_factory.mktemp("grpo_world"))


def grpo_module(world, **kwargs) -> GRPOModule:
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, unfaithful_prob=0.5, seed=0)
    defaults = dict(planner_checkpoint=world["planner"], world_model=wm, group=GroupConfig(size=3, steps=STEPS),
                    picture_every_n_updates=0)
    return GRPOModule(**{**defaults, **kwargs})


def trainer(tmp_path, max_steps: int, callbacks=(), **kwargs) -> pl.Trainer:
    options = dict(accelerator="cpu", devices=1, max_steps=max_steps, logger=False, enable_progress_bar=False,
                   enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0, default_root_dir=tmp_path)
    return pl.Trainer(callbacks=list(callbacks), **{**options, **kwargs})


def policy_vector(module: GRPOModule, name: str = "policy") -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in getattr(module, name).parameters()])


# ------------------------------------------------------------------------------------------ checkpoints
def test_wrong_stage_and_mismatched_vocabulary_checkpoints_are_clear_errors(world, tmp_path):
    with pytest.raises(CheckpointError, match="written by stage 'avfe'.*configs/pretrain.yaml"):
        grpo_module(world, planner_checkpoint=world["avfe"])
    with pytest.raises(CheckpointError, match="does not exist"):
        grpo_module(world, planner_checkpoint=str(tmp_path / "missing.ckpt"))
    other = save_vocabulary(tmp_path / "other.npz", anchors((0.0, 2.0, 4.0, 8.0)).numpy(), 12.0, "test", 0, 1)
    with pytest.raises(VocabularyError, match="another vocabulary"):
        grpo_module(world, vocabulary=str(other))
    module = grpo_module(world)
    with pytest.raises(CheckpointError, match="stage 'pretrain'.*configs/grpo.yaml"):  # --ckpt_path <pretrain>
        module.on_load_checkpoint(load_checkpoint_file(world["planner"]))
    avfe_filter = AVFEFilter(checkpoint=world["planner"])
    with pytest.raises(CheckpointError, match="configs/avfe.yaml"):
        avfe_filter.setup(pl.Trainer(logger=False), module, "fit")


# ------------------------------------------------------------------------------------------------- fit
class Recorder(Callback):
    """Keeps the metrics of every update and of every validation, and the parameter ids the optimizer holds."""

    def __init__(self):
        self.updates, self.validations, self.optimized = [], [], set()

    def on_train_start(self, trainer, pl_module):
        self.optimized = {id(p) for g in trainer.optimizers[0].param_groups for p in g["params"]}
        self.lrs = [g["lr"] for g in trainer.optimizers[0].param_groups]

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.updates.append({k: float(v) for k, v in trainer.callback_metrics.items()})

    def on_validation_end(self, trainer, pl_module):
        self.validations.append({k: float(v) for k, v in trainer.callback_metrics.items()
                                 if k.startswith("closed_loop/")})


UPDATE_KEYS = ("train/return_mean", "train/advantage_mean", "train/advantage_std", "train/faithful_fraction",
               "train/terminal_rate", "train/zero_std_group_fraction", "loss/cl_grpo", "loss/kl", "loss/entropy",
               "loss/total", "lr/heads", "lr/backbone", "train/queue_size", "time/world_model", "time/policy",
               "time/rollout_scoring_and_glue", "time/rollouts_per_s")


def test_fit_trains_only_the_policy_revises_validates_and_checkpoints(world, tmp_path):
    module = grpo_module(world, validation=ValidationConfig(episodes_per_scene=3, episode_stride=30))
    reference_before, policy_before = policy_vector(module, "reference"), policy_vector(module)
    queue = HardSceneQueue(every_n_updates=2, max_steps_per_scene=2)
    queue.admit(["t_car"], torch.tensor([8]), torch.tensor([True]))  # a hard scene waiting for update 2
    recorder = Recorder()
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, every_n_train_steps=2)
    fit = trainer(tmp_path, 2, [AVFEFilter(checkpoint=world["avfe"]), queue, recorder, ckpt],
                  limit_val_batches=1.0, val_check_interval=2, check_val_every_n_epoch=None)
    fit.fit(module, datamodule(world))

    trainable = {id(p) for p in module.policy.parameters()}
    assert recorder.optimized == trainable  # pi_ref and the world model are in no optimizer group
    assert recorder.lrs == pytest.approx([1e-4, 1e-5])  # heads at the base lr, the rest at 0.1x
    head = {id(p) for p in module.policy.head_parameters()}
    assert {id(p) for p in fit.optimizers[0].param_groups[0]["params"]} == head
    assert torch.equal(policy_vector(module, "reference"), reference_before)  # frozen
    assert not torch.equal(policy_vector(module), policy_before)
    assert module.updates == 2 and fit.global_step == 2  # one optimizer step per update, revision included

    first, second = recorder.updates
    assert not [k for k in (*UPDATE_KEYS, "train/avfe_eligible_fraction") if k not in first]
    # update 2 revised t_car (queued above) and whatever updates 1-2 admitted: 2 logged states per scene
    assert first["revision/samples"] == 0.0 and np.isnan(first["revision/loss"])  # no revision at update 1
    assert second["revision/samples"] in (2.0, 4.0, 6.0, 8.0)
    assert second["revision/grad_norm"] > 0 and len(queue) == 0 and queue.revisions == 1  # queue consumed
    assert 0.0 <= first["train/faithful_fraction"] <= 1.0
    (validation,) = recorder.validations
    assert {"closed_loop/obj_collisions", "closed_loop/lane_violations", "closed_loop/driving_score"} <= validation.keys()
    assert validation["closed_loop/episodes"] == 2  # v_car from frames 8 and 38; 68 + 12 runs past its 80 frames
    # beside it, the pretrained planner on the same episodes, measured here independently
    independent = ClosedLoopEvaluator(EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0), STEPS)
    independent(load_planner(world["planner"]).eval(), [straight_scene("v_car", car_x=20.0, split="val")] * 2,
                torch.tensor([8, 38]))
    table = independent.metrics.compute()
    assert validation["closed_loop/reference_failures"] == table["closed_loop/failures"].item()
    assert validation["closed_loop/reference_driving_score"] == pytest.approx(table["closed_loop/driving_score"].item())

    saved = load_checkpoint_file(tmp_path / "ckpt" / "last.ckpt")
    assert saved["roxdrive_stage"] == "grpo" and saved["roxdrive_grpo"]["updates"] == 2
    assert not [k for k in saved["state_dict"] if not k.startswith("policy.")]  # no pi_ref, no world model
    reloaded = load_planner(tmp_path / "ckpt" / "last.ckpt")  # what configs/eval.yaml does
    assert torch.equal(torch.cat([p.flatten() for p in reloaded.parameters()]), policy_vector(module))


def test_learning_rate_schedule_by_update():
    """Paper: 1e-4, then 3e-5 after 50 updates and 1e-5 after 100; the backbone stays at 0.1x throughout."""
    module = GRPOModule.__new__(GRPOModule)  # only the schedule's knobs are needed
    pl.LightningModule.__init__(module)
    module.optimisation = OptimisationConfig()
    module.policy = CameraPlanner(num_anchors=2, horizon=N, channels=(4,), hidden_dim=8)
    config = module.configure_optimizers()
    optimizer, schedule = config["optimizer"], config["lr_scheduler"]["scheduler"]
    assert optimizer.defaults["weight_decay"] == 0.01 and type(optimizer).__name__ == "AdamW"
    used = []
    for _ in range(120):  # update u uses the lr set after u - 1 scheduler steps
        used.append([g["lr"] for g in optimizer.param_groups])
        optimizer.step()
        schedule.step()
    assert used[0] == pytest.approx([1e-4, 1e-5]) and used[49] == pytest.approx([1e-4, 1e-5])
    assert used[50] == pytest.approx([3e-5, 3e-6]) and used[99] == pytest.approx([3e-5, 3e-6])
    assert used[100] == pytest.approx([1e-5, 1e-6]) and used[119] == pytest.approx([1e-5, 1e-6])


# ------------------------------------------------------------------------------------------ tree mode
def test_tree_rollout_enumerates_distinct_branches_and_masks_ended_ones(world):
    """b = K = 4 branches per stage, 2 stages: 16 leaves. A parked car 8 m ahead: the 9 m/s branch hits it in
    stage 0 (by hand: front = 4 + 4.5 + 0.5 + 2.04 = 11.04 m > rear 9.75 m), so 3 of its 4 leaves are copies."""
    scene = straight_scene("near_car", car_x=12.0)
    planner = load_planner(world["planner"])
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    record, is_absent, state_of = tree_rollout(planner, wm, [scene], torch.tensor([8]), 4, 2, ScorerConfig.nuscenes(),
                                               1.0, torch.Generator().manual_seed(0), 3, 4, Timer())
    index = record.index[0]  # (16, 2)
    assert sorted(index[::4, 0].tolist()) == [0, 1, 2, 3]  # stage 0 enumerates every candidate once
    assert all(len(set(index[4 * j: 4 * j + 4, 0].tolist())) == 1 for j in range(4))  # leaves share ancestors
    crashed = int(torch.nonzero(index[::4, 0] == 3).flatten()) * 4  # first leaf of the 9 m/s branch
    assert record.is_terminal[0, crashed, 0] and not record.is_valid[0, crashed: crashed + 4, 1].any()
    assert is_absent[0].tolist() == [crashed < g < crashed + 4 for g in range(16)]
    for j in range(4):  # every other branch is expanded into 4 distinct second-stage candidates
        if 4 * j != crashed and not record.is_terminal[0, 4 * j, 0]:
            assert sorted(index[4 * j: 4 * j + 4, 1].tolist()) == [0, 1, 2, 3]
            # the second stage starts where the branch's first chunk ended
            torch.testing.assert_close(record.start_xyyaw[0, 4 * j, 1], record.executed[0, 4 * j, 0, -1])
    assert len(state_of[0, :, 0].unique()) == 1 and len(state_of[0, :, 1].unique()) == 4
    assert record.video.shape[:3] == (1, 16, 1 + 2 * CHUNK)


def test_fit_in_tree_mode(world, tmp_path):
    recorder = Recorder()
    module = grpo_module(world, group=GroupConfig(mode="tree", size=2, steps=STEPS))
    trainer(tmp_path, 1, [recorder]).fit(module, datamodule(world, batch_size=1))
    (metrics,) = recorder.updates
    assert 1.0 <= metrics["train/group_members"] <= 4.0 and np.isfinite(metrics["loss/total"])
    assert metrics["train/faithful_fraction"] == 1.0  # no AVFEFilter: "RL w. All Rollouts" keeps everything


# ------------------------------------------------------------------------------------ kill and resume
class Crash(Callback):
    """Kills the run at the start of the update after ``after`` updates (a crash, not a clean stop)."""

    def __init__(self, after: int):
        self.after = after

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if trainer.global_step == self.after:
            raise RuntimeError("killed")


class ResumeProbe(Callback):
    """What the resumed run holds when its first update starts."""

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if not hasattr(self, "updates"):
            optimizer = trainer.optimizers[0]
            self.updates, self.global_step = pl_module.updates, trainer.global_step
            self.adam_steps = {float(s["step"]) for s in optimizer.state.values()}
            self.schedule_steps = trainer.lr_scheduler_configs[0].scheduler.last_epoch
            self.generator = pl_module.generator.get_state()
            self.policy = policy_vector(pl_module)


def test_kill_and_resume_restores_queue_counter_optimizer_and_rng(world, tmp_path):
    queue = HardSceneQueue(every_n_updates=100)
    queue.admit(["t_free"], torch.tensor([38]), torch.tensor([True]))
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True, every_n_train_steps=1)
    with pytest.raises(RuntimeError, match="killed"):
        trainer(tmp_path, 5, [queue, ckpt, Crash(after=3)]).fit(grpo_module(world), datamodule(world))
    last = tmp_path / "ckpt" / "last.ckpt"
    saved = load_checkpoint_file(last)  # plain types only: weights_only=True
    assert saved["roxdrive_grpo"]["updates"] == 3
    saved_queue = [HardScene(sid, start) for sid, start in saved["callbacks"]["HardSceneQueue"]["queues"][0]]
    assert HardScene("t_free", 38) in saved_queue and saved_queue == list(queue.queue)

    resumed_queue, probe = HardSceneQueue(every_n_updates=100), ResumeProbe()
    module = grpo_module(world)
    resumed = trainer(tmp_path, 4, [resumed_queue, probe], plugins=[SafeCheckpointIO()])  # as train.py loads
    resumed.fit(module, datamodule(world), ckpt_path=str(last))
    assert (probe.updates, probe.global_step, probe.schedule_steps) == (3, 3, 3)
    assert probe.adam_steps == {3.0}
    assert torch.equal(probe.generator, saved["roxdrive_grpo"]["generator"])
    assert torch.equal(probe.policy, torch.cat([v.flatten() for k, v in saved["state_dict"].items()
                                                if k.startswith("policy.") and "vocabulary" not in k]))
    assert list(resumed_queue.queue)[: len(saved_queue)] == saved_queue and module.updates == 4


# ------------------------------------------------------------------------------------- scene selection
def test_greedy_failure_mining_keeps_the_windows_the_policy_fails(world):
    # a policy that always takes the 9 m/s anchor: from frame 26 (ego front at 13 + 2.54 m) it reaches the car parked
    # at 22 m (rear at 19.75 m) within the 2 x 6 frames (1 s: 24.5 m); from frame 8 (front at 6.54 m) it does not
    policy = load_planner(world["planner"])
    with torch.no_grad():
        policy.classification_head.bias.copy_(torch.tensor([-100.0, -100.0, -100.0, 100.0]))
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK)
    scorer = ScorerConfig.nuscenes()

    def mine(rule, batch):
        return rule.windows(batch, policy, wm, STEPS, scorer, history_frames=3, history_stride=4)

    car, free = straight_scene("t_car", car_x=22.0, split="train"), straight_scene("t_free", split="train")
    batch = ClosedLoopBatch(scenes=[free, car, car, car], start_frame=torch.tensor([8, 26, 8, 26]),
                            scene_id=["t_free", "t_car", "t_car", "t_car"])
    mined, is_greedy_failure = mine(GreedyFailureMining(scenes_per_update=1), batch)
    assert is_greedy_failure.tolist() == [False, True, False, True]
    assert mined.scene_id == ["t_car"] and mined.start_frame.tolist() == [26]  # the first failure, capped at 1
    safe = ClosedLoopBatch(scenes=[free, car], start_frame=torch.tensor([8, 8]), scene_id=["t_free", "t_car"])
    fallback, none_failed = mine(GreedyFailureMining(scenes_per_update=1), safe)
    assert none_failed.tolist() == [False, False] and fallback.scene_id == ["t_free"]  # the first window
    every, _ = mine(GreedyFailureMining(), safe)  # no cap and no failure: every window, so the update still runs
    assert every.scene_id == ["t_free", "t_car"]
    unmined, flags = mine(AllScenes(), batch)
    assert unmined is batch and flags is None
    mixed, _ = mine(GreedyFailureMining(scenes_per_update=3, mined_share=0.34), batch)
    # round(0.34 * 3) = 1 failure, then the first two other windows
    assert mixed.scene_id == ["t_free", "t_car", "t_car"] and mixed.start_frame.tolist() == [8, 26, 8]
    assert isinstance(SelectionConfig("greedy_failures", 2, 0.5).rule(), GreedyFailureMining)
    assert isinstance(SelectionConfig("mixed").rule(), DynamicSampling)


def test_mixed_selection_keeps_the_first_mixed_groups():
    from roxdrive.grpo import GroupOutcomes, first_selected

    assert first_selected(torch.tensor([True, False, True, True]), 2).tolist() == [True, False, True, False]
    assert first_selected(torch.tensor([False, True]), None).tolist() == [False, True]
    outcomes = GroupOutcomes(torch.tensor([True, False, True, True]), torch.tensor([False, True, False, False]),
                             torch.zeros(4, dtype=torch.bool))
    assert DynamicSampling(scenes_per_update=2).groups(outcomes).tolist() == [True, False, True, False]
    assert AllScenes(scenes_per_update=2).groups(outcomes).tolist() == [True, True, True, True]


def test_fit_with_scene_selection_and_batch_scale_logs_the_group_statistics(world, tmp_path):
    module = grpo_module(world, selection=SelectionConfig("greedy_failures", scenes_per_update=1),
                         advantage=AdvantageConfig(scale="batch"))
    recorder = Recorder()
    trainer(tmp_path, 2, [recorder]).fit(module, datamodule(world, batch_size=2))
    for stats in recorder.updates:
        assert 0.0 <= stats["train/greedy_failure_fraction"] <= 1.0
        shares = stats["train/all_safe_advantage_share"], stats["train/mixed_advantage_share"]
        assert all(0.0 <= s <= 1.0 for s in shares) and sum(shares) <= 1.0 + 1e-6
        fractions = [stats[f"train/{k}_group_fraction"] for k in ("mixed", "all_safe", "all_failed")]
        assert sum(fractions) == pytest.approx(1.0)  # one scene per update, kept whole (no filter)
    assert module.updates == 2


def test_bad_selection_knobs_are_clear_errors(world):
    with pytest.raises(ValueError, match="advantage.scale='rank'.*selection.scenes='best'.*mined_share=1.5.*"
                                         "scenes_per_update=0"):
        grpo_module(world, advantage=AdvantageConfig(scale="rank"),
                    selection=SelectionConfig("best", scenes_per_update=0, mined_share=1.5))


def test_first_decision_rollout_enumerates_the_first_step_then_drives_greedily(world):
    """G = K = 4 distinct first decisions per scene, then the greedy policy; a parked car 8 m ahead ends the 9 m/s
    branch in its first step (test_tree_rollout's hand computation), the others drive on."""
    from roxdrive.rollout import first_decision_rollout

    scene = straight_scene("near_car", car_x=12.0)
    planner = load_planner(world["planner"])
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    record, is_absent, state_of = first_decision_rollout(planner, wm, [scene, straight_scene("free")],
                                                         torch.tensor([8, 8]), 4, STEPS, ScorerConfig.nuscenes(), 1.0,
                                                         torch.Generator().manual_seed(0), 3, 4, Timer())
    assert record.index.shape == (2, 4, STEPS) and not is_absent.any()
    for b in range(2):
        assert sorted(record.index[b, :, 0].tolist()) == [0, 1, 2, 3]
    later = record.is_valid[..., 1:]  # every later decision is the argmax of the logits it was taken on
    assert torch.equal(record.index[..., 1:][later], record.logits[..., 1:, :].argmax(-1)[later])
    crashed = int(torch.nonzero(record.index[0, :, 0] == 3).flatten())
    assert record.is_terminal[0, crashed, 0] and not record.is_valid[0, crashed, 1:].any()
    torch.testing.assert_close(record.start_xyyaw[0, 0, 1], record.executed[0, 0, 0, -1])  # steps chain on
    assert (state_of[:, :, 0] == state_of[:, :1, 0]).all() and len(state_of[:, :, 1:].unique()) == 2 * 4 * (STEPS - 1)
    assert record.video.shape[:3] == (2, 4, 1 + STEPS * CHUNK)
    assert record.video_valid[0, crashed].tolist() == [True] * (1 + CHUNK) + [False] * ((STEPS - 1) * CHUNK)


def test_fit_in_first_decision_mode_reads_only_the_first_step(world, tmp_path):
    module = grpo_module(world, group=GroupConfig(mode="first", size=4, steps=STEPS))
    policy_before = policy_vector(module)
    read, valid = [], []

    class Spy(Callback):  # wraps the update rule's methods once setup has built it
        def on_train_start(self, trainer, pl_module):
            rule = pl_module.rule
            policy_logits, losses = rule.policy_logits, rule.losses

            def spy_logits(record, state_of, rows):  # the flat B * G * L rows whose log-probs, KL, entropy are read
                read.append(rows.clone())
                return policy_logits(record, state_of, rows)

            def spy_losses(group, advantage, keep):
                valid.append(group.record.is_valid.clone())
                return losses(group, advantage, keep)

            rule.policy_logits, rule.losses = spy_logits, spy_losses

    recorder = Recorder()
    trainer(tmp_path, 2, [Spy(), recorder]).fit(module, datamodule(world))
    assert module.updates == 2 and not torch.equal(policy_vector(module), policy_before)
    assert torch.equal(policy_vector(module, "reference"), policy_vector(grpo_module(world), "reference"))
    assert len(valid) == len(read) == 2  # one read per update: the checks below are not over empty lists
    assert all(v[..., 1:].any() for v in valid)  # the greedy later steps were driven ...
    assert all(len(rows) and (rows % STEPS == 0).all() for rows in read)  # ... but only first decisions are read
    assert len(recorder.updates) == 2 and all(stats["train/logprob_gap_max"] < 1e-5 for stats in recorder.updates)


def test_fit_in_induced_mode_with_filter_queue_and_budget_normaliser(world, tmp_path):
    """The induced mode in the full system: the AVFE filter and the queue on, an unfaithful world model, the loss
    normalised by the group budget. Only each group's branch decision is read, every update logs its branch."""
    module = grpo_module(world, group=GroupConfig(mode="induced", size=4, steps=STEPS, branch_steps=[1]),
                         advantage=AdvantageConfig(normaliser="budget"))
    policy_before, read, groups = policy_vector(module), [], []

    class Spy(Callback):
        def on_train_start(self, trainer, pl_module):
            rule = pl_module.rule
            policy_logits, losses = rule.policy_logits, rule.losses

            def spy_logits(record, state_of, rows):
                read.append(rows.clone())
                return policy_logits(record, state_of, rows)

            def spy_losses(group, advantage, keep):
                groups.append(group)
                return losses(group, advantage, keep)

            rule.policy_logits, rule.losses = spy_logits, spy_losses

    recorder = Recorder()
    callbacks = [AVFEFilter(checkpoint=world["avfe"]), HardSceneQueue(every_n_updates=2, max_steps_per_scene=2),
                 Spy(), recorder]
    trainer(tmp_path, 2, callbacks).fit(module, datamodule(world))
    assert module.updates == 2 and not torch.equal(policy_vector(module), policy_before)
    assert len(groups) == 2 and all(g.branch_step is not None and g.record.steps == STEPS for g in groups)
    assert all(len(rows) and (rows % STEPS == 0).all() for rows in read)  # branch decisions only
    assert len(recorder.updates) == 2
    assert all(0.0 <= stats["train/branch_step_mean"] <= 1.0 for stats in recorder.updates)


def test_stream_renderers_need_a_world_model_that_adopts_them(world, tmp_path):
    class OwnFrames(EmbeddedWorldModel):  # stands for a world model that draws without SceneRenderers
        adopt_renderers = None

    module = grpo_module(world, world_model=OwnFrames(TINY_CAMERA, chunk_frames=CHUNK))
    dm = datamodule(world)
    dm.stream_renderers = True  # as DrivingDataModule(train_stream=True, stream_renderers=True) sets it
    with pytest.raises(ValueError, match="OwnFrames draws its frames without them: set it false"):
        trainer(tmp_path, 1).fit(module, dm)


def test_observed_history_must_be_the_planners_window(world, tmp_path):
    """A world model that draws only another window's frames is refused before any rollout."""
    wrong = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, observed_history=(2, 4))  # the data reads (3, 4)
    with pytest.raises(ValueError, match=r"observed_history=\(2, 4\), but the planner observes"):
        trainer(tmp_path, 1).fit(grpo_module(world, world_model=wrong), datamodule(world))


def test_hard_scene_queue_revises_scenes_of_the_training_stream(world, tmp_path):
    """With ``train_stream`` the training scenes are generated, not stored: the queue admits streamed scenes and a
    revision re-reads them by id (``DrivingDataModule.streamed_scene``); every scene is hard at
    ``min_progress_ratio`` 1.0 for this untrained planner, so the revision after update 2 has samples."""
    dm = DrivingDataModule(source="synthetic", root=str(tmp_path / "synthetic"), synthetic_scenes=8, task="closed_loop",
                           train_stream=True, batch_size=2, num_workers=0, image_height=TINY_CAMERA.height,
                           image_width=TINY_CAMERA.width, future_frames=N, rollout_frames=CHUNK * STEPS)
    queue = HardSceneQueue(every_n_updates=2, max_steps_per_scene=2, min_progress_ratio=1.0)
    recorder = Recorder()
    module = grpo_module(world, world_model=EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0))
    trainer(tmp_path, 2, [queue, recorder]).fit(module, dm)
    stored = {entry.scene_id for entry, _ in dm.train_dataset.windows}
    assert module.updates == 2 and queue.admitted >= 1 and queue.revisions == 1
    assert len(recorder.updates) == 2 and recorder.updates[1]["revision/samples"] > 0
    revised = list(dm._stream_scenes)  # the scenes the revision generated again from their ids
    assert revised and not set(revised) & stored


# -------------------------------------------------------------------------- training direction and NaN guard
def two_anchor_rule(tmp_path, speeds=(3.0, 9.0)):
    """A GRPOUpdate over a fresh 2-anchor planner (3 m/s: safe; 9 m/s: hits the car parked 12 m ahead from frame 8,
    test_tree_rollout's hand computation), first-decision groups of both anchors."""
    torch.manual_seed(0)
    planner = CameraPlanner(num_anchors=len(speeds), horizon=N, history_frames=3, channels=(4,), hidden_dim=8)
    planner.set_vocabulary(anchors(speeds))
    reference = copy.deepcopy(planner).eval().requires_grad_(False)
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    rule = GRPOUpdate(planner, reference, wm, ScorerConfig.nuscenes(), GroupConfig("first", 2, STEPS),
                      AdvantageConfig(), SelectionConfig(), RegularisationConfig(), torch.Generator().manual_seed(0),
                      history_frames=3, history_stride=4)
    batch = ClosedLoopBatch(scenes=[straight_scene("near_car", car_x=12.0)], start_frame=torch.tensor([8]),
                            scene_id=["near_car"])
    return planner, rule, batch


def test_seeded_updates_lower_the_crashing_anchor_and_raise_the_safe_one(tmp_path):
    """Reward -> returns -> advantages -> loss -> AdamW: a sign flip anywhere lowers the safe anchor instead."""
    planner, rule, batch = two_anchor_rule(tmp_path)
    optimizer = torch.optim.AdamW(planner.parameters(), lr=1e-2)

    def probabilities(result):  # pi_theta(. | s_0) at the start state of the scene
        obs = observation_rows(result.record.observations(), torch.tensor([0]))
        with torch.no_grad():
            return torch.softmax(planner(obs).logits, -1)[0]

    first = rule(batch)
    failed = first.record.is_failed[0]  # (2,) the member that took 9 m/s crashed, the 3 m/s one did not
    crash = int(first.record.index[0, failed.nonzero().flatten(), 0])
    assert failed.tolist().count(True) == 1 and planner.vocabulary[crash, -1, 0] > planner.vocabulary[1 - crash, -1, 0]
    assert (first.advantages.advantage[0, failed] < 0).all() and (first.advantages.advantage[0, ~failed] > 0).all()
    before = probabilities(first)
    result = first
    for _ in range(4):
        optimizer.zero_grad()
        result.terms["loss/total"].backward()
        optimizer.step()
        result = rule(batch)
    after = probabilities(result)
    assert after[crash] < 0.8 * before[crash] and after[1 - crash] > before[1 - crash]  # measured: 0.057 -> 0.030


def test_a_non_finite_logit_of_a_kept_rollout_is_an_error_before_any_step(tmp_path):
    planner, rule, batch = two_anchor_rule(tmp_path)
    group = rule.rollout(batch)
    with torch.no_grad():
        planner.classification_head.bias.fill_(float("nan"))  # pi_theta's logits turn NaN after the rollout
    advantage = torch.tensor([[1.0, -1.0]], dtype=torch.float64)
    with pytest.raises(FloatingPointError, match="RL loss is not finite"):
        rule.losses(group, advantage, torch.ones(1, 2, dtype=torch.bool))


# -------------------------------------------------------------------------------- resume equivalence
class UpdateProbe(Callback):
    """Per update: the logged losses and the update rule's returns, kept masks and windows."""

    KEYS = ("loss/total", "loss/cl_grpo", "loss/kl", "loss/entropy", "train/return_mean", "train/grad_norm")

    def __init__(self):
        self.losses, self.results = [], []

    def on_train_start(self, trainer, pl_module):
        rule, results = pl_module.rule, self.results
        call = rule.__call__

        class Recording(type(rule)):  # the same rule; every result is kept
            def __call__(self, *args, **kwargs):
                result = call(*args, **kwargs)
                results.append(result)
                return result

        rule.__class__ = Recording

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.losses.append([float(trainer.callback_metrics[k]) for k in self.KEYS])


@pytest.mark.parametrize("shuffle_scene_group", [16, 0], ids=["scene groups", "one shuffle"])
def test_four_updates_straight_equal_a_crash_at_update_three_and_a_resume(world, tmp_path, shuffle_scene_group):
    """The update after a resume is the update the uninterrupted run made: same windows, rollouts (the sampler,
    the world model's error draws, the AVFE's noise), losses, returns, kept masks, and the same final weights;
    with the windows shuffled in scene groups (the default) and as one uniform shuffle (``shuffle_scene_group:
    0``). The epoch's window order is drawn before the crash: a resume must continue that order."""

    def run(root, crash: bool, ckpt_path=None):
        probe = UpdateProbe()
        callbacks = [AVFEFilter(checkpoint=world["avfe"]), HardSceneQueue(every_n_updates=2, max_steps_per_scene=2),
                     probe, ModelCheckpoint(dirpath=root / "ckpt", save_last=True, every_n_train_steps=1)]
        module = grpo_module(world)
        pl.seed_everything(0, verbose=False)
        fit = trainer(root, 4, [*callbacks, Crash(after=3)] if crash else callbacks, plugins=[SafeCheckpointIO()])
        if crash:
            with pytest.raises(RuntimeError, match="killed"):
                fit.fit(module, datamodule(world, shuffle_scene_group=shuffle_scene_group))
        else:
            fit.fit(module, datamodule(world, shuffle_scene_group=shuffle_scene_group), ckpt_path=ckpt_path)
        return module, probe

    straight, whole = run(tmp_path / "straight", crash=False)
    _, before_crash = run(tmp_path / "crashed", crash=True)
    assert len(whole.losses) == 4 and len(before_crash.losses) == 3
    resumed, after = run(tmp_path / "resumed", crash=False, ckpt_path=str(tmp_path / "crashed" / "ckpt" / "last.ckpt"))
    assert len(after.losses) == 1 and resumed.updates == 4  # the resumed run made update 4 only
    assert before_crash.losses == whole.losses[:3]
    expected, got = whole.results[3], after.results[0]
    assert got.batch.scene_id == expected.batch.scene_id and torch.equal(got.batch.start_frame, expected.batch.start_frame)
    assert torch.equal(got.record.index, expected.record.index)  # the same sampled decisions ...
    assert torch.equal(got.record.is_faithful, expected.record.is_faithful)  # ... world-model error draws ...
    assert torch.equal(got.record.obs_frames, expected.record.obs_frames)  # ... and observed frames
    assert torch.equal(got.keep, expected.keep) and torch.equal(got.returns, expected.returns)
    assert after.losses[0] == whole.losses[3]
    assert torch.equal(policy_vector(resumed), policy_vector(straight))


# ------------------------------------------------------------------------------------ files of one update
#: the helpers every layer uses: typed batches, input checks, the section timer
SUPPORT_FILES = {"src/roxdrive/batches.py", "src/roxdrive/checks.py", "src/roxdrive/timing.py"}
#: the components an update drives, the same for every stage: planner, world model, renderer, scenes, geometry,
#: the AVFE network (when a rollout is eligible for the filter)
COMPONENT_FILES = {"src/roxdrive/planner.py", "src/roxdrive/world_model.py", "src/roxdrive/render.py",
                   "src/roxdrive/scenes/__init__.py", "src/roxdrive/geometry.py", "src/roxdrive/avfe.py",
                   "src/roxdrive/flow.py"}


@pytest.mark.parametrize("mode, scenes", [("sample", "all"), ("tree", "greedy_failures")])
def test_one_update_from_training_step_to_the_loss_runs_at_most_eight_algorithm_files(world, tmp_path, mode, scenes):
    """Issue 27's bound, measured (``tests/update_trace.py``: ``sys.setprofile`` from ``training_step`` until
    ``GRPOUpdate.losses`` returns) on an update with the AVFE filter and the hard-scene queue: every executed
    project file that is neither a helper nor a component is the GRPO method's (stage glue, update, group modes,
    reward, filter rule, math, the two callbacks), and those are at most 8 (docs/layout.md); all project files
    executed are 16 (sample; no session eligible for the AVFE) and 18 (tree with failure mining; the AVFE runs)."""
    trace = UpdateTrace()
    module = grpo_module(world, group=GroupConfig(mode=mode, size=2, steps=STEPS),
                         selection=SelectionConfig(scenes=scenes))
    callbacks = [AVFEFilter(checkpoint=world["avfe"]), HardSceneQueue(every_n_updates=1, max_steps_per_scene=2), trace]
    trainer(tmp_path, 1, callbacks).fit(module, datamodule(world))
    files = trace.files
    assert files is not None and SUPPORT_FILES <= files
    algorithm = files - SUPPORT_FILES - COMPONENT_FILES
    assert len(algorithm) <= 8, sorted(algorithm)
    assert algorithm == {"src/roxdrive/stages/grpo.py", "src/roxdrive/grpo_update.py", "src/roxdrive/rollout.py",
                         "src/roxdrive/scoring.py", "src/roxdrive/faithfulness.py", "src/roxdrive/grpo.py",
                         "callbacks/avfe_filter.py", "callbacks/hard_scene_queue.py"}
    assert len(files) == (16 if mode == "sample" else 18), sorted(files)
