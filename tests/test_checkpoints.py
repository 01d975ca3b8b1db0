"""Checkpoints load without arbitrary unpickling: plain types in, ``weights_only=True`` out, and a pickle that
would run code is refused (by the stage loaders and by Lightning's ``--ckpt_path`` load) before it runs."""

import os
from pathlib import Path

import numpy as np
import pytest
import torch
from jsonargparse import Namespace
from lightning.pytorch.utilities.parsing import AttributeDict

import train
from roxdrive.checkpoints import CheckpointError, load_checkpoint_file, load_stage_checkpoint, stamp
from roxdrive.stages.checkpoint_io import SafeCheckpointIO


class WritesMarker:
    """Unpickling this calls ``open(marker, "w")``: the file appears if the pickle is ever run."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


@pytest.fixture
def crafted(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "crafted.ckpt"
    torch.save({"roxdrive_stage": "avfe", "state_dict": {}, "hyper_parameters": {"x": WritesMarker(marker)}}, path)
    return path, marker


def test_code_running_pickle_is_refused_and_never_runs(crafted):
    path, marker = crafted
    with pytest.raises(CheckpointError, match=r"holds the global io\.open, which could run code"):
        load_stage_checkpoint(path, "avfe")
    with pytest.raises(CheckpointError, match=r"io\.open"):  # Lightning's --ckpt_path load in train.py
        SafeCheckpointIO().load_checkpoint(path, weights_only=False)
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the control: an unrestricted load does run it
    assert marker.exists()


def test_train_py_trainer_loads_through_the_safe_io(crafted, tmp_path, monkeypatch):
    path, marker = crafted
    monkeypatch.chdir(tmp_path)
    cli = train.RoXDriveCLI(train.LightningModule, train.LightningDataModule, subclass_mode_model=True,
                            subclass_mode_data=True, run=False, auto_configure_optimizers=False,
                            args=["--config", str(train.CONFIG_DIR / "avfe.yaml"), "--trainer.logger", "false"])
    assert isinstance(cli.trainer.strategy.checkpoint_io, SafeCheckpointIO)
    with pytest.raises(CheckpointError, match=r"io\.open"):
        cli.trainer.strategy.load_checkpoint(path)  # what resume_start calls for --ckpt_path
    assert not marker.exists()


def test_plain_and_stamp_make_hparams_loadable(tmp_path):
    hparams = AttributeDict(planner=Namespace(class_path="a.B", init_args=Namespace(k=4)), root=Path("data/x"),
                            gate=(0.2, 0.7), rate=np.float32(12.0), sizes=np.arange(3))
    ckpt = {"state_dict": {"w": torch.ones(2)}, "hyper_parameters": hparams}
    stamp(ckpt, "avfe", extra={"n": 1})
    assert ckpt["hyper_parameters"] == {"planner": {"class_path": "a.B", "init_args": {"k": 4}}, "root": "data/x",
                                        "gate": (0.2, 0.7), "rate": 12.0, "sizes": [0, 1, 2]}
    assert type(ckpt["hyper_parameters"]) is dict
    torch.save(ckpt, tmp_path / "c.ckpt")
    loaded = load_stage_checkpoint(tmp_path / "c.ckpt", "avfe")
    assert loaded["roxdrive_meta"] == {"extra": {"n": 1}} and torch.equal(loaded["state_dict"]["w"], torch.ones(2))
    with pytest.raises(CheckpointError, match=r"hyper_parameters\['bad'\] is a object"):
        stamp({"hyper_parameters": {"bad": object()}}, "avfe")


def test_corrupt_and_missing_files(tmp_path):
    (tmp_path / "junk.ckpt").write_bytes(b"not a zip")
    with pytest.raises(CheckpointError, match="unreadable"):
        load_checkpoint_file(tmp_path / "junk.ckpt")
    with pytest.raises(CheckpointError, match="does not exist"):
        SafeCheckpointIO().load_checkpoint(os.fspath(tmp_path / "none.ckpt"))
