"""Errors a person can read: the root project error of a chain, the argument it names, and every CLI's
``error: <message>`` first line with exit status 2 (``--debug`` / ``ROXDRIVE_DEBUG=1``: the traceback)."""

import os
import subprocess
import sys
from pathlib import Path

from grpo_world import avfe_checkpoint

from roxdrive.checkpoints import CheckpointError, load_stage_checkpoint
from roxdrive.errors import blame, exception_chain, project_error

REPO = Path(__file__).resolve().parents[1]


def _wrapped() -> Exception:
    """A project error wrapped the way jsonargparse does: raised ``from`` it, then handled inside another."""
    try:
        try:
            load_stage_checkpoint("no/such.ckpt", "avfe")  # raised inside roxdrive.checkpoints
        except CheckpointError as err:
            raise ValueError("Does not validate against any of the Union subtypes") from err
    except ValueError:
        try:
            raise TypeError("outer")
        except TypeError as outer:
            return outer


def test_root_project_error_through_cause_and_context():
    outer = _wrapped()
    chain = exception_chain(outer)
    assert [type(e).__name__ for e in chain] == ["TypeError", "ValueError", "CheckpointError"]
    assert isinstance(project_error(outer), CheckpointError) and "no/such.ckpt" in str(project_error(outer))
    try:
        int("not a number")  # a ValueError raised outside the project's packages is not a project error
    except ValueError as err:
        assert project_error(RuntimeError("wrap")) is None and project_error(err) is None


def test_blame_names_the_argument():
    options = {"--data.init_args.batch_size": -3, "--data.init_args.root": "data/synthetic",
               "--model.init_args.k": 3, "--model.init_args.planner_checkpoint": "runs/avfe/checkpoints/last.ckpt",
               "--trainer.accelerator": "cpu"}
    assert blame("DrivingDataModule: batch_size=-3: must be >= 1", options) == "--data.init_args.batch_size -3"
    assert blame("checkpoint runs/avfe/checkpoints/last.ckpt was written by stage 'avfe'", options) == (
        "--model.init_args.planner_checkpoint runs/avfe/checkpoints/last.ckpt")
    assert blame("seek=3 is not k=3's business", {"--model.init_args.k": 4}) is None
    assert blame("something else", options) is None
    assert blame("dir /x/y: no scenes", {"dir": "/x/y"}) == "dir=/x/y"


def run(args: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess:
    full_env = {k: v for k, v in os.environ.items() if k != "ROXDRIVE_DEBUG"} | {"WANDB_MODE": "offline", **env}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=full_env, capture_output=True, text=True, timeout=300)


def assert_readable(res: subprocess.CompletedProcess, message: str, argument: str | None = None) -> None:
    lines = res.stderr.splitlines()
    assert res.returncode == 2, res.stderr[-3000:]
    assert lines[0] == f"error: {message}", res.stderr[-3000:]
    assert "Traceback" not in res.stderr and len(lines) <= 3
    if argument is not None:
        assert lines[1] == f"  argument: {argument}"


def test_train_py_bad_argument(tmp_path):
    res = run([str(REPO / "train.py"), "fit", "--config", "avfe", "--data.init_args.batch_size", "-3"], tmp_path)
    assert_readable(res, "DrivingDataModule: batch_size=-3: must be >= 1", "--data.init_args.batch_size -3")


def test_train_py_wrong_stage_checkpoint_and_debug(tmp_path):
    avfe = avfe_checkpoint(tmp_path / "avfe.ckpt")
    args = [str(REPO / "train.py"), "fit", "--config", "grpo", "--model.init_args.planner_checkpoint", avfe]
    res = run(args, tmp_path)
    assert_readable(res, f"checkpoint {avfe} was written by stage 'avfe', but a pretrain or grpo checkpoint is "
                         "needed (produce one with `python train.py fit --config configs/pretrain.yaml` or "
                         "`python train.py fit --config configs/grpo.yaml`)",
                    f"--model.init_args.planner_checkpoint {avfe}")
    debug = run(args, tmp_path, ROXDRIVE_DEBUG="1")
    assert debug.returncode == 1 and "Traceback" in debug.stderr and "CheckpointError" in debug.stderr


def test_train_py_corrupt_ckpt_path_and_missing_planner_checkpoint(tmp_path):
    corrupt = tmp_path / "corrupt.ckpt"
    corrupt.write_text("not a checkpoint")
    res = run([str(REPO / "train.py"), "fit", "--config", "grpo", "--ckpt_path", str(corrupt)], tmp_path)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-3000:]  # torch words the reason
    assert res.stderr.startswith(f"error: checkpoint {corrupt} is unreadable (") and len(res.stderr.splitlines()) <= 3
    missing = str(tmp_path / "none.ckpt")
    res = run([str(REPO / "train.py"), "fit", "--config", "grpo", "--model.init_args.planner_checkpoint", missing],
              tmp_path)  # the GRPO stage starts from a pretrain checkpoint: the hint is the pretrain command
    assert_readable(res, f"checkpoint {missing} does not exist; produce it with `python train.py fit --config "
                         "configs/pretrain.yaml`", f"--model.init_args.planner_checkpoint {missing}")


def test_scenes_cli(tmp_path):
    res = run(["-m", "roxdrive.scenes", "convert-nuscenes", "--dataroot", str(tmp_path / "none"), "--out",
               str(tmp_path / "out")], tmp_path)
    assert_readable(res, f"{tmp_path / 'none' / 'v1.0-trainval'}: no table folder for version v1.0-trainval under "
                         f"dataroot {tmp_path / 'none'}", f"--dataroot {tmp_path / 'none'}")


def test_vocabulary_cli_and_debug_flag(tmp_path):
    args = ["-m", "roxdrive.vocabulary", "build", "--data", "nope.yaml", "--k", "3", "--out", "v.npz"]
    assert_readable(run(args, tmp_path), "--data nope.yaml: neither a YAML file nor a dataset folder",
                    "--data nope.yaml")
    res = run([*args, "--debug"], tmp_path)
    assert res.returncode == 1 and res.stderr.startswith("Traceback") and "ValueError: --data nope.yaml" in res.stderr


def test_evaluation_cli(tmp_path):
    missing = tmp_path / "missing.ckpt"
    res = run(["-m", "roxdrive.evaluation", "closed-loop", "--planner", str(missing), "--source", "scenes",
               "--root", str(tmp_path)], tmp_path)
    assert res.returncode == 2 and res.stderr.startswith("error: "), res.stderr[-3000:]
    assert "Traceback" not in res.stderr
    # a held-out set's config that is not there (headroom and closed-loop read one)
    for command in ("headroom", "closed-loop"):
        res = run(["-m", "roxdrive.evaluation", command, "--config", str(tmp_path / "nope.yaml")], tmp_path)
        lines = res.stderr.splitlines()
        assert res.returncode == 2 and lines[0].startswith("error: ") and "no such test config" in lines[0], res.stderr
        assert "Traceback" not in res.stderr and lines[1].startswith("  argument: --config")
