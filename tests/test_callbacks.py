"""AVFEFilter eligibility and retention rules (a stand-in estimator replaces the AVFE), its one batched AVFE call
against one call per rollout length, and the HardSceneQueue's admission rule, revision cadence, revision samples
and state round trip."""

import pytest
import torch
from factories import RATE, arc_scene
from roxdrive.callbacks import AVFEFilter, HardScene, HardSceneQueue
from roxdrive.datamodules import DrivingDataModule, ImitationBatch

from roxdrive.avfe import AVFE, InverseDynamicsVelocityField
from roxdrive.faithfulness import avfe_eligible, faithfulness_score, judged_frames
from roxdrive.geometry import global_to_ego_xyyaw
from roxdrive.grpo import is_hard_scene, rank_entries, rollout_progress
from roxdrive.scenes import write_index, write_scene
from roxdrive.world_model import EmbeddedWorldModel

IDENTITY_TOKEN = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]


# ------------------------------------------------------------------------------------------- AVFE filter
def straight(speed: float, frames: int) -> torch.Tensor:
    """``[frames, 3]`` ego-frame poses driving straight at ``speed`` m/s."""
    x = speed * torch.arange(1, frames + 1, dtype=torch.float64) / RATE
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], -1)


def test_eligibility_needs_a_consumed_generated_frame_and_speed_above_threshold():
    commanded = torch.stack([straight(5.0, 4), straight(5.0, 4), straight(0.6, 4), straight(0.61, 4),
                             straight(5.0, 4)])
    commanded[4, 2:] = float("nan")  # ended after two frames: the NaN rows are ignored
    consumed = torch.tensor([True, False, True, True, True])
    executed = torch.tensor([4, 4, 4, 4, 2])
    assert avfe_eligible(consumed, commanded, executed, RATE, 0.6).tolist() == [True, False, False, True, True]
    slow_start = straight(5.0, 4)
    slow_start[0, 0] = 0.04  # the first step moves 0.04 m in 1/12 s = 0.48 m/s
    assert not avfe_eligible(torch.tensor([True]), slow_start[None], torch.tensor([4]), RATE, 0.6).item()


@pytest.fixture(scope="module")
def rollouts():
    """One scene, five rollouts of 6 frames: commanded poses, marker videos (pixel = session / 10), flags."""
    local = torch.stack([straight(5.0, 6), straight(5.0, 6), straight(5.0, 6), straight(0.3, 6), straight(5.0, 6)])
    local[4, 3:] = float("nan")  # session 4 stopped at a terminal event after three frames
    video = torch.arange(5, dtype=torch.float32).view(5, 1, 1, 1, 1).expand(5, 7, 3, 8, 16).clone() / 10
    return dict(video=video[None], commanded=local[None], frames_executed=torch.tensor([[6, 6, 6, 6, 3]]),
                consumed_generated=torch.tensor([[True, True, False, True, True]]),
                is_session_failed=torch.zeros(1, 5, dtype=torch.bool))


def marker_estimator(local, calls, offset_session=None):
    """Stand-in AVFE: reads the session id from the marker pixel and returns its commanded poses (session
    ``offset_session`` read 2 m off to the left)."""

    def estimate(clips, steps, generator):
        ids = torch.stack([(clip[0, 0, 0, 0] * 10).round().long() for clip in clips])
        calls.append((ids.tolist(), [len(clip) for clip in clips]))
        out = local[ids, : max(len(clip) for clip in clips) - 1].clone()
        out[ids == offset_session, :, 1] += 2.0
        return out.float()

    return estimate


def test_filter_keeps_ineligible_and_thresholds_eligible_rollouts(rollouts):
    calls = []
    estimator = marker_estimator(rollouts["commanded"][0], calls, offset_session=1)
    result = AVFEFilter.from_estimator(estimator, eta=0.75).faithful_mask(**rollouts)
    assert result.is_eligible.tolist() == [[True, True, False, False, True]]
    assert result.is_faithful.tolist() == [[True, False, True, True, True]]  # 2 (no WM frame) and 3 (slow) kept
    assert result.score[0, 0].item() == pytest.approx(0.0, abs=1e-6) and result.score[0, 1] > 0.75
    assert torch.isnan(result.score[0, 2]) and torch.isnan(result.score[0, 3])
    # one AVFE call for every eligible rollout: the full rollouts read 1 + 6 frames, the stopped one 1 + 3
    assert calls == [([0, 1, 4], [7, 7, 4])]


def test_failed_sessions_are_not_sent_to_the_avfe(rollouts):
    calls = []
    failed = dict(rollouts, is_session_failed=torch.tensor([[True, False, False, False, False]]))
    result = AVFEFilter.from_estimator(marker_estimator(rollouts["commanded"][0], calls)).faithful_mask(**failed)
    assert calls and all(0 not in ids for ids, _ in calls) and not result.is_eligible[0, 0]  # the AVFE ran, without 0


def test_batched_avfe_verdicts_equal_one_call_per_rollout_length():
    """The filter's one batched AVFE call (clips packed for the CNNs, tokens padded and masked in the Transformer)
    gives the scores and verdicts of the old path: one unpadded ``estimate_trajectory`` call per rollout length, shortest first, from
    the same seed; lengths repeat (grouped noise), one rollout is ineligible and one session failed."""
    torch.manual_seed(0)
    field = InverseDynamicsVelocityField(d_model=16, num_heads=2, num_layers=2, channels=[8, 8])
    avfe = AVFE(field).freeze()
    avfe.normalizer.set_statistics(torch.tensor([0.4] + IDENTITY_TOKEN[1:]), torch.full((9,), 0.05))
    B, G, T = 2, 4, 12
    video = torch.rand(B, G, 1 + T, 3, 16, 32, generator=torch.Generator().manual_seed(1))
    commanded = straight(5.0, T).expand(B, G, T, 3).clone()
    frames_executed = torch.tensor([[12, 5, 9, 12], [3, 9, 12, 7]])
    consumed = torch.ones(B, G, dtype=torch.bool)
    consumed[1, 2] = False  # ineligible: kept, not judged
    failed = torch.zeros(B, G, dtype=torch.bool)
    failed[0, 3] = True  # not sent to the AVFE
    eligible = consumed & ~failed
    # the old path, by hand: one call per length in increasing order, each on its rollouts' unpadded frames
    generator, reference = torch.Generator().manual_seed(0), torch.full((B, G), float("nan"), dtype=torch.float64)
    for t in torch.unique(frames_executed[eligible]).tolist():
        b, g = torch.nonzero(eligible & (frames_executed == t), as_tuple=True)
        estimated = avfe.estimate_trajectory(video[b, g, : t + 1], steps=4, generator=generator)  # (n, t, 3)
        reference[b, g] = faithfulness_score(estimated.double(), commanded[b, g, :t])
    scores = reference[eligible].sort().values
    eta = float(scores[3:5].mean())  # between the 4th and 5th of 6 scores: both verdicts, no tie at eta
    calls = []

    def counted(clips, **kwargs):
        calls.append([len(clip) - 1 for clip in clips])
        return avfe.estimate_trajectory(clips, **kwargs)

    result = AVFEFilter.from_estimator(counted, eta=eta, sampler_steps=4, seed=0).faithful_mask(
        video, commanded, frames_executed, consumed, failed)
    assert calls == [frames_executed[eligible].tolist()]  # every eligible rollout in one call
    assert result.is_eligible.equal(eligible)
    torch.testing.assert_close(result.score, reference, rtol=1e-4, atol=1e-6, equal_nan=True)
    assert result.is_faithful.equal(~eligible | (reference <= eta))
    assert 0 < int((result.is_faithful & eligible).sum()) < int(eligible.sum())  # both verdicts occur


def test_terminal_rollouts_are_judged_up_to_their_first_terminal_point():
    # rollout 0 safe (all 47 generated frames); rollout 1 terminal at step 2, point 5: frames 1..(2*12 + 5 + 1) = 30;
    # rollout 2 terminal at step 1, point 3 (its session stopped after 24 frames): 12 + 3 + 1 = 16
    frames_executed = torch.tensor([[47, 47, 24]])
    is_terminal = torch.zeros(1, 3, 4, dtype=torch.bool)
    is_terminal[0, 1, 2] = is_terminal[0, 2, 1] = True
    terminal_index = torch.full((1, 3, 4), -1)
    terminal_index[0, 1, 2], terminal_index[0, 2, 1] = 5, 3
    assert judged_frames(frames_executed, is_terminal, terminal_index, 12).tolist() == [[47, 30, 16]]


def test_filter_without_estimator_and_bad_knobs_fail_clearly(rollouts):
    with pytest.raises(RuntimeError, match="from_estimator"):
        AVFEFilter().faithful_mask(**rollouts)
    with pytest.raises(ValueError, match="eta"):
        AVFEFilter(eta=0.0)


# ---------------------------------------------------------------------------------------- hard scenes
def test_admission_rule_on_raw_outcomes():
    is_terminal = torch.tensor([[True, False, False], [False, False, False], [True, True, True], [False, False, True],
                                [False, False, False]])
    achieved = torch.tensor([[9.0, 1.0, 2.0], [0.2, 0.3, 0.49], [9.0, 9.0, 9.0], [8.0, 9.0, 9.0], [9.0, 9.0, 9.0]])
    expert = torch.tensor([[4.0] * 3, [1.0] * 3, [1.0] * 3, [1.0] * 3, [1.0] * 3])
    ran = torch.tensor([[True] * 3, [True] * 3, [True] * 3, [False, False, True], [False] * 3])
    # scene 0: rollout 2 is safe with half the expert's progress; scene 1: all too slow (< 0.5 of the log's);
    # scene 2: all crash; scene 3: its successes are failed sessions, the one that ran crashed; scene 4: nothing ran
    assert is_hard_scene(is_terminal, achieved, expert, ran, 0.5).tolist() == [False, True, True, True, False]
    with pytest.raises(ValueError, match="shape"):
        is_hard_scene(is_terminal, achieved[:, :2], expert, ran)


def test_rollout_progress_against_hand_numbers():
    """Log: +x at 6 m/s (0.5 m per frame). Chunks of 12 frames from frame 8 and 20 (the log moves 6 m: expert
    q_prog = 6 / 10 each). Rollout 0 follows the log; rollout 1 stops dead; rollout 2 moves 3 m sideways and
    1 m forward in its first step, then is invalid."""
    scene = arc_scene("s", "train", yaw_rate=1e-9)
    log = torch.as_tensor(scene.ego_xyyaw())
    start_frame = torch.tensor([[[8, 20]] * 3])  # (1, 3, 2)
    start = torch.stack([log[[8, 20]], log[[8, 8]], log[[8, 8]]])[None]  # (1, 3, 2, 3)
    executed = torch.stack([torch.stack([log[9:21], log[21:33]]), start[0, 1, :, None].expand(2, 12, 3),
                            start[0, 2, :, None].expand(2, 12, 3).clone()])[None]  # (1, 3, 2, 12, 3)
    executed[0, 2, 0, -1, :2] += torch.tensor([1.0, 3.0], dtype=torch.float64)
    valid = torch.tensor([[[True, True], [True, True], [True, False]]])
    achieved, expert = rollout_progress([scene], executed, start, start_frame, valid, e_max=10.0)
    assert achieved[0].tolist() == pytest.approx([1.2, 0.0, 0.1], abs=1e-6)
    assert expert[0].tolist() == pytest.approx([1.2, 1.2, 0.6], abs=1e-6)


def test_queue_is_fifo_without_duplicates_and_revises_every_n_updates():
    queue = HardSceneQueue(size=2, every_n_updates=4)
    assert queue.admit(["a", "b"], torch.tensor([8, 8]), torch.tensor([True, False])) == 1
    assert queue.admit(["a", "c"], torch.tensor([8, 8]), torch.tensor([True, True])) == 1  # "a" already queued
    assert queue.admit(["a"], torch.tensor([20]), torch.tensor([True])) == 1  # another start frame: another entry
    assert list(queue.queue) == [HardScene("c", 8), HardScene("a", 20)]  # the oldest was evicted
    assert [u for u in range(13) if queue.is_due(u)] == [4, 8, 12]


def test_revision_frames_respect_history_future_and_step_cap():
    queue = HardSceneQueue(max_steps_per_scene=10)
    frames = queue.revision_frames(start_frame=8, num_frames=80, decision_frames=6, before=8, future_frames=24)
    assert frames == [8, 14, 20, 26, 32, 38, 44, 50]  # 56 + 24 > 79: no full expert future
    assert HardSceneQueue(max_steps_per_scene=3).revision_frames(8, 80, 6, 8, 24) == [8, 14, 20]


def test_pop_batch_rereads_logged_states_and_state_round_trip(tmp_path):
    for i in range(2):
        write_scene(arc_scene(f"s{i}", "train"), tmp_path / f"s{i}.npz")
    write_scene(arc_scene("v0", "val"), tmp_path / "v0.npz")
    write_index(tmp_path)
    dm = DrivingDataModule(source="scenes", root=str(tmp_path), task="closed_loop", num_workers=0, image_height=16,
                           image_width=32, future_frames=24, rollout_frames=24)
    queue = HardSceneQueue(size=4, max_steps_per_scene=2)
    queue.admit(["s1", "s0"], torch.tensor([8, 14]), torch.tensor([True, True]))

    restored = HardSceneQueue(size=4, max_steps_per_scene=2)
    state = queue.state_dict()
    assert state["queues"] == [[["s1", 8], ["s0", 14]]]  # one queue per rank (a single process here)
    restored.load_state_dict(state)
    assert list(restored.queue) == list(queue.queue) and restored.admitted == 2

    batch = restored.pop_batch(dm, decision_frames=12)
    assert isinstance(batch, ImitationBatch) and len(restored) == 0 and restored.revisions == 1
    assert batch.scene_id == ["s1", "s1", "s0", "s0"] and batch.frame.tolist() == [8, 20, 14, 26]
    assert batch.frames.shape == (4, 3, 1, 3, 16, 32) and batch.future.shape == (4, 24, 3)
    torch.testing.assert_close(batch.speed, torch.full((4,), 6.0), atol=0.01, rtol=0)  # the logged ego state
    assert restored.pop_batch(dm, decision_frames=12) is None

    queue.load_state_dict({"queues": [[["nope", 8]]], "admitted": 1, "revisions": 0})
    with pytest.raises(ValueError, match="not in the training split"):
        queue.pop_batch(dm, decision_frames=12)


def test_a_streamed_hard_scene_is_revised_from_its_id_and_survives_a_resume(tmp_path):
    """The training stream's scenes are not stored: the queue keeps the id, the DataModule generates the scene
    again (deterministic in seed and index), and the revision sample is the logged state rendered from it."""
    from roxdrive.render import SceneRenderer
    from roxdrive.scenes.synthetic import generate_scene, scene_id, scene_split

    kw = dict(task="closed_loop", batch_size=2, num_workers=0, train_stream=True, synthetic_scenes=8,
              synthetic_duration_s=20.0, root=str(tmp_path / "synthetic"), image_height=16, image_width=32)
    dm = DrivingDataModule(**kw)
    batch = next(iter(dm.train_dataloader()))
    sid, start = batch.scene_id[0], int(batch.start_frame[0])
    assert sid not in {entry.scene_id for entry, _ in dm.train_dataset.windows}  # a streamed scene
    queue = HardSceneQueue(size=4, max_steps_per_scene=2)
    queue.admit([sid], torch.tensor([start]), torch.tensor([True]))
    resumed = HardSceneQueue(size=4, max_steps_per_scene=2)
    resumed.load_state_dict(queue.state_dict())
    revision = resumed.pop_batch(DrivingDataModule(**kw), decision_frames=12)  # a fresh DataModule, as on resume
    assert revision.scene_id == [sid, sid] and revision.frame.tolist() == [start, start + 12]
    scene = generate_scene(0, int(sid.split("-")[2]), "train", 20.0)
    xyyaw = torch.as_tensor(scene.ego_xyyaw())
    hist = torch.tensor([start - 8, start - 4, start])
    expected = SceneRenderer(scene, dm.camera_config()).front(xyyaw[hist], hist)
    torch.testing.assert_close(revision.frames[0, :, 0], expected)
    future = global_to_ego_xyyaw(xyyaw[start + 1:start + 1 + dm.future_frames], xyyaw[start]).float()
    torch.testing.assert_close(revision.future[0], future)
    assert DrivingDataModule(**kw).stored_scene_frames(sid) == scene.num_frames
    val_index = next(i for i in range(8, 100) if scene_split(0, i) == "val")  # the stream draws no val scene
    for other in (scene_id(0, val_index), scene_id(5, int(sid.split("-")[2])), "not-a-scene"):
        assert DrivingDataModule(**kw).stored_scene_frames(other) is None
    assert DrivingDataModule(**{**kw, "train_stream": False}).stored_scene_frames(sid) is None


def test_queues_of_a_ddp_run_are_dealt_to_the_ranks_of_the_resumed_run():
    saved = [[["a", 8], ["b", 8]], [["c", 8]]]  # written by 2 ranks
    assert [rank_entries(saved, r, 2) for r in range(2)] == saved  # same world size: each rank its own queue
    assert rank_entries(saved, 0, 1) == [["a", 8], ["b", 8], ["c", 8]]
    assert [rank_entries(saved, r, 3) for r in range(3)] == [[["a", 8]], [["b", 8]], [["c", 8]]]


def test_callbacks_attach_to_the_grpo_module_and_refuse_other_modules():
    """The callbacks fill the GRPO module's ``avfe_filter`` / ``hard_queue`` in setup and clear them in teardown; a
    module without those attributes (another stage) is a clear error."""
    import lightning.pytorch as pl

    class Host(pl.LightningModule):
        def __init__(self):
            super().__init__()
            self.avfe_filter, self.hard_queue = None, None

    host, trainer = Host(), pl.Trainer(logger=False, accelerator="cpu")
    avfe_filter, queue = AVFEFilter.from_estimator(lambda clip, **_: clip), HardSceneQueue()
    avfe_filter.setup(trainer, host, "fit")
    queue.setup(trainer, host, "fit")
    assert host.avfe_filter is avfe_filter and host.hard_queue is queue
    avfe_filter.teardown(trainer, host, "fit")
    queue.teardown(trainer, host, "fit")
    assert host.avfe_filter is None and host.hard_queue is None
    with pytest.raises(ValueError, match="callback of the GRPO stage"):
        avfe_filter.setup(trainer, pl.LightningModule(), "fit")
    with pytest.raises(ValueError, match="callback of the GRPO stage"):
        queue.setup(trainer, pl.LightningModule(), "fit")
    host.world_model = EmbeddedWorldModel(observed_history=(3, 4))  # draws the planner's frames only, no video
    with pytest.raises(ValueError, match="observed_history"):
        avfe_filter.setup(trainer, host, "fit")
