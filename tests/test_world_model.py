"""World-model protocol, sessions and the embedded log-replay world model."""

import logging
import math
from pathlib import Path

import pytest
import torch
from closed_loop_scenes import SPEED, TINY_CAMERA, straight_scene
from roxdrive.datamodules.driving import ego_speed_accel

from roxdrive.geometry import ego_to_global_xyyaw, global_to_ego_xyyaw
from roxdrive.render import SceneRenderer
from roxdrive.world_model import (
    ERROR_KINDS,
    FAITHFUL,
    HISTORY_DRAWN,
    EmbeddedWorldModel,
    WorldModel,
    compose_se2_steps,
    distort_trajectory,
    log_speed_accel,
    observation,
    observed_chunk_frames,
    observed_context_frames,
    observes_generated,
    resample_poses,
)

CHUNK = 6


def curve_action(S: int, n: int = 8, yaw_rate: float = 0.2) -> torch.Tensor:
    """Ego-frame arc at SPEED m/s and ``yaw_rate`` rad/s, points at (i + 1) / 12 s: ``[S, n, 3]``."""
    t = torch.arange(1, n + 1, dtype=torch.float64) / 12.0
    yaw = yaw_rate * t
    r = SPEED / yaw_rate
    traj = torch.stack([r * torch.sin(yaw), r * (1 - torch.cos(yaw)), yaw], -1)
    return traj.expand(S, n, 3).clone()


def straight_action(S: int, n: int = 8, step: float = 0.5) -> torch.Tensor:
    traj = torch.zeros(S, n, 3, dtype=torch.float64)
    traj[..., 0] = step * torch.arange(1, n + 1)
    return traj


@pytest.fixture(scope="module")
def scene():
    return straight_scene("straight", car_x=25.0)


def model(**kw) -> EmbeddedWorldModel:
    return EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, **kw)


def test_protocol_and_grouping(scene):
    other = straight_scene("other")
    wm = model()
    assert isinstance(wm, WorldModel)
    s = wm.reset([scene, other], torch.tensor([10, 20]), group_size=3)
    assert s.scene_index.tolist() == [0, 0, 0, 1, 1, 1]
    assert s.frame.tolist() == [10, 10, 10, 20, 20, 20]
    # the start pose is the logged one: x = SPEED * t / 12 Hz, and the logged speed is SPEED (straight, constant)
    assert torch.allclose(s.ego_xyyaw[:, 0], torch.tensor([5.0, 5.0, 5.0, 10.0, 10.0, 10.0], dtype=torch.float64))
    assert torch.allclose(s.speed, torch.full((6,), SPEED)) and torch.allclose(s.acceleration, torch.zeros(6))
    for g in range(3):  # G sessions of a scene share the initial state
        assert torch.equal(s.history[g], s.history[0]) and torch.equal(s.history[3 + g], s.history[3])
    assert not torch.equal(s.history[0], s.history[3])
    # the history holds the rendered log frames 2..10 (context 9), oldest first
    renderer = SceneRenderer(scene, TINY_CAMERA)
    frames = torch.arange(2, 11)
    logged = renderer.front(torch.as_tensor(scene.ego_xyyaw()[2:11]), frames)
    assert torch.equal(s.history[0, :, 0], logged)
    obs = observation(s, history_frames=3, history_stride=4)
    assert obs.frames.shape == (6, 3, 1, 3, 16, 32)
    assert torch.equal(obs.frames[0, :, 0], logged[[0, 4, 8]])  # frames 2, 6, 10
    assert obs.command.tolist() == [1] * 6 and obs.scene_id == ["straight"] * 3 + ["other"] * 3
    assert not observes_generated(s).any()


def test_faithful_sessions_pixel_identical_to_direct_rendering(scene):
    wm = model()
    s = wm.reset([scene], torch.tensor([10]), group_size=2)
    renderer = SceneRenderer(scene, TINY_CAMERA)
    actions = torch.cat([curve_action(1), curve_action(1, yaw_rate=-0.3)])
    pose, frame = s.ego_xyyaw.clone(), 10
    for _ in range(2):
        result = wm.step(s, actions)
        commanded = ego_to_global_xyyaw(actions[:, :CHUNK], pose)  # (2, chunk, 3)
        frames = torch.arange(frame + 1, frame + 1 + CHUNK)
        for g in range(2):
            assert torch.equal(result.frames[g, :, 0], renderer.front(commanded[g], frames))
        assert torch.equal(result.executed, commanded)
        s, pose, frame = result.sessions, commanded[:, -1], frame + CHUNK
        assert torch.equal(s.ego_xyyaw, pose) and s.frame.tolist() == [frame, frame]
    assert s.front_video.shape == (2, 1 + 2 * CHUNK, 3, 16, 32) and s.executed.shape == (2, 2 * CHUNK, 3)
    assert observes_generated(s).all() and s.history_is_generated[:, -2 * CHUNK:].all()
    # the speed follows the executed arc: |step| * 12 Hz for a chord of an arc at SPEED m/s
    assert torch.allclose(s.speed, torch.full((2,), SPEED), atol=1e-2)


def test_speed_scale_half_renders_half_the_displacement(scene):
    wm = model(unfaithful_prob=1.0, error_kinds=("speed_scale",), speed_scale_range=(0.5, 0.5))
    s = wm.reset([scene], torch.tensor([10]), group_size=1)
    assert s.state["error_kind"].tolist() == [0] and not s.state["is_faithful"].any()
    result = wm.step(s, straight_action(1))  # commanded: x = 5 + 0.5 (i + 1)
    # shown by hand: x = 5 + 0.25 (i + 1), y = 0, yaw = 0
    shown = torch.zeros(CHUNK, 3, dtype=torch.float64)
    shown[:, 0] = 5.0 + 0.25 * torch.arange(1, CHUNK + 1)
    frames = torch.arange(11, 11 + CHUNK)
    renderer = SceneRenderer(scene, TINY_CAMERA)
    assert torch.allclose(result.frames[0, :, 0], renderer.front(shown, frames), atol=1e-4)
    assert not torch.allclose(result.frames[0, :, 0], renderer.front(result.executed[0], frames), atol=1e-2)
    # the scored context follows the command: only the pictures lie
    assert torch.allclose(result.sessions.ego_xyyaw[0], torch.tensor([8.0, 0.0, 0.0], dtype=torch.float64))
    # the next chunk keeps accumulating from the start: x = 5 + 0.25 (6 + i + 1)
    second = wm.shown_poses(result.sessions, 0, ego_to_global_xyyaw(straight_action(1)[0, :CHUNK],
                                                                   result.sessions.ego_xyyaw[0]))
    assert torch.allclose(second[:, 0], 5.0 + 0.25 * torch.arange(CHUNK + 1, 2 * CHUNK + 1).double())


def test_distortions_by_hand():
    c = torch.zeros(9, 3, dtype=torch.float64)  # start + 8 frames straight at 0.5 m per frame
    c[:, 0] = 0.5 * torch.arange(9)
    rate = 12.0
    drift = distort_trajectory(c, "heading_drift", math.radians(12.0), rate)  # 1 deg per frame
    assert torch.allclose(drift[:, 2], torch.deg2rad(torch.arange(1, 9).double()))
    # the first step is taken along the start heading, then each one turned by a further degree
    assert torch.allclose(drift[0, :2], torch.tensor([0.5, 0.0], dtype=torch.float64))
    expect_x = sum(0.5 * math.cos(math.radians(k)) for k in range(8))
    assert drift[-1, 0].item() == pytest.approx(expect_x, abs=1e-12)
    lateral = distort_trajectory(c, "lateral_drift", 1.2, rate)  # 0.1 m sideways per frame, heading kept
    assert torch.allclose(lateral[:, 1], 0.1 * torch.arange(1, 9).double()) and torch.allclose(lateral[:, 0], c[1:, 0])
    lag = distort_trajectory(c, "lag", 3, rate)
    assert lag[:, 0].tolist() == [0.0, 0.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5]
    freeze = distort_trajectory(c, "freeze", 2, rate)
    assert freeze[:, 0].tolist() == [0.5, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="kind"):
        distort_trajectory(c, "teleport", 1.0, rate)


def test_error_draws_seeded_and_at_the_configured_rate(scene):
    draws = [model(unfaithful_prob=0.3, seed=7).reset([scene], torch.tensor([10]), 400).state for _ in range(2)]
    assert torch.equal(draws[0]["error_kind"], draws[1]["error_kind"])
    unfaithful = (draws[0]["error_kind"] != FAITHFUL).float().mean().item()
    assert abs(unfaithful - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 400)
    kinds = draws[0]["error_kind"][draws[0]["error_kind"] != FAITHFUL]
    assert set(kinds.tolist()) == set(range(5))
    mags = draws[0]["error_magnitude"]
    lag = mags[draws[0]["error_kind"] == 3]
    assert ((lag >= 6) & (lag <= 12) & (lag == lag.round())).all()
    speed = mags[draws[0]["error_kind"] == 1]
    assert ((speed >= 0.4) & (speed <= 0.7)).all()
    other = model(unfaithful_prob=0.3, seed=8).reset([scene], torch.tensor([10]), 400).state
    assert not torch.equal(other["error_kind"], draws[0]["error_kind"])


class FlakyWorldModel(EmbeddedWorldModel):
    """Session 1 raises, session 2 returns NaN frames, session 4 one frame too few; the rest is the embedded
    model."""

    def generate(self, sessions, index, commanded, frames):
        if 1 in index.tolist():
            raise RuntimeError("simulated CUDA error")
        out = super().generate(sessions, index, commanded, frames)
        out[index == 2] = math.nan
        return out[:, :-1] if 4 in index.tolist() else out


def test_failing_session_is_isolated(scene, caplog):
    flaky = FlakyWorldModel(TINY_CAMERA, chunk_frames=CHUNK)
    s = flaky.reset([scene], torch.tensor([10]), group_size=5)
    actions = straight_action(5)
    with caplog.at_level(logging.WARNING, logger="roxdrive.world_model"):
        result = flaky.step(s, actions)
    assert result.is_valid.tolist() == [True, False, False, True, False]
    assert result.sessions.is_session_failed.tolist() == [False, True, True, False, True]
    assert "simulated CUDA error" in result.sessions.failure_reason[1]
    assert "NaN" in result.sessions.failure_reason[2]
    assert "shape" in result.sessions.failure_reason[4] and f"{CHUNK - 1}" in result.sessions.failure_reason[4]
    assert "straight" in caplog.text and "simulated CUDA error" in caplog.text
    # the healthy sessions are exactly what the plain model renders; the failed ones do not advance
    plain = model().step(model().reset([scene], torch.tensor([10]), 5), actions)
    assert torch.equal(result.frames[[0, 3]], plain.frames[[0, 3]])
    assert (result.frames[[1, 2, 4]] == 0).all()
    assert result.sessions.frame.tolist() == [16, 10, 10, 16, 10]
    assert torch.isnan(result.executed[[1, 2, 4]]).all()
    again = flaky.step(result.sessions, actions)  # failed sessions stay failed; the others go on
    assert again.is_valid.tolist() == [True, False, False, True, False]
    assert again.sessions.frame.tolist() == [22, 10, 10, 22, 10]


def test_bad_inputs_are_clear_errors(scene):
    wm = model()
    s = wm.reset([scene], torch.tensor([10]), 1)
    with pytest.raises(ValueError, match="chunk_frames"):
        wm.step(s, straight_action(1, n=CHUNK - 1))
    with pytest.raises(ValueError, match="start_frames"):
        wm.reset([scene], torch.tensor([10, 11]), 1)
    with pytest.raises(ValueError, match="unfaithful_prob"):
        model(unfaithful_prob=1.5)
    with pytest.raises(ValueError, match="context"):
        observation(s, history_frames=4, history_stride=4)


def test_resample_poses_composes_absolute_poses():
    t12 = torch.arange(13, dtype=torch.float64) / 12.0
    t10 = torch.arange(11, dtype=torch.float64) / 10.0
    line = torch.stack([6.0 * t12, torch.zeros_like(t12), torch.zeros_like(t12)], -1)
    out = resample_poses(line, t12, t10)
    assert torch.allclose(out[:, 0], 6.0 * t10)  # a straight line at 6 m/s stays at 6 m/s
    yaw = torch.tensor([[0.0, 0.0, 3.1], [1.0, 0.0, -3.1]], dtype=torch.float64)
    mid = resample_poses(yaw, torch.tensor([0.0, 1.0]), torch.tensor([0.5]))
    assert mid[0, 0].item() == pytest.approx(0.5) and abs(mid[0, 2].item()) == pytest.approx(math.pi)
    with pytest.raises(ValueError, match="increasing"):
        resample_poses(yaw, torch.tensor([1.0, 0.0]), torch.tensor([0.5]))


def doc_adapter() -> type:
    """The ``NativeRateAdapter`` of docs/world_model.md's worked example, executed from the document."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "world_model.md").read_text()
    block = text.split("## Worked example")[1].split("```python\n")[1].split("```")[0]
    namespace: dict = {}
    exec(compile(block, "docs/world_model.md", "exec"), namespace)
    return namespace["NativeRateAdapter"]


class FakeNativeModel:
    """A stand-in external model: native frame k (1-based) is filled with the value k; records its actions."""

    def log_frames(self, scene, frames):
        return torch.zeros(len(frames), 1, 3, 4, 4)

    def generate(self, history, actions):
        self.actions = actions
        s, m = actions.shape[:2]
        return torch.arange(1.0, m + 1).view(1, m, 1, 1, 1, 1).expand(s, m, 1, 3, 4, 4).clone()


def test_documented_adapter_resamples_absolute_poses(scene):
    fake = FakeNativeModel()
    wm = doc_adapter()(fake, native_rate=5.0, chunk_frames=12)
    s = wm.reset([scene], torch.tensor([10]), group_size=2)
    curve = curve_action(1, n=12)
    result = wm.step(s, torch.cat([straight_action(1, n=12), curve]))
    # 6 m/s straight: 1.2 m per 5 Hz step, no turn
    expect = torch.tensor([[1.2, 0.0, 0.0]] * 5, dtype=torch.float64)
    assert torch.allclose(fake.actions[0], expect, atol=1e-12)
    # the arc's native actions compose back onto the commanded arc at t = 0.2 k s (chords of 0.5 m segments of
    # a 30 m radius arc: within 1.1 mm), exactly at t = 1 s where a native and a data frame coincide
    composed = compose_se2_steps(torch.zeros(3, dtype=torch.float64), fake.actions[1])
    t = 0.2 * torch.arange(1, 6, dtype=torch.float64)
    r = SPEED / 0.2
    arc = torch.stack([r * torch.sin(0.2 * t), r * (1 - torch.cos(0.2 * t)), 0.2 * t], -1)
    assert torch.allclose(composed, arc, atol=1.1e-3) and torch.allclose(composed[-1], curve[0, -1], atol=1e-9)
    # 12 Hz frame i (i / 12 s) shows the nearest native frame round(5 i / 12); 0 is the current frame
    assert result.frames[0, :, 0, 0, 0, 0].tolist() == [0, 1, 1, 2, 2, 2, 3, 3, 4, 4, 5, 5]
    assert result.is_valid.all() and s.history.shape[-2:] == (4, 4)


def test_batched_distortions_equal_one_trajectory_at_a_time():
    gen = torch.Generator().manual_seed(3)
    c = torch.cumsum(torch.rand(5, 10, 3, generator=gen, dtype=torch.float64) * 0.4, dim=1)  # (5, N + 1, 3)
    magnitude = torch.tensor([0.0, 0.3, 1.7, 4.0, 9.0], dtype=torch.float64)
    for kind in ERROR_KINDS:
        batch = distort_trajectory(c, kind, magnitude, 12.0)
        for i in range(5):
            assert torch.allclose(batch[i], distort_trajectory(c[i], kind, float(magnitude[i]), 12.0), atol=1e-12)


def test_log_speed_accel_equals_the_datamodule_formula():
    gen = torch.Generator().manual_seed(4)
    recent = torch.cumsum(torch.rand(7, 3, 3, generator=gen, dtype=torch.float64), dim=1)  # (S, 3, 3)
    v, a = log_speed_accel(recent, 12.0)
    for s in range(7):
        assert (v[s].item(), a[s].item()) == pytest.approx(ego_speed_accel(recent[s].numpy(), 2, 12.0), abs=1e-9)


def shown_one_at_a_time(wm: EmbeddedWorldModel, sessions, s: int, commanded: torch.Tensor) -> torch.Tensor:
    """Session s's shown poses by the per-session rule (independent of ``shown_poses_of``'s batching)."""
    kind = int(sessions.state["error_kind"][s])
    if kind == FAITHFUL:
        return commanded
    start = sessions.start_xyyaw[s]
    local = global_to_ego_xyyaw(torch.cat([start[None], sessions.executed[s], commanded]), start)
    shown = distort_trajectory(local, wm.error_kinds[kind], float(sessions.state["error_magnitude"][s]), 12.0)
    return ego_to_global_xyyaw(shown[-len(commanded):], start)


def test_one_step_renders_every_scene_and_session_like_its_own_renderer(scene):
    """Two scenes, faithful and unfaithful sessions of every kind, two steps: each session's frames are its
    scene's renderer at its shown poses, all drawn in one ``front_views`` call per step."""
    other = straight_scene("other", car_x=12.0)
    wm = model(unfaithful_prob=0.7, seed=11)
    s = wm.reset([scene, other], torch.tensor([10, 14]), group_size=6)
    assert {int(k) for k in s.state["error_kind"]} - {FAITHFUL} and (s.state["error_kind"] == FAITHFUL).any()
    renderers = [SceneRenderer(x, TINY_CAMERA) for x in (scene, other)]
    actions = torch.cat([curve_action(6), straight_action(6)])
    for _ in range(2):
        result = wm.step(s, actions)
        frames = s.frame[:, None] + 1 + torch.arange(CHUNK)
        for i in range(len(s)):
            shown = shown_one_at_a_time(wm, s, i, result.executed[i])
            expect = renderers[int(s.scene_index[i])].front(shown, frames[i])
            assert torch.allclose(result.frames[i, :, 0], expect, atol=1e-5)
        s = result.sessions


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_embedded_world_model_on_cuda_keeps_every_tensor_there(scene):
    cpu, gpu = model(unfaithful_prob=0.5, seed=2), model(unfaithful_prob=0.5, seed=2, device="cuda")
    a, b = cpu.reset([scene], torch.tensor([10]), 4), gpu.reset([scene], torch.tensor([10]), 4)
    for _ in range(2):
        ra, rb = cpu.step(a, straight_action(4)), gpu.step(b, straight_action(4))
        a, b = ra.sessions, rb.sessions
        tensors = [v for v in vars(b).values() if isinstance(v, torch.Tensor)] + list(b.state.values())
        assert all(t.device.type == "cuda" for t in tensors) and rb.frames.device.type == "cuda"
        flipped = ((rb.frames.cpu() - ra.frames).abs().amax(-3) > 1e-5).float().mean().item()
        assert flipped <= 1e-3  # grazing box-edge pixels may flip with the device's float rounding
        assert torch.allclose(b.speed.cpu(), a.speed) and torch.allclose(b.executed.cpu(), a.executed, atol=1e-9)


def test_front_video_appends_in_place_and_never_changes_earlier_sessions(scene):
    """Steps append to one buffer; stepping the same (or an older) ``Sessions`` again copies instead, so every
    ``Sessions`` keeps the video it had (a tree of branches from one reset)."""
    wm = model()
    root = wm.reset([scene], torch.tensor([10]), group_size=2)
    a = wm.step(root, straight_action(2)).sessions
    a2 = wm.step(a, straight_action(2)).sessions
    assert a2.front_video.untyped_storage().data_ptr() == root.front_video.untyped_storage().data_ptr()  # in place
    kept = {name: x.front_video.clone() for name, x in (("root", root), ("a", a), ("a2", a2))}
    b = wm.step(root, curve_action(2)).sessions  # a second branch from the root
    c = wm.step(a, curve_action(2, yaw_rate=-0.3)).sessions  # a second branch from a, after b
    b2 = wm.step(b, straight_action(2)).sessions
    for name, x in (("root", root), ("a", a), ("a2", a2)):
        assert torch.equal(x.front_video, kept[name]), name
    assert torch.equal(c.front_video[:, : a.front_video.shape[1]], a.front_video)
    assert not torch.equal(c.front_video, a2.front_video) and not torch.equal(b2.front_video[:, -CHUNK:], a2.front_video[:, -CHUNK:])
    assert b2.front_video.shape[1] == 1 + 2 * CHUNK and torch.equal(b2.front_video[:, :1], root.front_video)


@pytest.mark.parametrize("chunk, history, stride", [(12, 3, 4), (6, 3, 4), (4, 3, 4), (3, 3, 4), (12, 1, 1), (5, 2, 3)])
def test_observed_frames_are_the_frames_later_observations_read(chunk, history, stride):
    """Brute force on a timeline: decisions at the start t = 0 and every chunk end t = k * chunk read frames
    t - j * stride; a chunk position is observed iff some decision reads it (in every chunk after the first few),
    a logged context position (t = q - (T_ctx - 1) <= 0) iff some decision reads it."""
    read = {k * chunk - j * stride for k in range(0, 40) for j in range(history)}
    for k in range(5, 10):  # chunk k holds frames k * chunk + 1 ... (k + 1) * chunk
        expect = [k * chunk + 1 + p in read for p in range(chunk)]
        assert observed_chunk_frames(chunk, history, stride).tolist() == expect
    context = (history - 1) * stride + 1 + 2
    expect = [q - (context - 1) in read for q in range(context)]
    assert observed_context_frames(context, chunk, history, stride).tolist() == expect


def test_observed_history_draws_only_the_observed_frames_and_the_same_ones(scene):
    """``observed_history``: the frames an observation reads equal those of the model that draws every frame
    (unfaithful sessions of every kind included), the history marks which frames were drawn, no video is kept."""
    other = straight_scene("other", car_x=12.0)
    full, lean = (model(unfaithful_prob=0.7, seed=0, observed_history=o) for o in (None, (2, 3)))
    a = full.reset([scene, other], torch.tensor([10, 14]), group_size=6)
    b = lean.reset([scene, other], torch.tensor([10, 14]), group_size=6)
    assert set(a.state["error_kind"].tolist()) == {FAITHFUL, *range(len(ERROR_KINDS))}  # lag and freeze included
    assert torch.equal(a.state["error_kind"], b.state["error_kind"]) and b.front_video.shape[1] == 0
    context = observed_context_frames(9, CHUNK, 2, 3)
    assert context.nonzero().flatten().tolist() == [5, 8]  # now and 3 back; later decisions read generated frames
    assert torch.equal(b.state[HISTORY_DRAWN], context.expand(12, -1))
    assert torch.equal(b.history[:, context], a.history[:, context])
    drawn = observed_chunk_frames(CHUNK, 2, 3)
    assert drawn.tolist() == [False, False, True, False, False, True]
    actions = torch.cat([curve_action(6), straight_action(6)])
    for _ in range(3):
        ra, rb = full.step(a, actions), lean.step(b, actions)
        assert torch.equal(rb.frames[:, drawn], ra.frames[:, drawn])
        a, b = ra.sessions, rb.sessions
        assert torch.equal(observation(b, 2, 3).frames, observation(a, 2, 3).frames)
        assert torch.equal(b.state[HISTORY_DRAWN][:, -CHUNK:], drawn.expand(12, -1))
        assert torch.equal(b.executed, a.executed) and b.front_video.shape[1] == 0
    with pytest.raises(ValueError, match="did not draw"):
        observation(b, 3, 2)
    assert a.front_video.shape[1] == 1 + 3 * CHUNK


def test_observed_history_bad_values_are_clear_errors():
    with pytest.raises(ValueError, match="observed_history"):
        model(observed_history=(4, 4))  # needs 13 context frames, the default keeps 9
    with pytest.raises(ValueError, match="observed_history"):
        model(observed_history=(0, 4))
