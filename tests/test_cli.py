"""train.py: config lookup, help, and every shipped YAML parsed against the code and instantiated (configs cannot
drift, and their construction-time checks run)."""

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest
from lightning.pytorch import LightningDataModule, LightningModule

import train

REPO = Path(__file__).resolve().parents[1]
RESNET50_FEATURES = 2048  # torchvision resnet50 with its fc head removed
STAGE_CONFIGS = sorted(p for p in (REPO / "configs").rglob("*.yaml")
                       if p.parent.name not in ("data", "trainer"))
#: the stage configs whose AVFE backbone is a named torchvision / timm model (the ``vision`` extra, and ImageNet
#: weights from the network): instantiated by ``test_named_backbone_config_builds_with_the_backbone_overridden``
NAMED_BACKBONE = [p for p in STAGE_CONFIGS if "backbone: torchvision:" in p.read_text()
                  or "backbone: timm:" in p.read_text()]
FRAGMENTS = sorted(p for p in (REPO / "configs").rglob("*.yaml") if p.parent.name in ("data", "trainer"))


def test_bare_config_names_resolve_to_configs_folder(tmp_path, monkeypatch):
    cfg = tmp_path / "configs"
    cfg.mkdir()
    (cfg / "avfe.yaml").write_text("{}")
    monkeypatch.chdir(tmp_path / "..")
    out = train.resolve_config_args(["fit", "--config", "avfe.yaml", "--config=avfe", "--trainer.max_steps", "3"],
                                    config_dir=cfg)
    assert out == ["fit", "--config", str(cfg / "avfe.yaml"), f"--config={cfg / 'avfe.yaml'}",
                   "--trainer.max_steps", "3"]
    # an existing file in the working directory wins; an unknown name is left for the CLI to report
    local = tmp_path / "local.yaml"
    local.write_text("{}")
    assert train.resolve_config_args(["--config", str(local), "--config", "nope.yaml"], config_dir=cfg) == [
        "--config", str(local), "--config", "nope.yaml"]


@pytest.mark.parametrize("args", [["--help"], ["fit", "--help"]])
def test_help(args):
    res = subprocess.run([sys.executable, str(REPO / "train.py"), *args], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "configs/" in res.stdout


@pytest.mark.parametrize("config", STAGE_CONFIGS, ids=lambda p: str(p.relative_to(REPO / "configs")))
def test_every_stage_config_parses(config, capsys):
    subcommand = "test" if config.stem.startswith("eval") else "fit"
    with pytest.raises(SystemExit) as exit_info:
        train.main([subcommand, "--config", str(config), "--print_config"])
    assert exit_info.value.code in (0, None)
    printed = capsys.readouterr().out
    assert "class_path" in printed and "seed_everything" in printed


@pytest.mark.parametrize("fragment", FRAGMENTS, ids=lambda p: str(p.relative_to(REPO / "configs")))
def test_every_fragment_composes_with_a_stage_config(fragment, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train.main(["fit", "--config", "avfe.yaml", "--config", str(fragment), "--print_config"])
    assert exit_info.value.code in (0, None)
    assert "DrivingDataModule" in capsys.readouterr().out


def test_default_threads_leave_two_cores_to_the_data_workers():
    from train import default_threads

    assert [default_threads(n) for n in (None, 1, 2, 3, 16)] == [1, 1, 1, 1, 14]


def stage_fixtures(root: Path) -> dict[str, str]:
    """A tiny planner checkpoint and its vocabulary file, for the configs' run-output paths."""
    from grpo_world import anchors, planner_checkpoint

    from roxdrive.vocabulary import save_vocabulary

    vocabulary = save_vocabulary(root / "vocabulary.npz", anchors().numpy(), 12.0, "test", 0, 1)
    return {"planner": planner_checkpoint(root / "pretrain.ckpt"), "vocabulary": str(vocabulary)}


@pytest.mark.parametrize("config", [c for c in STAGE_CONFIGS if c not in NAMED_BACKBONE],
                         ids=lambda p: str(p.relative_to(REPO / "configs")))
def test_every_stage_config_builds_model_data_and_trainer(config, tmp_path, monkeypatch, request):
    """Every stage config is instantiated as ``train.py`` would (no fit), so its construction-time checks run.
    Run outputs the config reads (planner checkpoints, vocabularies) point at tiny fixtures, a VLA planner's
    downloaded model directory at a tiny random-weight model of its family (tests/vla_models.py), and the trainer
    runs on one CPU (a named image backbone: the next test)."""
    import yaml

    text = config.read_text()
    fixtures = stage_fixtures(tmp_path)
    monkeypatch.chdir(tmp_path)
    model = yaml.safe_load(text)["model"].get("init_args", {})
    overrides = ["--trainer.accelerator", "cpu", "--trainer.devices", "1", "--trainer.strategy", "auto"]
    planner = model.get("planner")
    if isinstance(planner, dict) and planner.get("class_path") == "roxdrive.vla.VLAPlanner":
        pytest.importorskip("transformers")
        pytest.importorskip("peft")
        from vla_models import build

        overrides += ["--model.init_args.planner.init_args.model_name_or_path",
                      str(build("qwen3_vl", tmp_path / "vla_model"))]
    if "roxdrive.ray_world_model.RayWorldModel" in text:  # the session's local Ray, small actors
        request.getfixturevalue("ray_session")
        overrides += ["--model.init_args.world_model.init_args.num_cpus", "0.1"]
    for key in ("planner_checkpoint", "planner", "reference"):
        if isinstance(model.get(key), str):  # a checkpoint path (the pretrain stage's planner is a class)
            overrides += [f"--model.init_args.{key}", fixtures["planner"]]
    if "vocabulary" in model and "planner_checkpoint" in model:
        overrides += ["--model.init_args.vocabulary", fixtures["vocabulary"]]
    cli = train.main(["--config", str(config), *overrides], run=False)
    assert isinstance(cli.model, LightningModule) and isinstance(cli.datamodule, LightningDataModule)
    assert any(type(c).__name__ == "StageTimer" for c in cli.trainer.callbacks)
    shutdown = getattr(getattr(cli.model, "world_model", None), "shutdown", None)
    if shutdown is not None:  # a RayWorldModel's actors
        shutdown()


@pytest.mark.parametrize("config", NAMED_BACKBONE, ids=lambda p: str(p.relative_to(REPO / "configs")))
def test_named_backbone_config_builds_with_the_backbone_overridden(config, tmp_path, monkeypatch):
    """``configs/nuscenes/avfe.yaml`` built as ``train.py`` builds it, its whole class graph (AVFE module, velocity
    field, DataModule, trainer, callbacks, logger) from the file, with one command-line override: the named
    ImageNet backbone (``torchvision:resnet50``, ``pretrained: true``) becomes a ``roxdrive.avfe.ConvEncoder`` of
    the same feature width (2048), so every layer after it has the config's shape.

    Why not the real backbone: the ``vision`` extra cannot be installed beside CI's CPU torch (2.13.0). The only
    torchvision release for torch 2.13.0 on the package index (0.28.0) is a CUDA 13.0 build whose compiled
    operators do not load against the CPU torch (``import torchvision`` fails: "operator torchvision::nms does not
    exist"); later releases require torch 2.14 (which pulls a CUDA torch), and timm imports torchvision. The
    pretrained weights would also need the network. Without the package, the named backbone's error is checked."""
    import yaml

    from roxdrive import avfe

    text = config.read_text()
    field = yaml.safe_load(text)["model"]["init_args"]["velocity_field"]["init_args"]
    library = field["backbone"].partition(":")[0]
    assert NAMED_BACKBONE and library in ("torchvision", "timm")
    if importlib.util.find_spec(library) is None:
        with pytest.raises(ImportError, match=r"pip install roxdrive\[vision\]"):
            avfe.InverseDynamicsVelocityField(backbone=field["backbone"], pretrained=False)
    stand_in = {"class_path": "roxdrive.avfe.ConvEncoder",
                "init_args": {"in_channels": 3, "channels": [8, 16], "out_dim": RESNET50_FEATURES}}
    monkeypatch.chdir(tmp_path)
    cli = train.main(["--config", str(config), "--trainer.accelerator", "cpu", "--trainer.devices", "1",
                      "--trainer.strategy", "auto", "--model.init_args.velocity_field.init_args.backbone",
                      json.dumps(stand_in)], run=False)
    assert isinstance(cli.model, LightningModule) and isinstance(cli.datamodule, LightningDataModule)
    velocity_field = cli.model.avfe.model
    assert isinstance(velocity_field.frame_encoder, avfe.ConvEncoder)
    assert velocity_field.fuse[0].in_features == 3 * RESNET50_FEATURES + field["d_model"]  # the ResNet-50 width
    assert {k: velocity_field.config[k] for k in ("d_model", "num_layers", "num_heads", "ff_mult", "dropout")} == {
        k: field[k] for k in ("d_model", "num_layers", "num_heads", "ff_mult", "dropout")}
    assert cli.datamodule.window_frames == 73 and cli.datamodule.source == "nuscenes"
    assert any(type(c).__name__ == "StageTimer" for c in cli.trainer.callbacks)
