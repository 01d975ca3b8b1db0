"""The installed names (pyproject.toml): ``callbacks/`` and ``datamodules/`` install as ``roxdrive.callbacks`` and
``roxdrive.datamodules``; the old top-level names still import for one release, warn, and give the very same
modules and classes, whether the repository root is on ``sys.path`` (its folders are found first) or not (the
installed ``callbacks`` / ``datamodules`` modules); the new names do not warn."""

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

#: imports every old name (package, class, submodule) and checks each is the new name's object
OLD_NAMES = """
import warnings
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import callbacks, datamodules
    from callbacks import AVFEFilter
    from callbacks.hard_scene_queue import HardSceneQueue
    from datamodules.driving import DrivingDataModule
    import datamodules.driving as driving
import roxdrive.callbacks, roxdrive.datamodules, roxdrive.datamodules.driving
assert callbacks is roxdrive.callbacks and datamodules is roxdrive.datamodules
assert AVFEFilter is roxdrive.callbacks.AVFEFilter and HardSceneQueue is roxdrive.callbacks.HardSceneQueue
assert DrivingDataModule is roxdrive.datamodules.DrivingDataModule and driving is roxdrive.datamodules.driving
assert roxdrive.datamodules.driving.__spec__.name == "roxdrive.datamodules.driving"
messages = sorted(str(w.message) for w in caught if issubclass(w.category, DeprecationWarning))
assert [m.split(":")[0] for m in messages] == ["`callbacks` is deprecated", "`datamodules` is deprecated"], messages
print(roxdrive.__file__)
"""
NEW_NAMES = """
import roxdrive.callbacks, roxdrive.datamodules
from roxdrive.callbacks.avfe_filter import AVFEFilter
from roxdrive.datamodules.driving import DrivingDataModule
assert AVFEFilter is roxdrive.callbacks.AVFEFilter and DrivingDataModule is roxdrive.datamodules.DrivingDataModule
"""


def python(code: str, cwd: Path, *options: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *options, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=300, env=env)


def test_the_package_list_names_every_package_folder():
    tomllib = pytest.importorskip("tomllib")  # Python 3.11+
    setuptools = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    folders = {".".join(p.parent.relative_to(REPO / "src").parts) for p in (REPO / "src" / "roxdrive").rglob("__init__.py")}
    mapped = {f"roxdrive.{name}": name for name in ("callbacks", "datamodules")}
    assert set(setuptools["packages"]) == folders | set(mapped) and len(folders) >= 6
    assert {k: v for k, v in setuptools["package-dir"].items() if k} == mapped
    assert setuptools["py-modules"] == ["callbacks", "datamodules"]  # the deprecated old names, one release


@pytest.mark.parametrize("where", ["repository root", "elsewhere"])
def test_old_names_warn_and_are_the_new_modules(where, tmp_path):
    """From the repository root (``python train.py``, ``python -m pytest``) ``import callbacks`` finds the folder
    itself; elsewhere the installed ``callbacks`` module. Either way one module, so one class per name."""
    res = python(OLD_NAMES, REPO if where == "repository root" else tmp_path)
    assert res.returncode == 0, res.stderr


def test_new_names_do_not_warn(tmp_path):
    for cwd in (REPO, tmp_path):
        res = python(NEW_NAMES, cwd, "-W", "error::DeprecationWarning")
        assert res.returncode == 0, res.stderr


def test_the_wheel_installs_the_new_names_and_the_old_ones_as_shims(tmp_path):
    """A regular (not editable) install: the wheel holds ``roxdrive/callbacks`` and ``roxdrive/datamodules``, no
    top-level package folders, and works from a folder that is not the repository."""
    pytest.importorskip("setuptools")
    source = tmp_path / "source"  # a copy: setuptools builds in the source tree (build/, *.egg-info)
    for name in ("src", "callbacks", "datamodules"):
        shutil.copytree(REPO / name, source / name, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path / "dist"), str(source)], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("roxdrive-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {"roxdrive/callbacks/avfe_filter.py", "roxdrive/datamodules/driving.py", "roxdrive/vocabulary/__main__.py",
            "callbacks.py", "datamodules.py"} <= set(names)
    assert not [n for n in names if n.startswith(("callbacks/", "datamodules/"))]
    target = tmp_path / "site"
    install = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target),
                              str(wheel)], capture_output=True, text=True, timeout=300)
    assert install.returncode == 0, install.stderr
    res = python(OLD_NAMES, tmp_path, env={"PYTHONPATH": str(target), "PATH": ""})
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == str(target / "roxdrive" / "__init__.py")


def test_a_config_with_the_old_class_paths_still_runs(tmp_path, capsys):
    """A stage config written before the rename (``class_path: callbacks.AVFEFilter``, ``datamodules.
    DrivingDataModule``) parses and resolves its classes, as train.py reads it."""
    import train

    text = (REPO / "configs" / "grpo_paper.yaml").read_text()
    old = text.replace("roxdrive.callbacks.", "callbacks.").replace("roxdrive.datamodules.", "datamodules.")
    assert old != text and "class_path: callbacks.AVFEFilter" in old
    (tmp_path / "old.yaml").write_text(old)
    with pytest.raises(SystemExit) as exit_info:
        train.main(["fit", "--config", str(tmp_path / "old.yaml"), "--print_config"])
    assert exit_info.value.code in (0, None)
    printed = capsys.readouterr().out
    assert "class_path: callbacks.HardSceneQueue" in printed and "class_path: datamodules.DrivingDataModule" in printed
