"""Groups at policy-induced states (``rollout.induced_state_rollout``, the ``induced`` group mode), on hand-placed
scenes whose greedy failure step is worked out by hand."""

import pytest
import torch
from closed_loop_scenes import TINY_CAMERA, straight_scene
from torch import nn

from roxdrive.planner import PlannerOutput
from roxdrive.rollout import GROUP_MODES, InducedStateGroups, induced_state_rollout, select_scenes
from roxdrive.scoring import ScorerConfig
from roxdrive.world_model import EmbeddedWorldModel

CHUNK, STEPS, START = 6, 4, 8  # frames per step, decision steps, the window's start frame (ego at x = 4 m)
SPEEDS = (0.0, 6.0, 9.0)  # m/s of the K = 3 straight candidates


class FastPlanner(nn.Module):
    """K = 3 straight candidates at 0, 6 and 9 m/s with fixed logits: the greedy choice is 9 m/s."""

    def __init__(self):
        super().__init__()
        self.bias = nn.Parameter(torch.tensor([0.0, 0.5, 1.0]))

    def forward(self, obs):
        t = torch.arange(1, 13, dtype=torch.float32) / 12.0
        traj = torch.zeros(len(obs.speed), len(SPEEDS), 12, 3)
        traj[..., 0] = torch.tensor(SPEEDS)[:, None] * t
        return PlannerOutput(traj, self.bias.expand(len(obs.speed), -1).clone())


def run(scenes, branch_steps=(1,), failure_lead=0, unfaithful_prob=0.0, seed=0):
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0, unfaithful_prob=unfaithful_prob)
    return induced_state_rollout(FastPlanner(), wm, scenes, torch.full((len(scenes),), START), 3, STEPS,
                                 ScorerConfig.nuscenes(), 1.0, torch.Generator().manual_seed(seed), 3, 4,
                                 branch_steps, failure_lead)


def test_the_group_branches_at_the_greedy_failure_or_at_the_drawn_step():
    """At 9 m/s the ego (front at x + 2.25) reaches a car parked at x = 20 (rear at 17.75) once x >= 15.5 m:
    4 + 0.75 n >= 15.5 at frame n = 16, inside step 2 (frames 13-18). So the car window branches at k = 2, the free
    window at the drawn k = 1; the branch pose is the greedy prefix's, x = 4 + 4.5 k, shared by the siblings."""
    record, is_absent, state_of, branch = run([straight_scene("car", car_x=20.0), straight_scene("free")])
    assert branch.tolist() == [2, 1] and not is_absent.any()
    for b, k in enumerate((2, 1)):
        x = record.start_xyyaw[b, :, 0, 0]
        torch.testing.assert_close(x, torch.full((3,), 4.0 + 4.5 * k, dtype=torch.float64))
        assert (record.start_frame[b, :, 0] == START + k * CHUNK).all()
        assert sorted(record.index[b, :, 0].tolist()) == [0, 1, 2]  # G = K distinct decisions at that state
    later = record.is_valid[..., 1:]  # every later decision is greedy
    assert (record.index[..., 1:][later] == 2).all()
    crashed = int(torch.nonzero(record.index[0, :, 0] == 2).flatten())  # 9 m/s again at x = 13: hits the car
    stopped = int(torch.nonzero(record.index[0, :, 0] == 0).flatten())
    assert record.is_terminal[0, crashed, 0] and not record.is_valid[0, crashed, 1:].any()
    assert not record.is_terminal[0, stopped, 0] and record.is_valid[0, stopped, 1]  # stopped, then greedy again
    assert (state_of[:, :, 0] == state_of[:, :1, 0]).all() and len(state_of.unique()) == 2 * (1 + 3 * (STEPS - 1))


def test_failure_lead_moves_the_branch_earlier_and_a_short_scene_clamps_it():
    _, _, _, branch = run([straight_scene("car", car_x=20.0)], failure_lead=1)
    assert branch.tolist() == [1]
    short = straight_scene("short", T=START + STEPS * CHUNK + 1, car_x=20.0)  # room for exactly L steps
    _, _, _, branch = run([short])
    assert branch.tolist() == [0]


def test_the_branch_observation_is_generated_and_the_video_starts_at_the_branch_frame():
    record, _, _, branch = run([straight_scene("free")], branch_steps=(2,))
    assert branch.tolist() == [2] and record.consumed_generated.all()
    obs = record.obs_frames[0, :, 0]  # (G, T_h, C, 3, H, W) the siblings' observation at the branch
    assert torch.equal(obs[0], obs[1]) and torch.equal(obs[0], obs[2])
    assert record.video.shape[:3] == (1, 3, 1 + STEPS * CHUNK) == record.video_valid.shape
    torch.testing.assert_close(record.video[0, :, 0], obs[:, -1, 0])  # frame 0 of the video = the branch frame
    commanded = record.commanded_from_start()  # in the branch pose's frame: the stopped sibling stays at 0
    stopped = int(torch.nonzero(record.index[0, :, 0] == 0).flatten())
    torch.testing.assert_close(commanded[0, stopped, :CHUNK, 0], torch.zeros(CHUNK, dtype=torch.float64))


def test_the_logged_start_branch_equals_a_first_decision_group():
    """k = 0 is the first-decision group at the logged start: same decisions, poses and rewards."""
    from roxdrive.rollout import first_decision_rollout

    scene = straight_scene("free")
    induced, _, _, branch = run([scene], branch_steps=(0,))
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    first, _, _ = first_decision_rollout(FastPlanner(), wm, [scene], torch.tensor([START]), 3, STEPS,
                                         ScorerConfig.nuscenes(), 1.0, torch.Generator().manual_seed(0), 3, 4)
    assert branch.tolist() == [0]
    assert sorted(induced.index[0, :, 0].tolist()) == sorted(first.index[0, :, 0].tolist())
    order_i, order_f = induced.index[0, :, 0].argsort(), first.index[0, :, 0].argsort()
    torch.testing.assert_close(induced.executed[0, order_i], first.executed[0, order_f], equal_nan=True)
    torch.testing.assert_close(induced.reward[0, order_i], first.reward[0, order_f], equal_nan=True)


def test_siblings_share_the_prefix_error_draw():
    record, _, _, _ = run([straight_scene("a"), straight_scene("b")], unfaithful_prob=0.5, seed=3)
    assert (record.is_faithful == record.is_faithful[:, :1]).all()
    assert (record.error_kind == record.error_kind[:, :1]).all()


def test_select_scenes_renumbers_and_keeps_each_sessions_state():
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0, unfaithful_prob=0.5)
    scenes = [straight_scene(f"s{i}") for i in range(3)]
    sessions = wm.reset(scenes, torch.tensor([8, 10, 12]), 2)
    picked = select_scenes(sessions, [2, 0])
    assert [s.scene_id for s in picked.scenes] == ["s2", "s0"] and picked.group_size == 2
    assert picked.scene_index.tolist() == [0, 0, 1, 1] and picked.start_frame.tolist() == [12, 12, 8, 8]
    assert torch.equal(picked.state["error_kind"], sessions.state["error_kind"][[4, 5, 0, 1]])
    assert torch.equal(picked.history, sessions.history[[4, 5, 0, 1]])


def test_the_induced_mode_trains_only_the_branch_decision_and_checks_its_knobs():
    mode = GROUP_MODES["induced"].from_knobs(3, branch_steps=(1,), failure_lead=0)
    assert isinstance(mode, InducedStateGroups) and mode.problems(2) and not mode.problems(3)
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    group = mode(FastPlanner(), wm, [straight_scene("free")], torch.tensor([START]), STEPS,
                 ScorerConfig.nuscenes(), 1.0, torch.Generator().manual_seed(0), 3, 4)
    assert group.branch_step.tolist() == [1]
    assert group.is_step_trained[..., 0].all() and not group.is_step_trained[..., 1:].any()
    with pytest.raises(ValueError, match="branch_steps"):
        run([straight_scene("free")], branch_steps=(STEPS,))
