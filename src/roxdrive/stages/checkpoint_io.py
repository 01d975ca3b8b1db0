"""``SafeCheckpointIO``: Lightning's checkpoint IO, loading through ``roxdrive.checkpoints.load_checkpoint_file``.

``train.py`` installs it on every trainer (unless the config names its own CheckpointIO), so ``--ckpt_path``
resume and ``validate`` / ``test --ckpt_path`` read checkpoints with ``weights_only=True`` as the stages do, and
refuse a pickle that could run code with a ``CheckpointError``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lightning.pytorch.plugins.io import TorchCheckpointIO

from roxdrive.checkpoints import CheckpointError, load_checkpoint_file


class SafeCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint IO with loads through ``load_checkpoint_file`` (``weights_only=True``, whatever the
    caller asks): ``--ckpt_path`` resume and ``validate`` / ``test --ckpt_path`` refuse a code-running pickle."""

    def load_checkpoint(self, path, map_location=None, weights_only=None) -> dict[str, Any]:
        if not Path(path).is_file():
            raise CheckpointError(f"checkpoint {path} does not exist")
        return load_checkpoint_file(path)
