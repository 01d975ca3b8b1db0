"""DrivingDataModule: every task window against hand computations on a hand-built scene."""

import math

import pytest
import torch
from factories import RATE, arc_scene
from roxdrive.datamodules import (
    ClosedLoopBatch,
    DrivingDataModule,
    ImitationBatch,
    InverseDynamicsBatch,
    driving,
)
from roxdrive.datamodules.driving import SceneGroupedSampler
from torch.utils.data import DataLoader

from roxdrive.render import CameraConfig, SceneRenderer
from roxdrive.scenes import SceneError, write_index, write_scene


@pytest.fixture()
def dataset(tmp_path):
    for i, split in enumerate(["train", "train", "val", "test"]):
        write_scene(arc_scene(f"s{i}", split), tmp_path / f"s{i}.npz")
    write_index(tmp_path)
    return tmp_path


def make_dm(root, **kw) -> DrivingDataModule:
    kw.setdefault("num_workers", 0)
    kw.setdefault("batch_size", 4)
    return DrivingDataModule(source="scenes", root=str(root), image_height=16, image_width=32, **kw)


def test_inverse_dynamics_tokens_match_hand_computation(dataset):
    dm = make_dm(dataset, task="inverse_dynamics", window_frames=13)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, InverseDynamicsBatch)
    assert batch.frames.shape == (4, 13, 3, 16, 32) and batch.tokens.shape == (4, 12, 9)
    # on a constant arc every step turns by w/12 and moves along the chord 2 r sin(dpsi / 2)
    dpsi = 0.1 / RATE
    chord = 2 * (6.0 / 0.1) * math.sin(dpsi / 2)
    expected = torch.tensor([chord * math.cos(dpsi / 2), chord * math.sin(dpsi / 2), 0.0,
                             math.cos(dpsi), math.sin(dpsi), 0.0, -math.sin(dpsi), math.cos(dpsi), 0.0])
    torch.testing.assert_close(batch.tokens[0], expected.expand(12, 9), atol=1e-5, rtol=0)
    # poses: the window in its first frame's ego frame, starting at the origin
    torch.testing.assert_close(batch.poses[:, 0], torch.zeros(4, 3), atol=1e-6, rtol=0)
    torch.testing.assert_close(batch.poses[0, -1, 2], torch.tensor(12 * dpsi), atol=1e-6, rtol=0)
    assert batch.frames.min() >= 0 and batch.frames.max() <= 1
    assert not torch.equal(batch.frames[0, 0], batch.frames[0, -1]), "a moving ego must change the picture"


def test_perturbed_path_redraws_the_log_motion_chunk_by_chunk():
    """``perturbed_path``: no perturbation gives the log path back; a speed factor of 2 doubles every step's forward
    motion and keeps the turns; lateral slip moves the ego sideways in its own frame; one draw per chunk."""
    import numpy as np

    from roxdrive.geometry import se2_tokens_from_xyyaw

    log = torch.tensor(arc_scene("p", "train", T=40).ego_xyyaw()[:25], dtype=torch.float64).numpy()
    rng = np.random.default_rng(0)
    same = driving.perturbed_path(log, RATE, driving.PathPerturbation(12, (1.0, 1.0), 0.0, 0.0), rng)
    np.testing.assert_allclose(same, log, atol=1e-9)
    double = driving.perturbed_path(log, RATE, driving.PathPerturbation(12, (2.0, 2.0), 0.0, 0.0), rng)
    steps, log_steps = se2_tokens_from_xyyaw(torch.as_tensor(double)), se2_tokens_from_xyyaw(torch.as_tensor(log))
    # the log's step is a chord (dx, dy); the redrawn one moves (2 dx, 2 dy), turning as the log does
    torch.testing.assert_close(steps[:, :2], 2 * log_steps[:, :2], atol=1e-9, rtol=0)
    torch.testing.assert_close(steps[:, 2], log_steps[:, 2], atol=1e-9, rtol=0)
    slip = driving.perturbed_path(log, RATE, driving.PathPerturbation(6, (1.0, 1.0), 0.5, 0.2), rng)
    lateral = se2_tokens_from_xyyaw(torch.as_tensor(slip))[:, 1] - log_steps[:, 1]
    yaw = se2_tokens_from_xyyaw(torch.as_tensor(slip))[:, 2] - log_steps[:, 2]
    assert lateral.abs().max() > 0 and yaw.abs().max() > 0
    changes = (lateral[1:] - lateral[:-1]).abs() > 1e-9  # the draws change only at chunk boundaries
    assert 3 <= int(changes.sum()) <= 4
    torch.testing.assert_close(torch.as_tensor(slip[0]), torch.as_tensor(log[0]))
    with pytest.raises(ValueError, match="xyyaw must have shape"):
        driving.perturbed_path(log[:1], RATE, driving.PathPerturbation(), rng)


def test_perturbed_windows_render_their_own_path_and_never_validate(dataset):
    """``perturb_prob=1``: every training window shows the redrawn path (its frames are the renderer's along it, its
    tokens the path's own), validation windows stay the log's; ``perturb_prob`` out of [0, 1] is an error."""
    from roxdrive.geometry import ego_to_global_xyyaw, xyyaw_to_tokens

    dm = make_dm(dataset, task="inverse_dynamics", window_frames=13, perturb_prob=1.0, perturb_chunk_frames=4)
    dm.setup("fit")
    log = make_dm(dataset, task="inverse_dynamics", window_frames=13)
    log.setup("fit")
    torch.manual_seed(0)
    item, plain = dm.train_dataset[0], log.train_dataset[0]
    assert item["frames"].shape == plain["frames"].shape and not torch.allclose(item["tokens"], plain["tokens"])
    torch.testing.assert_close(item["tokens"], xyyaw_to_tokens(item["poses"].double()).float(), atol=1e-5, rtol=0)
    entry, t = dm.train_dataset.windows[0]
    scene = dm.train_dataset.store.scene(entry)
    start = torch.as_tensor(scene.ego_xyyaw()[t])
    path = ego_to_global_xyyaw(item["poses"].double(), start)
    renderer = SceneRenderer(scene, CameraConfig(height=16, width=32))
    torch.testing.assert_close(item["frames"], renderer.front(path, torch.arange(t, t + 13)), atol=2e-3, rtol=0)
    val, val_log = dm.val_dataset[0], log.val_dataset[0]
    torch.testing.assert_close(val["tokens"], val_log["tokens"])
    torch.testing.assert_close(val["frames"], val_log["frames"])
    with pytest.raises(ValueError, match="perturb_prob"):
        make_dm(dataset, task="inverse_dynamics", perturb_prob=1.5)


def test_mirrored_windows_flip_the_frames_and_negate_lateral_motion_and_turns(dataset):
    """``flip_prob=1``: each training window is the log's mirrored: frames flipped along the width, and on the arc
    (yaw rate w) the tokens of the arc turning at -w (by hand: chord (c cos(d/2), -c sin(d/2)), turn -d); mirroring
    twice gives the window back."""
    dpsi = 0.1 / RATE
    chord = 2 * (6.0 / 0.1) * math.sin(dpsi / 2)
    expected = torch.tensor([chord * math.cos(dpsi / 2), -chord * math.sin(dpsi / 2), 0.0,
                             math.cos(dpsi), -math.sin(dpsi), 0.0, math.sin(dpsi), math.cos(dpsi), 0.0])
    dm = make_dm(dataset, task="inverse_dynamics", window_frames=13, flip_prob=1.0)
    dm.setup("fit")
    log = make_dm(dataset, task="inverse_dynamics", window_frames=13)
    log.setup("fit")
    item, plain = dm.train_dataset[0], log.train_dataset[0]
    torch.testing.assert_close(item["frames"], plain["frames"].flip(-1))
    torch.testing.assert_close(item["tokens"], expected.expand(12, 9), atol=1e-5, rtol=0)
    torch.testing.assert_close(item["poses"], plain["poses"] * torch.tensor([1.0, -1.0, -1.0]))
    twice = driving.mirrored_window(item)
    torch.testing.assert_close(twice["frames"], plain["frames"])
    torch.testing.assert_close(twice["tokens"], plain["tokens"], atol=1e-5, rtol=0)
    torch.testing.assert_close(dm.val_dataset[0]["tokens"], log.val_dataset[0]["tokens"])
    with pytest.raises(ValueError, match="flip_prob"):
        make_dm(dataset, task="inverse_dynamics", flip_prob=-0.1)


def test_imitation_window(dataset):
    dm = make_dm(dataset, task="imitation", history_frames=3, history_stride=4, future_frames=24)
    dm.setup("fit")
    # anchors t need 2 x 4 history frames before and 24 future frames after, every window_stride = 6
    assert [t for _, t in dm.train_dataset.windows] == 2 * list(range(8, 80 - 24, 6))
    train = next(iter(dm.train_dataloader()))  # shuffled: shapes only
    assert isinstance(train, ImitationBatch)
    assert train.frames.shape == (4, 3, 1, 3, 16, 32) and train.future.shape == (4, 24, 3)
    batch = next(iter(dm.val_dataloader()))  # in order: the val scene's windows from anchor 8
    assert batch.frame.tolist() == [8, 14, 20, 26]
    # history frames t - 8, t - 4, t, oldest first, as the renderer draws them from the logged poses
    scene = arc_scene("s2", "val")
    renderer = SceneRenderer(scene, CameraConfig(height=16, width=32))
    hist = torch.tensor([0, 4, 8])
    expected_frames = renderer.front(torch.as_tensor(scene.ego_xyyaw()[hist.numpy()]), hist)
    assert torch.equal(batch.frames[0, :, 0], expected_frames)
    torch.testing.assert_close(batch.speed, torch.full((4,), 6.0), atol=0.01, rtol=0)
    torch.testing.assert_close(batch.acceleration, torch.zeros(4), atol=1e-3, rtol=0)
    # future point k of an arc in the ego frame: (r sin(k w dt), r (1 - cos(k w dt))), yaw k w dt
    k = torch.arange(1, 25, dtype=torch.float64)
    ang = k * 0.1 / RATE
    r = 6.0 / 0.1
    expected = torch.stack([r * torch.sin(ang), r * (1 - torch.cos(ang)), ang], -1).float()
    torch.testing.assert_close(batch.future[0], expected, atol=1e-4, rtol=0)
    # the parked car in the ego frame of frame 8
    ego_x, ego_y, ego_yaw = r * math.sin(8 * 0.1 / RATE), r * (1 - math.cos(8 * 0.1 / RATE)), 8 * 0.1 / RATE
    dx, dy = 20.0 - ego_x, 8.0 - ego_y
    ex = math.cos(ego_yaw) * dx + math.sin(ego_yaw) * dy
    ey = -math.sin(ego_yaw) * dx + math.cos(ego_yaw) * dy
    torch.testing.assert_close(batch.agents[0, 0, 0, :2], torch.tensor([ex, ey]), atol=1e-4, rtol=0)
    torch.testing.assert_close(batch.agents[0, 0, 0, 3:], torch.tensor([4.5, 1.9]))
    assert batch.agents_valid[0, 0].all()


def test_closed_loop_batch_keeps_whole_scenes(dataset):
    dm = make_dm(dataset, task="closed_loop", rollout_frames=48)
    dm.setup("validate")
    batch = next(iter(dm.val_dataloader()))
    assert isinstance(batch, ClosedLoopBatch)
    assert len(batch.scenes) == 1 and batch.scenes[0].num_frames == 80
    assert int(batch.start_frame[0]) == 8


def test_statistics_and_expert_futures(dataset):
    dm = make_dm(dataset, task="imitation", future_frames=24)
    mean, std = dm.token_statistics()
    assert mean.shape == (9,) and std.shape == (9,)
    assert float(std[2]) == 0.0, "z translation is constant on planar data"
    futures = dm.expert_futures("train")
    windows_per_scene = len(range(8, 80 - 24, 6))
    assert futures.shape == (2 * windows_per_scene, 24, 3)


def test_bad_inputs_are_clear_errors(dataset, tmp_path_factory):
    with pytest.raises(ValueError, match="batch_size=0"):
        DrivingDataModule(batch_size=0)
    with pytest.raises(ValueError, match="source='waymo'"):
        DrivingDataModule(source="waymo")
    empty = tmp_path_factory.mktemp("empty")
    with pytest.raises(SceneError, match="convert-nuscenes"):
        DrivingDataModule(source="nuscenes", root=str(empty)).prepare_data()
    dm = make_dm(dataset, task="imitation", cameras=["CAM_BACK"])
    dm.setup("fit")
    with pytest.raises(SceneError, match="CAM_BACK"):
        dm.train_dataset[0]
    short = make_dm(dataset, task="inverse_dynamics", window_frames=200)
    with pytest.raises(SceneError, match="no window of 200 frames"):
        short.setup("fit")


def test_scene_grouped_sampler_groups_shuffles_and_shards():
    window_scene = [s for s in range(7) for _ in range(5 + s)]  # 7 scenes with 5 .. 11 windows
    n = len(window_scene)
    sampler = SceneGroupedSampler(window_scene, group_scenes=3, seed=4, num_replicas=1, rank=0)
    order = list(sampler)
    assert sorted(order) == list(range(n)) and len(sampler) == n
    scenes = [window_scene[i] for i in order]
    by_appearance = sorted(range(7), key=scenes.index)
    spans = []
    for lo in range(0, 7, 3):  # groups of 3 scenes, each emitted whole before the next begins
        positions = [p for p, s in enumerate(scenes) if s in by_appearance[lo : lo + 3]]
        spans.append((min(positions), max(positions)))
        assert max(positions) - min(positions) + 1 == len(positions)
    assert spans[0][0] == 0 and spans[-1][1] == n - 1
    first_group = scenes[: spans[0][1] + 1]
    assert first_group != sorted(first_group), "windows of a group are interleaved, not scene by scene"
    assert list(SceneGroupedSampler(window_scene, 3, seed=4, num_replicas=1, rank=0)) == order
    sampler.set_epoch(1)
    assert list(sampler) != order
    # DDP: both ranks see the same epoch order, take alternate indices, padded by wrapping to equal length
    ranks = [SceneGroupedSampler(window_scene, 3, seed=4, num_replicas=2, rank=r) for r in (0, 1)]
    padded = (order + order)[: 2 * math.ceil(n / 2)]
    assert [list(r) for r in ranks] == [padded[0::2], padded[1::2]]
    assert len(ranks[0]) == len(ranks[1]) == math.ceil(n / 2)


def test_grouped_shuffle_builds_each_renderer_once_per_epoch(tmp_path, monkeypatch):
    for i in range(7):
        write_scene(arc_scene(f"g{i}", "train" if i < 6 else "val"), tmp_path / f"g{i}.npz")
    write_index(tmp_path)
    builds = []

    class CountingRenderer(SceneRenderer):
        def __init__(self, scene, *args, **kwargs):
            builds.append(scene.scene_id)
            super().__init__(scene, *args, **kwargs)

    monkeypatch.setattr(driving, "SceneRenderer", CountingRenderer)
    dm = make_dm(tmp_path, task="imitation", future_frames=24, scene_cache=2, shuffle_scene_group=2)
    dm.setup("fit")
    loader = dm.train_dataloader()
    assert isinstance(loader.sampler, SceneGroupedSampler)
    frames = [int(t) for batch in loader for t in batch.frame]
    assert sorted(frames) == sorted(6 * list(range(8, 80 - 24, 6)))  # one epoch: every window once
    assert sorted(builds) == [f"g{i}" for i in range(6)]


def test_shuffle_scene_group_zero_is_one_uniform_shuffle_of_the_seed_and_epoch(tmp_path):
    """0: every window in one group, so the order mixes all scenes and is (seed, epoch)'s alone (a resume can
    skip into it, tests/test_grpo_stage.py), not drawn from the global torch RNG."""
    for i in range(7):
        write_scene(arc_scene(f"g{i}", "train" if i < 6 else "val"), tmp_path / f"g{i}.npz")
    write_index(tmp_path)
    dm = make_dm(tmp_path, task="imitation", future_frames=24, shuffle_scene_group=0)
    dm.setup("fit")
    sampler = dm.train_dataloader().sampler
    assert isinstance(sampler, SceneGroupedSampler) and sampler.group_scenes == 6
    first = list(sampler)
    torch.manual_seed(123)  # the global RNG plays no part
    assert first == list(sampler) and sorted(first) == list(range(len(dm.train_dataset)))
    scenes = [sampler.window_scene[i] for i in first[:8]]
    assert len(set(scenes)) > 2  # not scene after scene
    sampler.set_epoch(1)
    assert list(sampler) != first


def _stream_ids(loader, batches: int) -> list[list[tuple[str, int]]]:
    out = []
    for batch in loader:
        out.append(list(zip(batch.scene_id, batch.start_frame.tolist(), strict=True)))
        if len(out) == batches:
            return out
    return out


def test_scene_stream_draws_new_train_scenes_only_resumes_and_ignores_workers():
    from roxdrive.scenes.synthetic import parse_scene_id, scene_split

    dm = DrivingDataModule(task="closed_loop", batch_size=3, num_workers=0, train_stream=True,
                           stream_windows_per_scene=2, synthetic_scenes=64, synthetic_duration_s=20.0)
    batches = _stream_ids(dm.train_dataloader(), 4)  # 12 windows = 6 scenes
    windows = [w for batch in batches for w in batch]
    ids = [sid for sid, _ in windows]
    assert ids[0::2] == ids[1::2] and len(set(ids)) == 6  # two windows per scene, no scene twice
    for sid, start in windows:
        info = parse_scene_id(sid)
        assert info["seed"] == 0 and info["index"] >= 64 and scene_split(0, info["index"]) == "train"
        assert 8 <= start <= 240 - 1 - 48  # a full history (2 x 4 frames) and 48 rollout frames
    indices = [parse_scene_id(sid)["index"] for sid in ids[0::2]]
    expected = [i for i in range(64, 200) if scene_split(0, i) == "train"][:6]
    assert indices == expected  # the first six train-split indices after the dataset's own 64
    # a resumed run (two updates done) continues the stream; two loader workers read the same stream
    resumed = driving.SceneStream(0, 64, 2, 3, dm.window_spec(), 20.0, first_batch=2)
    assert _stream_ids(DataLoader(resumed, batch_size=3, collate_fn=driving.collate), 2) == batches[2:]
    workers = DataLoader(driving.SceneStream(0, 64, 2, 3, dm.window_spec(), 20.0), batch_size=3, num_workers=2,
                         collate_fn=driving.collate)
    assert _stream_ids(workers, 4) == batches
    # DDP: rank 1 of 2 takes the odd global batches
    rank1 = driving.SceneStream(0, 64, 2, 3, dm.window_spec(), 20.0, rank=1, world_size=2)
    assert _stream_ids(DataLoader(rank1, batch_size=3, collate_fn=driving.collate), 2) == [batches[1], batches[3]]


def test_stream_renderers_are_built_in_the_loader_worker_and_draw_what_a_local_one_draws():
    from roxdrive.world_model import EmbeddedWorldModel

    kw = dict(task="closed_loop", batch_size=4, train_stream=True, stream_windows_per_scene=2, synthetic_scenes=64,
              synthetic_duration_s=20.0, image_height=32, image_width=64)
    dm = DrivingDataModule(num_workers=1, stream_renderers=True, **kw)
    batch = next(iter(dm.train_dataloader()))  # built and pickled in a worker process
    plain = next(iter(DrivingDataModule(num_workers=0, **kw).train_dataloader()))
    assert plain.renderers is None and batch.scene_id == plain.scene_id
    assert torch.equal(batch.start_frame, plain.start_frame)  # the same stream with or without the renderers
    assert batch.renderers[0] is batch.renderers[1] and batch.renderers[2] is batch.renderers[3]  # one per scene
    assert all(r.scene is s and r.camera == dm.camera_config() for r, s in zip(batch.renderers, batch.scenes, strict=True))
    frames = torch.tensor([8, 60, 150, 239])
    for scene, shipped in zip(batch.scenes[::2], batch.renderers[::2], strict=True):
        xyyaw = torch.as_tensor(scene.ego_xyyaw()[frames.numpy()])
        assert torch.equal(shipped.front(xyyaw, frames), SceneRenderer(scene, dm.camera_config()).front(xyyaw, frames))
    world = EmbeddedWorldModel(camera=dm.camera_config(), renderer_cache=4)
    world.adopt_renderers(batch.scenes, batch.renderers)
    assert world.renderer(batch.scenes[2]) is batch.renderers[2]  # the world model draws with the adopted one
    with pytest.raises(ValueError, match="draws scene"):
        world.adopt_renderers(batch.scenes[:1], batch.renderers[2:3])
    with pytest.raises(ValueError, match="give the data the world model's camera"):
        EmbeddedWorldModel().adopt_renderers(batch.scenes, batch.renderers)  # 64 x 128, the data's 32 x 64
    with pytest.raises(ValueError, match="needs train_stream=True"):
        DrivingDataModule(task="closed_loop", stream_renderers=True)


def test_scene_stream_needs_the_synthetic_closed_loop_source():
    with pytest.raises(ValueError, match="train_stream=True needs source='synthetic' and task='closed_loop'"):
        DrivingDataModule(task="imitation", train_stream=True)
    with pytest.raises(ValueError, match="stream_windows_per_scene=0"):
        DrivingDataModule(task="closed_loop", train_stream=True, stream_windows_per_scene=0)
