"""train.py: config lookup, help, and every shipped YAML parsed against the code (configs cannot drift)."""

import subprocess
import sys
from pathlib import Path

import pytest

import train

REPO = Path(__file__).resolve().parents[1]
STAGE_CONFIGS = sorted(p for p in (REPO / "configs").rglob("*.yaml")
                       if p.parent.name not in ("data", "trainer"))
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
