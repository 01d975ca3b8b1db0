"""Planner contract, vocabulary, L_hard: brute-force twins, hand numbers, adapters and checkpoint round trips."""

import math
from types import SimpleNamespace

import lightning.pytorch as pl
import numpy as np
import pytest
import torch
from factories import arc_scene
from jsonargparse import ArgumentParser
from roxdrive.datamodules import DrivingDataModule
from torch import nn

from roxdrive.checkpoints import CheckpointError, load_planner, planner_meta, same_anchors, stamp
from roxdrive.losses import expert_matched_index, imitation_loss, trajectory_l1
from roxdrive.planner import (
    CameraPlanner,
    ConstantVelocityPlanner,
    ModulePlanner,
    Planner,
    PlannerOutput,
    parameter_groups,
)
from roxdrive.scenes import write_index, write_scene
from roxdrive.scenes.synthetic import generate_dataset
from roxdrive.stages.pretrain import PlannerPretrainModule
from roxdrive.vocabulary import (
    Vocabulary,
    VocabularyError,
    cluster_trajectories,
    load_vocabulary,
    save_vocabulary,
)
from roxdrive.vocabulary.__main__ import main

K, N = 5, 6


def observation(b: int = 3, t_h: int = 2, seed: int = 0) -> SimpleNamespace:
    g = torch.Generator().manual_seed(seed)
    return SimpleNamespace(frames=torch.rand(b, t_h, 1, 3, 16, 32, generator=g),
                           speed=torch.rand(b, generator=g) * 10, acceleration=torch.randn(b, generator=g),
                           command=torch.arange(b) % 3, future=torch.randn(b, N, 3, generator=g))


def random_anchors(seed: int = 1) -> torch.Tensor:
    return torch.randn(K, N, 3, generator=torch.Generator().manual_seed(seed)) * 3


# ------------------------------------------------------------------------------------------------ losses
def test_expert_matched_index_matches_brute_force_loop():
    g = torch.Generator().manual_seed(0)
    cand, expert = torch.randn(4, K, N, 3, generator=g), torch.randn(4, N, 3, generator=g)
    want = []
    for b in range(4):
        ade = [sum(math.dist(cand[b, k, i, :2].tolist(), expert[b, i, :2].tolist()) for i in range(N)) / N
               for k in range(K)]
        want.append(int(np.argmin(ade)))
    assert expert_matched_index(cand, expert).tolist() == want
    # a shared vocabulary [K, n, 3] broadcasts against the experts [B, n, 3]
    shared = expert_matched_index(cand[0], expert)
    assert shared.tolist() == [expert_matched_index(cand[0][None], expert[b][None]).item() for b in range(4)]


def brute_l_hard(logits, traj, expert, matched):
    total = 0.0
    for b in range(len(logits)):
        k = matched[b]
        ce = -logits[b, k].item() + math.log(sum(math.exp(z) for z in logits[b].tolist()))
        l1 = 0.0
        for i in range(traj.shape[2]):
            dx, dy, dyaw = (traj[b, k, i] - expert[b, i]).tolist()
            dyaw = (dyaw + math.pi) % (2 * math.pi) - math.pi
            l1 += abs(dx) + abs(dy) + abs(dyaw)
        total += ce + l1
    return total / len(logits)


def test_imitation_loss_is_l_hard_against_brute_force():
    g = torch.Generator().manual_seed(3)
    logits = torch.randn(4, K, generator=g, dtype=torch.float64)
    anchors = torch.randn(K, N, 3, generator=g, dtype=torch.float64) * 3
    traj = anchors + 0.3 * torch.randn(4, K, N, 3, generator=g, dtype=torch.float64)
    expert = torch.randn(4, N, 3, generator=g, dtype=torch.float64) * 3
    loss, parts = imitation_loss(logits, traj, expert, anchors=anchors)
    matched = [int(np.argmin([np.linalg.norm((anchors[k, :, :2] - expert[b, :, :2]).numpy(), axis=-1).mean()
                              for k in range(K)])) for b in range(4)]
    assert parts["matched_index"].tolist() == matched
    assert loss.item() == pytest.approx(brute_l_hard(logits, traj, expert, matched), rel=1e-12)
    # without anchors the match uses the (detached) refined trajectories
    loss_t, parts_t = imitation_loss(logits, traj, expert)
    matched_t = expert_matched_index(traj, expert).tolist()
    assert parts_t["matched_index"].tolist() == matched_t
    assert loss_t.item() == pytest.approx(brute_l_hard(logits, traj, expert, matched_t), rel=1e-12)
    # weights scale the two named terms
    weighted, _ = imitation_loss(logits, traj, expert, anchors=anchors, classification_weight=2.0,
                                 regression_weight=0.5)
    assert weighted.item() == pytest.approx(2 * parts["classification"].item() + 0.5 * parts["regression"].item())


def test_l1_wraps_yaw_across_pi_and_gradients_check():
    a = torch.tensor([[0.0, 0.0, math.pi - 0.05]], dtype=torch.float64)
    b = torch.tensor([[1.0, -2.0, -math.pi + 0.05]], dtype=torch.float64)
    assert trajectory_l1(a, b).item() == pytest.approx(1.0 + 2.0 + 0.1)
    g = torch.Generator().manual_seed(5)
    logits = torch.randn(2, K, generator=g, dtype=torch.float64, requires_grad=True)
    traj = torch.randn(2, K, N, 3, generator=g, dtype=torch.float64, requires_grad=True)
    expert = torch.randn(2, N, 3, generator=g, dtype=torch.float64)
    anchors = traj.detach()[0]
    assert torch.autograd.gradcheck(lambda z, t: imitation_loss(z, t, expert, anchors=anchors)[0], (logits, traj))


def test_imitation_loss_rejects_bad_shapes():
    with pytest.raises(ValueError, match="logits must have shape"):
        imitation_loss(torch.zeros(2, K + 1), torch.zeros(2, K, N, 3), torch.zeros(2, N, 3))
    with pytest.raises(ValueError, match="anchors have K"):
        imitation_loss(torch.zeros(2, K), torch.zeros(2, K, N, 3), torch.zeros(2, N, 3), anchors=torch.zeros(3, N, 3))
    with pytest.raises(ValueError, match="points"):
        expert_matched_index(torch.zeros(K, N, 3), torch.zeros(2, N + 1, 3))


# -------------------------------------------------------------------------------------------- vocabulary
def three_groups(per: int = 30, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    t = np.arange(1, N + 1)[:, None]
    centres = np.stack([np.concatenate([v * t, c * t, np.zeros_like(t)], -1)
                        for v, c in ((2.0, 0.0), (8.0, 0.0), (5.0, 1.0))]).astype(np.float32)  # (3, n, 3)
    futures = np.concatenate([c + rng.normal(0, 0.05, (per, N, 3)) for c in centres]).astype(np.float32)
    return futures, centres


def test_kmeans_shape_determinism_and_recovers_clusters():
    futures, centres = three_groups()
    a = cluster_trajectories(futures, k=3, seed=7)
    b = cluster_trajectories(futures, k=3, seed=7)
    assert a.shape == (3, N, 3) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    # sorted by final x: the 2 m/s, the 5 m/s and the 8 m/s group
    np.testing.assert_allclose(a, centres[[0, 2, 1]], atol=0.05)
    with pytest.raises(ValueError, match="k=200"):
        cluster_trajectories(futures, k=200)
    with pytest.raises(ValueError, match=r"\[N, n, 3\]"):
        cluster_trajectories(futures[..., :2], k=3)


def test_vocabulary_round_trip_and_mismatch_errors(tmp_path):
    anchors = cluster_trajectories(three_groups()[0], k=3)
    path = save_vocabulary(tmp_path / "v.npz", anchors, frame_rate=12.0, source="test", seed=0, n_init=4)
    vocab = load_vocabulary(path, frame_rate=12.0, horizon_frames=N, k=3)
    assert vocab.k == 3 and vocab.horizon_frames == N and vocab.source == "test"
    torch.testing.assert_close(vocab.anchors, torch.from_numpy(anchors))
    with pytest.raises(VocabularyError, match="frame_rate is 12.0 Hz but the data runs at 10.0 Hz"):
        load_vocabulary(path, frame_rate=10.0, horizon_frames=N)
    with pytest.raises(VocabularyError, match=f"horizon is {N} frames but the data's future has 36"):
        load_vocabulary(path, frame_rate=12.0, horizon_frames=36)
    with pytest.raises(VocabularyError, match="K is 3 but the planner has 64"):
        load_vocabulary(path, frame_rate=12.0, horizon_frames=N, k=64)
    with pytest.raises(VocabularyError, match="does not exist"):
        load_vocabulary(tmp_path / "missing.npz", frame_rate=12.0, horizon_frames=N)


def test_vocabulary_cli_builds_from_a_dataset_folder(tmp_path, capsys):
    data = tmp_path / "scenes"
    for i, (split, w) in enumerate([("train", 0.0), ("train", 0.2), ("train", -0.2), ("val", 0.1)]):
        write_scene(arc_scene(f"s{i}", split, T=60, yaw_rate=w if w else 1e-6), data / f"s{i}.npz")
    write_index(data)
    out = tmp_path / "vocab.npz"
    assert main(["build", "--data", str(data), "--k", "3", "--out", str(out), "--seed", "1"]) == 0
    vocab = load_vocabulary(out, frame_rate=12.0, horizon_frames=36, k=3)
    assert vocab.anchors.shape == (3, 36, 3) and vocab.seed == 1
    # three arcs give one anchor each: right, left (equal final x, ordered by y), then straight (farthest x)
    final = vocab.anchors[:, -1]
    assert final[0, 1] < -1.0 and final[1, 1] > 1.0 and abs(final[2, 1]) < 0.1
    assert final[0, 0] == pytest.approx(final[1, 0].item(), abs=1e-3) and final[2, 0] > final[0, 0]
    assert "K=3" in capsys.readouterr().out


# ---------------------------------------------------------------------------------------------- planners
def test_camera_planner_contract_and_zero_initial_offsets():
    planner = CameraPlanner(num_anchors=K, horizon=N, history_frames=2, channels=(8, 8), hidden_dim=16)
    with pytest.raises(ValueError, match="vocabulary is not set"):
        planner(observation())
    anchors = random_anchors()
    planner.set_vocabulary(anchors)
    out = planner(observation())
    assert out.trajectories.shape == (3, K, N, 3) and out.logits.shape == (3, K)
    wrapped = torch.cat([anchors[..., :2], torch.remainder(anchors[..., 2:] + math.pi, 2 * math.pi) - math.pi], -1)
    torch.testing.assert_close(out.trajectories, wrapped.expand(3, K, N, 3))  # offsets start at zero
    assert out.best().shape == (3, N, 3)
    with pytest.raises(ValueError, match="shape"):
        planner.set_vocabulary(torch.zeros(K + 1, N, 3))
    with pytest.raises(ValueError, match="obs.frames"):
        planner(observation(t_h=3))


def test_camera_planner_heads_match_a_direct_computation():
    """Logits = linear score - ADE(path, anchor) / tau; offsets from anchor_input(anchor - (path, 0)) per pair."""
    planner = CameraPlanner(num_anchors=K, horizon=N, history_frames=2, channels=(8, 8), hidden_dim=16,
                            temperature=0.5).double()
    anchors = random_anchors().double()
    planner.set_vocabulary(anchors)
    with torch.no_grad():
        for p in planner.parameters():
            p.copy_(torch.randn_like(p) * 0.3)  # non-zero offsets and a non-trivial prior
    obs = observation()
    obs.frames, obs.speed, obs.acceleration = obs.frames.double(), obs.speed.double(), obs.acceleration.double()
    scenes = []
    planner.fusion.register_forward_hook(lambda module, args, out: scenes.append(out))
    with torch.no_grad():
        out = planner(obs)
        scene = scenes[0]
        for b in range(3):
            path = planner.path_head(scene[b]).view(N, 2)
            tau = planner.log_temperature.exp()
            for k in range(K):
                ade = sum(math.dist(anchors[k, i, :2].tolist(), path[i].tolist()) for i in range(N)) / N
                logit = planner.classification_head(scene[b])[k] - ade / tau
                assert out.logits[b, k].item() == pytest.approx(logit.item(), rel=1e-9, abs=1e-9)
                relative = anchors[k].clone()
                relative[:, :2] -= path
                query = planner.query(torch.nn.functional.gelu(planner.query_norm(
                    scene[b] + planner.anchor_encoder(planner.anchor_input(relative.flatten())))))
                want = anchors[k] + planner.regression_head(query).view(N, 3)
                want[:, 2] = torch.remainder(want[:, 2] + math.pi, 2 * math.pi) - math.pi
                torch.testing.assert_close(out.trajectories[b, k], want, rtol=1e-9, atol=1e-9)


def test_head_and_backbone_groups_partition_and_both_train():
    planner = CameraPlanner(num_anchors=K, horizon=N, history_frames=2, channels=(8, 8), hidden_dim=16)
    planner.set_vocabulary(random_anchors())
    head, backbone = planner.head_parameters(), planner.backbone_parameters()
    assert {id(p) for p in head} | {id(p) for p in backbone} == {id(p) for p in planner.parameters()}
    assert not {id(p) for p in head} & {id(p) for p in backbone}
    heads = (planner.classification_head, planner.path_head, planner.regression_head)
    assert {id(p) for p in head} == {id(p) for m in heads for p in m.parameters()} | {id(planner.log_temperature)}
    groups = parameter_groups(planner, lr=1e-2, backbone_lr_scale=0.1)
    assert [g["lr"] for g in groups] == [1e-2, pytest.approx(1e-3)]
    before = [p.detach().clone() for p in (planner.regression_head.weight, planner.image_encoder[0].weight)]
    opt = torch.optim.AdamW(groups)
    obs = observation()
    for _ in range(2):
        out = planner(obs)
        loss, _ = imitation_loss(out.logits, out.trajectories, obs.future, anchors=planner.vocabulary)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = (planner.regression_head.weight, planner.image_encoder[0].weight)
    assert all(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


def test_constant_velocity_planner_hand_numbers():
    cv = ConstantVelocityPlanner(horizon=3, frame_rate=2.0)
    out = cv(SimpleNamespace(speed=torch.tensor([4.0, 0.0])))
    expected = torch.tensor([[[2.0, 0, 0], [4.0, 0, 0], [6.0, 0, 0]], [[0.0, 0, 0]] * 3])
    torch.testing.assert_close(out.trajectories[:, 0], expected)
    assert out.logits.shape == (2, 1) and cv.head_parameters() == [] and cv.backbone_parameters() == []


def test_planner_config_holds_only_its_own_init_args():
    """A planner built inside another module's __init__ must not record that module's arguments."""
    module = PlannerPretrainModule(CameraPlanner(num_anchors=K, horizon=N, hidden_dim=16), lr=3e-3)
    assert dict(module.baseline.hparams) == {"horizon": N, "frame_rate": 12.0}
    config = module.planner.config()
    assert config["class_path"] == "roxdrive.planner.CameraPlanner"
    assert config["init_args"]["num_anchors"] == K and "lr" not in config["init_args"]
    rebuilt = build_from_config(config)
    assert {k: tuple(v) if isinstance(v, list) else v for k, v in dict(rebuilt.hparams).items()} == config["init_args"]


class TinyModule(nn.Module):
    """A user planner: status MLP -> per-anchor scores and offsets (tuple or dict output)."""

    def __init__(self, num_anchors: int = K, horizon: int = N, hidden: int = 8, as_dict: bool = False):
        super().__init__()
        self.body = nn.Sequential(nn.Linear(2, hidden), nn.ReLU())
        self.score = nn.Linear(hidden, num_anchors)
        self.offset = nn.Linear(hidden, num_anchors * horizon * 3)
        self.k, self.n, self.as_dict = num_anchors, horizon, as_dict

    def forward(self, obs):
        h = self.body(torch.stack([obs.speed, obs.acceleration], -1))
        logits, offsets = self.score(h), self.offset(h).view(-1, self.k, self.n, 3)
        return {"logits": logits, "offsets": offsets} if self.as_dict else (logits, offsets)


def build_from_config(config: dict) -> Planner:
    parser = ArgumentParser(exit_on_error=False)
    parser.add_subclass_arguments(Planner, "planner", fail_untyped=False)
    return parser.instantiate_classes(parser.parse_object({"planner": config})).planner


@pytest.mark.parametrize("as_dict", [False, True])
def test_module_planner_from_a_class_path_config(as_dict):
    planner = build_from_config({
        "class_path": "roxdrive.planner.ModulePlanner",
        "init_args": {"num_anchors": K, "horizon": N, "head_modules": ["score", "offset"],
                      "module": {"class_path": "test_planner.TinyModule", "init_args": {"as_dict": as_dict}}}})
    assert isinstance(planner, ModulePlanner) and isinstance(planner.module, TinyModule)
    anchors = random_anchors()
    planner.set_vocabulary(anchors)
    obs = observation()
    out = planner(obs)
    raw = planner.module(obs)
    logits, offsets = (raw["logits"], raw["offsets"]) if as_dict else raw
    torch.testing.assert_close(out.logits, logits)
    torch.testing.assert_close(out.trajectories, planner.refine(offsets))
    torch.testing.assert_close(out.trajectories[..., :2], anchors[None, ..., :2] + offsets[..., :2])
    head = {id(p) for p in planner.head_parameters()}
    assert head == {id(p) for m in (planner.module.score, planner.module.offset) for p in m.parameters()}
    assert {id(p) for p in planner.backbone_parameters()} == {id(p) for p in planner.module.body.parameters()}
    assert planner.config() is None  # the wrapped module's arguments live in the config, not the planner


def test_module_planner_errors_name_the_problem():
    with pytest.raises(ValueError, match=r"head_modules \['head'\] are not submodules"):
        ModulePlanner(TinyModule(), K, N, head_modules=["head"])
    with pytest.raises(ValueError, match="has no head_parameters"):
        ModulePlanner(TinyModule(), K, N)
    wrong = ModulePlanner(TinyModule(num_anchors=K + 1), K, N, head_modules=["score"])
    wrong.set_vocabulary(random_anchors())
    with pytest.raises(ValueError, match="expected"):
        wrong(observation())
    with pytest.raises(ValueError, match="PlannerOutput.logits"):
        PlannerOutput(torch.zeros(2, K, N, 3), torch.zeros(2, K + 1))


# ------------------------------------------------------------------------------------ checkpoint loading
def fake_checkpoint(tmp_path, planner: Planner, config) -> str:
    module = PlannerPretrainModule(planner, log_baseline=False)
    vocab = Vocabulary(anchors=planner.vocabulary.clone(), frame_rate=12.0, horizon_frames=N, source="test", k=K,
                       seed=0)
    ckpt = {"state_dict": module.state_dict()}
    stamp(ckpt, "pretrain", **planner_meta(planner, vocab, config, state_prefix="planner."))
    path = tmp_path / "last.ckpt"
    torch.save(ckpt, path)
    return str(path)


def test_load_planner_round_trip_and_mismatched_vocabularies(tmp_path):
    planner = CameraPlanner(num_anchors=K, horizon=N, history_frames=2, channels=(8, 8), hidden_dim=16)
    planner.set_vocabulary(random_anchors())
    with torch.no_grad():
        planner.regression_head.bias.add_(0.5)  # trained-looking weights
    path = fake_checkpoint(tmp_path, planner, planner.config())
    loaded = load_planner(path)
    obs = observation()
    torch.testing.assert_close(loaded(obs).trajectories, planner(obs).trajectories)
    torch.testing.assert_close(loaded.vocabulary, planner.vocabulary)
    # the RL config's vocabulary file must be the checkpoint's
    other = save_vocabulary(tmp_path / "other.npz", random_anchors(seed=9).numpy(), 12.0, "test", 0, 1)
    with pytest.raises(VocabularyError, match="trained on another vocabulary"):
        load_planner(path, vocabulary=other)
    with pytest.raises(VocabularyError, match="vocabulary is at 12.0 Hz but the data runs at 10.0 Hz"):
        load_planner(path, frame_rate=10.0)
    with pytest.raises(VocabularyError, match="expects"):
        load_planner(path, planner=CameraPlanner(num_anchors=K + 1, horizon=N, history_frames=2, channels=(8, 8),
                                                 hidden_dim=16))
    # a planner built in Python without a serializable config needs planner=
    module_path = fake_checkpoint(tmp_path, ModulePlanner(TinyModule(), K, N, head_modules=["score"]), None)
    with pytest.raises(CheckpointError, match="pass planner="):
        load_planner(module_path)


def test_wrong_stage_or_missing_checkpoint_is_a_clear_error(tmp_path):
    planner = CameraPlanner(num_anchors=K, horizon=N, history_frames=2, channels=(8, 8), hidden_dim=16)
    planner.set_vocabulary(random_anchors())
    ckpt = {"state_dict": {f"planner.{k}": v for k, v in planner.state_dict().items()}}
    stamp(ckpt, "avfe")
    path = tmp_path / "avfe.ckpt"
    torch.save(ckpt, path)
    with pytest.raises(CheckpointError, match=r"written by stage 'avfe'.*python train.py fit --config configs/pretrain"):
        load_planner(path)
    with pytest.raises(CheckpointError, match=r"does not exist; produce it with `python train.py fit --config "
                                              r"configs/pretrain.yaml`"):
        load_planner(tmp_path / "missing.ckpt")
    unstamped = tmp_path / "plain.ckpt"
    torch.save({"state_dict": ckpt["state_dict"]}, unstamped)
    with pytest.raises(CheckpointError, match="written by stage None"):
        load_planner(unstamped)
    # a pretrain stamp without the planner metadata (not written by PlannerPretrainModule) is refused too
    bare = {"state_dict": ckpt["state_dict"]}
    stamp(bare, "pretrain")
    torch.save(bare, tmp_path / "bare.ckpt")
    with pytest.raises(CheckpointError, match="no planner metadata"):
        load_planner(tmp_path / "bare.ckpt")


# -------------------------------------------------------------------------------------- a short training run
@pytest.fixture()
def one_thread():
    """Tiny models gain nothing from intra-op threads, and on shared cores they oversubscribe."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_short_pretraining_beats_constant_velocity_and_round_trips(tmp_path, one_thread):
    generate_dataset(tmp_path / "data", num_scenes=16, seed=0, split_fractions=(0.75, 0.25, 0.0))
    pl.seed_everything(0)
    dm = DrivingDataModule(source="scenes", root=str(tmp_path / "data"), task="imitation", batch_size=16,
                           num_workers=0, image_height=16, image_width=32, history_frames=1, window_stride=12,
                           scene_cache=16, cache_frames=True)
    planner = CameraPlanner(num_anchors=32, history_frames=1, channels=(8, 16), hidden_dim=64, status_frequencies=2)
    module = PlannerPretrainModule(planner, vocabulary=str(tmp_path / "vocab.npz"), lr=1e-2, kmeans_n_init=1)
    trainer = pl.Trainer(max_epochs=40, accelerator="cpu", logger=False, enable_checkpointing=False,
                         enable_progress_bar=False, enable_model_summary=False, num_sanity_val_steps=0,
                         check_val_every_n_epoch=40)
    trainer.fit(module, dm)
    metrics = {k: v.item() for k, v in trainer.callback_metrics.items()}
    # the vocabulary was built from the training split on first use: K anchors at the data rate and horizon
    vocab = load_vocabulary(tmp_path / "vocab.npz", frame_rate=12.0, horizon_frames=36, k=32)
    torch.testing.assert_close(planner.vocabulary, vocab.anchors)
    # on the held-out scenes the trained planner beats driving straight at the current speed, at every horizon
    for t in ("1s", "2s", "3s"):
        assert metrics[f"val/l2_{t}"] < 0.9 * metrics[f"val/cv_l2_{t}"], (t, metrics)
    assert metrics["val/ade"] < metrics["val/cv_ade"]
    # the stamped checkpoint rebuilds the same planner from its stored class_path config
    path = tmp_path / "last.ckpt"
    trainer.save_checkpoint(path)
    loaded = load_planner(path, frame_rate=12.0)
    batch = next(iter(dm.val_dataloader()))
    planner.eval()
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch).trajectories, planner(batch).trajectories)
        torch.testing.assert_close(loaded(batch).logits, planner(batch).logits)


def test_same_anchors_tolerates_float_noise_only():
    anchors = torch.zeros(2, 3, 3)
    assert same_anchors(anchors, anchors + 5e-5)  # k-means float noise (~2e-6 m measured) is the same vocabulary
    assert not same_anchors(anchors, anchors + 2e-4)
    assert not same_anchors(anchors, torch.zeros(3, 3, 3)) and not same_anchors(None, anchors)
