"""Which project files one GRPO update executes from ``GRPOModule.training_step`` to its loss (until
``GRPOUpdate.losses`` returns), recorded with ``sys.setprofile`` (docs/layout.md, "One GRPO update")."""

from __future__ import annotations

import sys
from pathlib import Path

from lightning.pytorch.callbacks import Callback

from roxdrive.grpo_update import GRPOUpdate
from roxdrive.stages.grpo import GRPOModule

REPO = Path(__file__).resolve().parents[1]
#: the project's source folders (the package and the two folders installed into it)
ROOTS = (REPO / "src" / "roxdrive", REPO / "callbacks", REPO / "datamodules")


def project_file(filename: str) -> str | None:
    """``filename`` relative to the repository when it is one of the project's sources, else None."""
    path = Path(filename)
    if path.suffix != ".py" or not any(path.is_relative_to(root) for root in ROOTS):
        return None
    return path.relative_to(REPO).as_posix()


class UpdateTrace(Callback):
    """Records, for the first training batch, every project file whose Python code runs (a ``call`` event of
    ``sys.setprofile``) between entering ``GRPOModule.training_step`` and ``GRPOUpdate.losses`` returning: the
    files one reads to follow one update to its loss. ``files`` is None until that batch has run."""

    START, END = GRPOModule.training_step.__code__, GRPOUpdate.losses.__code__

    def __init__(self):
        self.files: set[str] | None = None
        self._recording = False

    def _profile(self, frame, event, arg):
        code = frame.f_code
        if event == "call" and code is self.START and self.files is None:
            self.files, self._recording = set(), True
        if not self._recording:
            return
        if event == "call" and (name := project_file(code.co_filename)) is not None:
            self.files.add(name)
        elif event == "return" and code is self.END:
            self._recording = False
            sys.setprofile(None)

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if self.files is None:
            sys.setprofile(self._profile)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
        sys.setprofile(None)
        self._recording = False
