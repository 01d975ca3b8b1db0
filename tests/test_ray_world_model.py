"""World-model sessions served by a Ray actor pool (``roxdrive.ray_world_model``): the protocol suite run against
the embedded world model and against ``RayWorldModel`` alike, the pool's results against the in-process model's,
actor faults, and the DDP layout. The Ray tests use one local Ray instance (bound to 127.0.0.1, no dashboard, no
usage statistics) for the whole test session (``ray_session`` in conftest.py); they skip only where ray is not
installed."""

import logging
import math
import sys
import time
from dataclasses import asdict, fields
from pathlib import Path

import lightning.pytorch as pl
import pytest
import torch
from closed_loop_scenes import SPEED, TINY_CAMERA, ThreeSpeedPlanner, straight_scene
from grpo_world import STEPS, datamodule, make_world
from lightning.pytorch.callbacks import Callback
from ray_models import FailOnMarker
from roxdrive.callbacks import AVFEFilter
from torch import nn

from roxdrive.evaluation import ClosedLoopEvaluator
from roxdrive.geometry import ego_to_global_xyyaw
from roxdrive.grpo_update import GroupConfig
from roxdrive.ray_world_model import ACTOR, RayWorldModel, import_ray, place_scenes
from roxdrive.rollout import fork_sessions, rollout
from roxdrive.stages.grpo import GRPOModule
from roxdrive.world_model import VIDEO_CLAIMED, EmbeddedWorldModel, Sessions, WorldModel

CHUNK = 6
EMBEDDED = dict(chunk_frames=CHUNK, unfaithful_prob=0.5, seed=0)  # the GRPO regression run's world model
#: state entries that say where a session lives, not what it is (the pool's actor, the video buffer's address)
PLACEMENT = (ACTOR, VIDEO_CLAIMED)


def in_process(**kwargs) -> EmbeddedWorldModel:
    return EmbeddedWorldModel(TINY_CAMERA, **{**EMBEDDED, **kwargs})


def pool_args(**kwargs) -> dict:
    return {**EMBEDDED, "camera": asdict(TINY_CAMERA), **kwargs}


# ---------------------------------------------------------------------------------------- pools
@pytest.fixture(scope="session")
def pool(ray_session):
    """A 2-actor pool of the embedded world model."""
    wm = RayWorldModel(init_args=pool_args(), num_actors=2, num_cpus=0.25)
    yield wm
    wm.shutdown()


@pytest.fixture(scope="session")
def fault_marker(tmp_path_factory):
    return tmp_path_factory.mktemp("ray_faults") / "fault"


@pytest.fixture(scope="session")
def fault_pool(ray_session, fault_marker):
    """A 2-actor pool of ``ray_models.FailOnMarker``: the actor that takes the marker file exits or hangs."""
    wm = RayWorldModel("ray_models.FailOnMarker", dict(marker=str(fault_marker), camera=asdict(TINY_CAMERA),
                                                       chunk_frames=CHUNK), num_actors=2, num_cpus=0.25,
                       max_restarts=5, restart_timeout_s=60.0)
    yield wm
    wm.shutdown()


@pytest.fixture(params=["embedded", "ray"])
def world_model(request) -> WorldModel:
    """The protocol suite's world model: in-process, or served by the 2-actor pool (its draws reseeded)."""
    if request.param == "embedded":
        return in_process()
    wm = request.getfixturevalue("pool")
    wm.generator.manual_seed(EMBEDDED["seed"])
    return wm


@pytest.fixture(scope="module")
def scenes():
    return [straight_scene("car_ahead", car_x=20.0), straight_scene("free"), straight_scene("far_car", car_x=40.0)]


def curve(S: int, yaw_rate: float = 0.3, n: int = 8) -> torch.Tensor:
    """``[S, n, 3]`` ego-frame arcs at SPEED m/s, session s turning at yaw_rate * (s - S / 2) / S rad/s."""
    t = torch.arange(1, n + 1, dtype=torch.float64) / 12.0
    rate = yaw_rate * (torch.arange(S, dtype=torch.float64) - S / 2) / S + 1e-3
    yaw = rate[:, None] * t
    r = SPEED / rate[:, None]
    return torch.stack([r * torch.sin(yaw), r * (1 - torch.cos(yaw)), yaw], -1)


def assert_same_fields(a, b) -> None:
    """Every dataclass field of two ``Sessions`` or two ``RolloutRecord`` equal (tensors: shape, dtype and values,
    NaN equal to NaN; a sessions' ``state``: every entry, placement entries aside; a record's ``terms``: every
    term)."""
    for f in fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, torch.Tensor):
            assert x.shape == y.shape and x.dtype == y.dtype, f.name
            assert torch.equal(x.nan_to_num(), y.nan_to_num()), f.name
        elif isinstance(a, Sessions) and f.name == "state":
            assert {k for k in x if k not in PLACEMENT} == {k for k in y if k not in PLACEMENT}
            for k in x:
                if k not in PLACEMENT:
                    assert torch.equal(x[k], y[k]), k
        elif f.name == "terms":  # a record's reward terms (scoring.REWARD_TERMS), one tensor each
            assert x.keys() == y.keys()
            for k in x:
                assert x[k].dtype == y[k].dtype and torch.equal(x[k].nan_to_num(), y[k].nan_to_num()), k
        else:
            assert x == y, f.name


# ---------------------------------------------------------------------------------------- the protocol suite
def test_reset_shapes_dtypes_grouping_and_draws(world_model, scenes):
    s = world_model.reset(scenes, torch.tensor([10, 12, 14]), group_size=4)
    S, T, H, W = 12, world_model.context_frames, TINY_CAMERA.height, TINY_CAMERA.width
    expected = dict(scene_index=((S,), torch.long), start_frame=((S,), torch.long), start_xyyaw=((S, 3), torch.float64),
                    frame=((S,), torch.long), ego_xyyaw=((S, 3), torch.float64),
                    recent_xyyaw=((S, 3, 3), torch.float64), speed=((S,), torch.float32),
                    acceleration=((S,), torch.float32), history=((S, T, 1, 3, H, W), torch.float32),
                    history_is_generated=((S, T), torch.bool), front_video=((S, 1, 3, H, W), torch.float32),
                    executed=((S, 0, 3), torch.float64), steps_taken=((S,), torch.long), is_active=((S,), torch.bool),
                    is_session_failed=((S,), torch.bool), consumed_generated=((S,), torch.bool))
    for name, (shape, dtype) in expected.items():
        value = getattr(s, name)
        assert tuple(value.shape) == shape and value.dtype == dtype, name
    assert s.scene_index.tolist() == [0] * 4 + [1] * 4 + [2] * 4 and s.frame.tolist() == [10] * 4 + [12] * 4 + [14] * 4
    assert s.failure_reason == [None] * S and s.is_active.all() and not s.is_session_failed.any()
    for b in range(3):  # a scene's sessions share its initial state
        assert all(torch.equal(s.history[4 * b + g], s.history[4 * b]) for g in range(4))
    # the draws of the in-process model: 12 sessions from one stream, whatever the placement
    assert_same_fields(s, in_process().reset(scenes, torch.tensor([10, 12, 14]), 4))
    assert not s.state["is_faithful"].all() and s.state["is_faithful"].any()


def test_step_shapes_dtypes_and_executed_poses(world_model, scenes):
    s = world_model.reset(scenes, torch.tensor([10, 12, 14]), group_size=2)
    actions = curve(6)
    result = world_model.step(s, actions)
    assert result.frames.shape == (6, CHUNK, 1, 3, TINY_CAMERA.height, TINY_CAMERA.width)
    assert result.frames.dtype == torch.float32 and result.executed.dtype == torch.float64
    assert result.executed.shape == (6, CHUNK, 3) and result.is_valid.dtype == torch.bool and result.is_valid.all()
    assert torch.allclose(result.executed, ego_to_global_xyyaw(actions[:, :CHUNK], s.ego_xyyaw), atol=1e-12)
    assert result.sessions.frame.tolist() == [16, 16, 18, 18, 20, 20]
    assert result.sessions.front_video.shape[1] == 1 + CHUNK
    # the same frames and context as the in-process model, and a second step from the result as well
    wm = in_process()
    expected = wm.step(wm.reset(scenes, torch.tensor([10, 12, 14]), 2), actions)
    assert torch.equal(result.frames, expected.frames) and torch.equal(result.executed, expected.executed)
    assert_same_fields(result.sessions, expected.sessions)
    assert_same_fields(world_model.step(result.sessions, actions).sessions, wm.step(expected.sessions, actions).sessions)


def test_failure_isolation_of_a_nan_action(world_model, scenes, caplog):
    s = world_model.reset(scenes[:2], torch.tensor([10, 12]), group_size=2)
    actions = curve(4)
    actions[2, 3, 1] = math.nan
    with caplog.at_level(logging.WARNING):
        result = world_model.step(s, actions)
    assert result.is_valid.tolist() == [True, True, False, True]
    assert result.sessions.is_session_failed.tolist() == [False, False, True, False]
    assert "NaN" in result.sessions.failure_reason[2] and result.sessions.failure_reason[3] is None
    assert (result.frames[2] == 0).all() and torch.isnan(result.executed[2]).all()
    assert result.sessions.frame.tolist() == [16, 16, 12, 18]
    again = world_model.step(result.sessions, curve(4))  # the failed session stays failed, the others go on
    assert again.is_valid.tolist() == [True, True, False, True] and "NaN" in again.sessions.failure_reason[2]


def test_fork_and_older_sessions(world_model, scenes):
    s = world_model.reset(scenes, torch.tensor([10, 12, 14]), group_size=1)
    first = world_model.step(s, curve(3))
    forked = fork_sessions(first.sessions, 3)  # each session 3 ways: the groups grow to 3, copies adjacent
    assert forked.group_size == 3 and forked.scene_index.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2]
    result = world_model.step(forked, curve(9))
    assert result.is_valid.all() and result.sessions.frame.tolist() == [22] * 3 + [24] * 3 + [26] * 3
    assert not torch.equal(result.frames[0], result.frames[2])  # the branches took different actions
    again = world_model.step(forked, curve(9))  # an older Sessions steps again to the same result
    assert torch.equal(again.frames, result.frames)
    wm = in_process()
    reference = wm.step(fork_sessions(wm.step(wm.reset(scenes, torch.tensor([10, 12, 14]), 1), curve(3)).sessions, 3),
                        curve(9))
    assert torch.equal(result.frames, reference.frames)
    assert_same_fields(result.sessions, reference.sessions)
    if isinstance(world_model, RayWorldModel):  # a scene's forks are stepped on the actor of the scene
        assert forked.state[ACTOR].tolist() == first.sessions.state[ACTOR].repeat_interleave(3).tolist()


# ---------------------------------------------------------------------------------------- placement, errors
def test_place_scenes_in_contiguous_balanced_runs():
    assert [run.tolist() for run in place_scenes(5, 2)] == [[0, 1, 2], [3, 4]]
    assert [run.tolist() for run in place_scenes(8, 3)] == [[0, 1, 2], [3, 4, 5], [6, 7]]
    assert [run.tolist() for run in place_scenes(1, 3)] == [[0]]


def test_missing_ray_and_bad_arguments_are_clear_errors(monkeypatch):
    with pytest.raises(ValueError, match="num_actors=0"):
        RayWorldModel(num_actors=0)
    with pytest.raises(ValueError, match="step_timeout_s=0"):
        RayWorldModel(step_timeout_s=0)
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ImportError, match=r'pip install -e "\.\[ray\]"'):
        import_ray()


def test_pool_places_each_scene_group_on_one_actor(pool, scenes):
    s = pool.reset(scenes, torch.tensor([10, 12, 14]), group_size=2)
    assert s.state[ACTOR].tolist() == [0, 0, 0, 0, 1, 1]  # scenes 0, 1 on actor 0, scene 2 on actor 1
    one = pool.reset(scenes[:1], torch.tensor([10]), group_size=3)
    assert one.state[ACTOR].tolist() == [0, 0, 0]


# ---------------------------------------------------------------------------------------- identical results
def test_evaluation_table_and_records_match_in_process(pool, scenes):
    starts = torch.tensor([10, 12, 14, 16])
    episodes = [*scenes, scenes[0]]
    tables, records = [], []
    for wm in (in_process(), pool):
        if wm is pool:
            pool.generator.manual_seed(EMBEDDED["seed"])
        evaluator = ClosedLoopEvaluator(wm, steps=3, group_size=2, select="sample", seed=3)
        records.append(evaluator(ThreeSpeedPlanner(scale=4.0), episodes, starts))
        tables.append({k: float(v) for k, v in evaluator.metrics.compute().items()})
    assert tables[0] == tables[1] and tables[0]["closed_loop/episodes"] == 8
    assert_same_fields(*records)


class LossRecorder(Callback):
    def __init__(self, marker: Path | None = None, fault_at: int | None = None):
        self.marker, self.fault_at = marker, fault_at
        self.updates: list[list[float]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if self.fault_at is not None and len(self.updates) == self.fault_at:
            self.marker.write_text("exit")

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        self.updates.append([float(trainer.callback_metrics[k]) for k in
                             ("loss/total", "loss/cl_grpo", "train/return_mean", "train/session_failed_fraction")])


def grpo_run(tmp_path, world_model, recorder: LossRecorder) -> torch.Tensor:
    """A fixed-seed 3-update GRPO run (sample mode, AVFE filter) of the regression test's world; the policy's
    parameters after it."""
    world = make_world(tmp_path / "world")
    pl.seed_everything(0, verbose=False)
    module = GRPOModule(planner_checkpoint=world["planner"], world_model=world_model,
                        group=GroupConfig(size=3, steps=STEPS), picture_every_n_updates=0)
    fit = pl.Trainer(accelerator="cpu", devices=1, max_steps=3, logger=False, enable_progress_bar=False,
                     enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                     enable_checkpointing=False, default_root_dir=tmp_path,
                     callbacks=[AVFEFilter(checkpoint=world["avfe"]), recorder])
    fit.fit(module, datamodule(world, batch_size=2))
    return torch.cat([p.detach().flatten() for p in module.policy.parameters()])


def test_grpo_three_updates_on_two_actors_match_in_process(tmp_path, pool):
    pool.generator.manual_seed(EMBEDDED["seed"])
    here, there = LossRecorder(), LossRecorder()
    weights = grpo_run(tmp_path / "in_process", in_process(), here)
    pooled = grpo_run(tmp_path / "pool", pool, there)
    assert len(here.updates) == 3 and here.updates == there.updates
    assert torch.equal(weights, pooled)


def test_state_a_model_writes_in_generate_reaches_the_sessions(fault_pool, scenes):
    """``FailOnMarker`` writes ``state["generated"]`` in ``generate`` (in place, as the docs' adapters do): the
    pool's sessions carry it as the in-process ones do."""
    local = FailOnMarker(marker="/nonexistent", camera=TINY_CAMERA, chunk_frames=CHUNK)
    outcomes = []
    for wm in (local, fault_pool):
        s = wm.reset(scenes, torch.tensor([10, 12, 14]), group_size=2)
        s.is_active[1] = False  # not live: not generated
        for _ in range(2):
            s = wm.step(s, curve(6)).sessions
        outcomes.append(s.state["generated"].tolist())
    assert outcomes[0] == outcomes[1] == [2, 0, 2, 2, 2, 2]


# ---------------------------------------------------------------------------------------- faults
def test_actor_crash_during_a_grpo_update_fails_only_its_sessions(tmp_path, fault_pool, fault_marker, caplog):
    before = list(fault_pool.actor_pids)
    recorder = LossRecorder(fault_marker, fault_at=1)
    with caplog.at_level(logging.WARNING, logger="roxdrive.ray_world_model"):
        grpo_run(tmp_path, fault_pool, recorder)
    failed = [update[-1] for update in recorder.updates]
    # update 2: one actor exits mid-step: its scene's 3 sessions of 6 fail, the update goes on; update 3's reset
    # uses the restarted actor again
    assert failed == [0.0, 0.5, 0.0] and all(math.isfinite(update[0]) for update in recorder.updates)
    assert "died during the step" in caplog.text and "3 live sessions" in caplog.text
    assert sum(a != b for a, b in zip(before, fault_pool.actor_pids, strict=True)) == 1  # one actor restarted


class KillsAnActor(nn.Module):
    """``Speeds``, and at its second call ``ray.kill(actor, no_restart=False)`` of one actor of ``pool``."""

    def __init__(self, pool: RayWorldModel, actor: int):
        super().__init__()
        self.planner, self.pool, self.actor, self.calls = ThreeSpeedPlanner(scale=4.0), pool, actor, 0

    def forward(self, obs):
        self.calls += 1
        if self.calls == 2:
            import_ray().kill(self.pool.actors[self.actor], no_restart=False)
        return self.planner(obs)


def test_actor_killed_during_an_evaluation_costs_its_episodes(fault_pool, scenes):
    evaluator = ClosedLoopEvaluator(fault_pool, steps=3, group_size=1)
    record = evaluator(KillsAnActor(fault_pool, actor=1), [*scenes, scenes[1]], torch.tensor([10, 12, 14, 16]))
    assert record.is_session_failed.flatten().tolist() == [False, False, True, True]  # actor 1's scenes 2, 3
    assert all("Ray actor" in record.failure_reason[b][0] for b in (2, 3))
    out = evaluator.metrics.compute()
    assert out["closed_loop/failed_sessions"].item() == 2 and out["closed_loop/episodes"].item() == 2
    # the healthy actor's episodes are the in-process ones; the next evaluation uses the restarted actor again
    healthy = rollout(ThreeSpeedPlanner(scale=4.0), in_process(unfaithful_prob=0.0), scenes[:2], torch.tensor([10, 12]), 1, 3)
    assert torch.equal(record.reward[:2].nan_to_num(), healthy.reward.nan_to_num())
    again = ClosedLoopEvaluator(fault_pool, steps=3, group_size=1)
    assert not again(ThreeSpeedPlanner(scale=4.0), [*scenes, scenes[1]], torch.tensor([10, 12, 14, 16])).is_session_failed.any()


def test_hung_actor_times_out_and_is_restarted(fault_pool, fault_marker, scenes, caplog):
    fault_pool.step_timeout_s = 4.0
    try:
        s = fault_pool.reset(scenes, torch.tensor([10, 12, 14]), group_size=2)
        fault_marker.write_text("hang")
        with caplog.at_level(logging.WARNING, logger="roxdrive.ray_world_model"):
            result = fault_pool.step(s, curve(6))
        hung = result.sessions.is_session_failed
        assert hung.tolist() in ([True] * 4 + [False] * 2, [False] * 4 + [True] * 2)  # one actor's sessions
        assert result.is_valid.tolist() == (~hung).tolist() and "did not answer within" in caplog.text
        assert all("step_timeout_s=4" in result.sessions.failure_reason[i] for i in hung.nonzero().flatten())
        after = fault_pool.reset(scenes, torch.tensor([10, 12, 14]), group_size=2)  # the restarted actor serves
        assert after.state[ACTOR].tolist() == [0, 0, 0, 0, 1, 1] and fault_pool.step(after, curve(6)).is_valid.all()
    finally:
        fault_pool.step_timeout_s = 600.0


# ---------------------------------------------------------------------------------------- DDP layout
def test_each_rank_owns_its_own_actors(pool, scenes, monkeypatch):
    """The documented layout: each DDP rank builds its own pool (here rank 1, from the RANK variable Lightning's
    launcher sets, beside the rank-0 pool); the two share no actor and one ending leaves the other serving. An actor
    past its restarts is left out of its pool."""
    monkeypatch.setenv("RANK", "1")
    other = RayWorldModel(init_args=pool_args(), num_actors=2, num_cpus=0.25)
    try:
        ray = import_ray()
        assert other.rank == 1 and pool.rank == 0
        names = [ray.get(actor.describe.remote()) for actor in (*pool.actors, *other.actors)]
        assert [(d["rank"], d["index"]) for d in names] == [(0, 0), (0, 1), (1, 0), (1, 1)]
        assert len({d["pid"] for d in names}) == 4  # four processes
        ids = {actor._actor_id.hex() for actor in pool.actors} & {actor._actor_id.hex() for actor in other.actors}
        assert not ids
        pool.generator.manual_seed(0)
        a = pool.reset(scenes, torch.tensor([10, 12, 14]), 2)
        b = other.reset(scenes, torch.tensor([10, 12, 14]), 2)  # each rank draws as its in-process model would
        assert_same_fields(a, b)
        ray.kill(other.actors[1], no_restart=True)  # an actor past its restarts is left out of the pool
        deadline = time.monotonic() + 60  # the kill is asynchronous: a call sent at once may still be served
        while True:
            try:
                ray.get(other.actors[1].describe.remote(), timeout=10)
            except ray.exceptions.RayActorError:
                break
            assert time.monotonic() < deadline, "the killed actor still answers 60 s after ray.kill"
            time.sleep(0.2)
        left = other.reset(scenes, torch.tensor([10, 12, 14]), 2)
        assert left.state[ACTOR].tolist() == [0] * 6 and other.retired == {1}
        assert other.step(left, curve(6)).is_valid.all()
        other.shutdown()
        assert pool.step(a, curve(6)).is_valid.all()  # rank 0's pool is untouched by rank 1's end
    finally:
        other.shutdown()
