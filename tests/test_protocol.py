"""The benchmark protocol (docs/grpo.md): the shipped development and test sets, held-out folders that must be the
config's, no training path that draws a held-out generator seed, and a default chain that is deterministic for a
given thread count."""

import importlib.util
from pathlib import Path

import pytest
import torch
import yaml
from roxdrive.datamodules import DrivingDataModule

import train
from roxdrive.checkpoints import weights_hash
from roxdrive.scenes import SceneError
from roxdrive.scenes.synthetic import HELD_OUT_SEEDS
from roxdrive.vocabulary import build_from_datamodule

REPO = Path(__file__).resolve().parents[1]
TRAINING_CONFIGS = ("pretrain.yaml", "avfe.yaml", "grpo.yaml", "grpo_paper.yaml")


def synthetic(root: Path, seed: int, scenes: int, fractions=(0.5, 0.5, 0.0), **kw) -> DrivingDataModule:
    """A small embedded dataset (20 s scenes, the generator's shortest) at ``root``."""
    kw.setdefault("num_workers", 0)
    return DrivingDataModule(source="synthetic", root=str(root), synthetic_seed=seed, synthetic_scenes=scenes,
                             synthetic_duration_s=20.0, synthetic_split_fractions=fractions, image_height=16,
                             image_width=32, **kw)


def test_the_shipped_sets_are_time_disjoint_episodes_of_their_own_seeds():
    for name, seed in (("eval.yaml", 1), ("eval_test.yaml", 2)):
        config = yaml.safe_load((REPO / "configs" / name).read_text())
        data, model = config["data"]["init_args"], config["model"]["init_args"]
        assert data["synthetic_seed"] == seed and data["synthetic_scenes"] >= 200
        assert data["synthetic_split_fractions"] == [0.0, 0.0, 1.0] and seed in HELD_OUT_SEEDS
        assert model["reference"] == "runs/pretrain/checkpoints/last.ckpt"
        first = 2 * 4  # a test scene's window starts after its history of 3 frames, 4 apart
        starts = [first + k * model["episode_stride"] for k in range(model["episodes_per_scene"])]
        assert starts == [8, 98, 188]
        span = 4 * 12  # the embedded preset: 4 steps x 12 frames
        assert all(b - a >= span for a, b in zip(starts[:-1], starts[1:], strict=True)) and starts[-1] + span <= 20 * 12 - 1
    dev, test = (yaml.safe_load((REPO / "configs" / n).read_text())["data"]["init_args"]["root"]
                 for n in ("eval.yaml", "eval_test.yaml"))
    assert dev != test
    for name in TRAINING_CONFIGS:  # every training config draws the training seed
        data = yaml.safe_load((REPO / "configs" / name).read_text())["data"]["init_args"]
        assert data.get("synthetic_seed", 0) not in HELD_OUT_SEEDS, name


def test_a_held_out_folder_must_hold_the_configs_scenes(tmp_path):
    root = tmp_path / "dev"
    synthetic(root, 1, 3, (0.0, 0.0, 1.0)).setup("test")  # generated on first use
    assert len(list((root / "scenes").glob("*.npz"))) == 3
    synthetic(root, 1, 3, (0.0, 0.0, 1.0)).setup("test")  # the same config reads it back
    with pytest.raises(SceneError, match="holds 3 scenes, the config asks for 4"):
        synthetic(root, 1, 4, (0.0, 0.0, 1.0)).setup("test")
    with pytest.raises(SceneError, match=r"synthetic_seed.*generator seed\(s\) \[1\], the config asks for seed 2"):
        synthetic(root, 2, 3, (0.0, 0.0, 1.0)).setup("test")
    with pytest.raises(SceneError, match="split differs from the config's synthetic_split_fractions"):
        synthetic(root, 1, 3, (0.8, 0.1, 0.1)).setup("test")


@pytest.mark.parametrize("seed", sorted(HELD_OUT_SEEDS))
def test_no_training_path_draws_a_held_out_seed(tmp_path, seed):
    root = tmp_path / f"seed{seed}"
    paths = {
        "pretraining": lambda: synthetic(root, seed, 2, task="imitation").train_dataloader(),
        "AVFE": lambda: synthetic(root, seed, 2, task="inverse_dynamics").train_dataloader(),
        "AVFE token statistics": lambda: synthetic(root, seed, 2, task="inverse_dynamics").token_statistics(),
        "GRPO mining candidates": lambda: synthetic(root, seed, 2, task="closed_loop").train_dataloader(),
        "GRPO stream": lambda: synthetic(root, seed, 2, task="closed_loop", train_stream=True).train_dataloader(),
        "validation": lambda: synthetic(root, seed, 2, task="closed_loop").val_dataloader(),
        "vocabulary": lambda: build_from_datamodule(synthetic(root, seed, 2, task="imitation"), 2, tmp_path / "v.npz"),
    }
    for path, draw in paths.items():
        with pytest.raises(SceneError, match=f"seed {seed} is the held-out"):
            draw()
            pytest.fail(f"{path} drew held-out seed {seed}")
    # the held-out split itself is what the evaluation reads
    held_out = synthetic(tmp_path / "eval", seed, 2, (0.0, 0.0, 1.0), task="closed_loop")
    held_out.setup("test")
    assert len(held_out.test_dataloader().dataset) == 2


def pretrain_weights(tmp_path: Path, seed: int) -> str:
    """The weights hash after 3 pretraining updates of ``configs/pretrain.yaml`` on a tiny embedded dataset."""
    cli = train.main(["--config", str(REPO / "configs/pretrain.yaml"), "--seed_everything", str(seed),
                      "--data.init_args.root", str(tmp_path / "data"), "--data.init_args.synthetic_scenes", "4",
                      "--data.init_args.num_workers", "1",
                      "--data.init_args.synthetic_split_fractions", "[0.5, 0.5, 0.0]",
                      "--model.init_args.planner.init_args.num_anchors", "8",
                      "--model.init_args.vocabulary", str(tmp_path / "vocabulary.npz"),
                      "--trainer.max_steps", "3", "--trainer.logger", "false", "--trainer.callbacks", "[]",
                      "--trainer.enable_checkpointing", "false", "--trainer.limit_val_batches", "0",
                      "--trainer.enable_progress_bar", "false"], run=False)
    cli.trainer.fit(cli.model, cli.datamodule)
    return weights_hash(cli.model.planner)


def test_the_pretraining_chain_is_deterministic_for_a_thread_count(tmp_path):
    first = pretrain_weights(tmp_path, 0)
    threads = torch.get_num_threads()  # train.main sets it (train.default_threads, or OMP_NUM_THREADS)
    assert pretrain_weights(tmp_path, 0) == first  # the same seed and thread count: bit-identical weights
    assert torch.get_num_threads() == threads
    assert pretrain_weights(tmp_path, 1) != first  # and the comparison can tell two runs apart


def load_benchmark(name: str):
    spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_grpo_gain_sets_every_seed_and_finds_the_checkpoints_along_training(tmp_path):
    grpo_gain = load_benchmark("grpo_gain")
    base = yaml.safe_load((REPO / "configs/grpo.yaml").read_text())
    config = grpo_gain.seed_config(base, tmp_path / "seed2", 2)
    model = config["model"]["init_args"]
    assert config["seed_everything"] == 2 and model["seed"] == 2 and model["world_model"]["init_args"]["seed"] == 2
    assert config["trainer"]["callbacks"][0]["init_args"]["dirpath"] == str(tmp_path / "seed2" / "checkpoints")
    assert config["trainer"]["logger"]["init_args"]["save_dir"] == str(tmp_path / "seed2")
    assert "seed" not in base["model"]["init_args"]  # the shipped config is untouched
    folder = tmp_path / "checkpoints"
    folder.mkdir()
    for name in ("epoch=0-step=40.ckpt", "epoch=0-step=20.ckpt", "last.ckpt", "epoch=0-step=60.ckpt"):
        (folder / name).write_bytes(b"")
    assert [u for u, _ in grpo_gain.checkpoints_along(folder)] == [20, 40, 60]


def test_baseline_spread_runs_write_into_their_own_folders(tmp_path):
    spread = load_benchmark("baseline_spread")
    override = spread.run_override(tmp_path / "pretrain_s1_t2", "runs/pretrain/vocabulary.npz")
    assert override["model"]["init_args"]["vocabulary"] == "runs/pretrain/vocabulary.npz"
    (checkpoint,) = override["trainer"]["callbacks"]
    assert checkpoint["init_args"]["dirpath"] == str(tmp_path / "pretrain_s1_t2" / "checkpoints")
    assert override["trainer"]["logger"]["init_args"]["save_dir"] == str(tmp_path / "pretrain_s1_t2")
